"""Aspect-driven keypoints (thesis chapter 4), the inference side: the per-object tables a checkpoint stores,
network outputs as numpy, and decoding them into a pose (RANSAC voting, the keypoints of the likeliest aspects,
PnP, a coarse fallback).

:mod:`trainers.aspect_keypoints` holds the network, its losses and its training, and uses these to evaluate.

Example: ``est = infer_instance(p["prob"][0], p["field"][0], K_crop, object_tables("out/lm", [1]), 1, p["aspect_prob"][0])``.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from synthgen.dataset.bop_io import split_root
from synthgen.labels.prepare import KEYPOINTS_FILE, dataset_labels_dir, object_labels_dir
from synthgen.pose.pnp import PNP_METHODS
from synthgen.pose.voting import vote_keypoints

from .configs.aspect_keypoints import PnPConfig, VotingConfig
from .geometry import coarse_pose, solve_pose
from .nets import object_index_lookup, seg_probability

__all__ = ["KEYPOINT_SET", "object_tables", "aspect_keypoints_3d", "aspect_tensors", "predict", "estimate_pose",
           "infer_instance", "make_segmenter"]

KEYPOINT_SET = {True: "thesis", False: "fps8"}


def object_tables(data, obj_ids, aspect: bool = True, keypoint_order: str = "stored") -> dict:
    """Per-object keypoints (and aspect data) from ``DATA/labels/obj_XXXXXX/``, as plain lists (stored in checkpoints);
    with ``aspect``, each aspect's keypoints in ``keypoint_order`` (:func:`~synthgen.labels.keypoints.ordered_keypoints`).

    Example: ``tab = object_tables("out/lm", [1, 5]); np.array(tab["keypoints"][1][0]).shape  # (13, 3)``.
    """
    from synthgen.labels.aspects import Aspects
    from synthgen.labels.keypoints import load_keypoints, ordered_keypoints

    data = split_root(data)[0]  # a split folder (out/cars/val) reads its dataset's labels
    obj_ids = sorted(int(o) for o in obj_ids)
    tab = {"aspect": bool(aspect), "keypoint_set": KEYPOINT_SET[bool(aspect)], "obj_ids": obj_ids,
           "n_aspects": [] if aspect else None, "keypoints": {}, "aspect_dirs": {}, "aspect_R": {}, "centers": {},
           "keypoint_order": keypoint_order if aspect else "stored"}
    n_kp = None
    for oid in obj_ids:
        folder = object_labels_dir(dataset_labels_dir(data), oid)
        kp_path = folder / KEYPOINTS_FILE
        if not kp_path.is_file():
            raise FileNotFoundError(f"{kp_path} missing: render the dataset with labels.enabled=true")
        kps = ordered_keypoints(load_keypoints(kp_path), keypoint_order)[0]
        if aspect:
            asp = Aspects.from_json(folder / "aspects.json")
            thesis = kps.get("thesis", {})
            missing = [a for a in range(asp.n_aspects) if a not in thesis]
            if missing:
                raise ValueError(f"{kp_path}: no thesis keypoints for aspect(s) {missing[:5]} of obj {oid}")
            pts = [np.asarray(thesis[a], float).reshape(-1, 3) for a in range(asp.n_aspects)]
            tab["n_aspects"].append(asp.n_aspects)
            tab["keypoints"][oid] = [p.tolist() for p in pts]
            tab["aspect_dirs"][oid] = [np.asarray(a.canonical_direction, float).tolist() for a in asp.aspects]
            tab["aspect_R"][oid] = [np.asarray(a.R_m2c, float).reshape(9).tolist() for a in asp.aspects]
            tab["centers"][oid] = np.asarray(asp.center, float).tolist()
            counts = {len(p) for p in pts}
        else:
            pts = np.asarray(kps["fps8"], float).reshape(-1, 3)
            tab["keypoints"][oid] = pts.tolist()
            counts = {len(pts)}
        if len(counts) != 1 or (n_kp is not None and counts != {n_kp}):
            raise ValueError(f"{kp_path}: keypoint counts {sorted(counts)} differ from {n_kp}: one network needs one count")
        n_kp = counts.pop()
    tab["n_keypoints"] = int(n_kp or 0)
    return tab


def aspect_keypoints_3d(tab: dict, obj_id: int, aspect_id: int | None) -> np.ndarray:
    """The 3D keypoints (N, 3) of object ``obj_id`` in the tables ``tab`` of :func:`object_tables`: those of aspect
    ``aspect_id`` with aspects, else the object's one set.

    Example: ``aspect_keypoints_3d(tab, 1, 0).shape  # (13, 3)``.
    """
    pts = tab["keypoints"][int(obj_id)]
    if tab["aspect"]:
        pts = pts[int(aspect_id)]
    return np.asarray(pts, np.float64).reshape(-1, 3)


@torch.no_grad()
def predict(model: torch.nn.Module, images: torch.Tensor, obj_index: torch.Tensor | None = None) -> dict:
    """Network outputs as numpy: ``prob`` (B, H, W) object probability, ``field`` (B, H, W, K, 2), and with the
    aspect head ``aspect_prob`` (B, omega_max) softmax and ``aspect_conf`` (B, omega_max) sigmoid scores.

    Example: ``p = predict(net.eval(), batch["image"]); mask = p["prob"][0] > 0.5``.
    """
    out = model(images, obj_index)
    prob = seg_probability(out["seg"])
    B, C, H, W = out["vec"].shape
    field = out["vec"].permute(0, 2, 3, 1).reshape(B, H, W, C // 2, 2)
    res = {"prob": prob.float().cpu().numpy(), "field": field.float().cpu().numpy()}
    if "aspect_logits" in out:
        res["aspect_prob"] = torch.softmax(out["aspect_logits"].float(), 1).cpu().numpy()
        res["aspect_conf"] = (torch.sigmoid(out["aspect_conf"].float()) * out["aspect_valid"]).cpu().numpy()
    return res


def estimate_pose(mask, field, K, keypoints_3d, voting=None, pnp=None, *, weights=None, seed: int = 0) -> dict:
    """Vote keypoints in ``mask`` from ``field`` (``voting``: a :class:`VotingConfig`), drop the unconfident ones,
    solve PnP against ``keypoints_3d`` (``pnp``: a :class:`PnPConfig`); ``weights``: per-pixel vote weights.

    Example: ``est = estimate_pose(prob > 0.5, field, K_crop, kp3d[aspect], VotingConfig(min_confidence=0.9))``.
    """
    v = voting if voting is not None else VotingConfig()
    return _solve(_vote(mask, field, v, weights, seed), K, keypoints_3d, v, pnp, seed)


def _vote(mask, field, v, weights, seed: int) -> dict:
    """The voted keypoints of :func:`estimate_pose` (``keypoints_2d``, ``confidence``, ``votes``, ``voting_ms``)."""
    t0 = time.perf_counter()
    kp, conf, votes = vote_keypoints(mask, field, n_hypotheses=int(v.n_hypotheses), inlier_cos=float(v.inlier_cos),
                                     seed=seed, max_pixels=int(v.max_pixels) or None, merge_px=float(v.merge_px),
                                     weights=weights, confidence_rule=str(v.confidence_rule))
    return {"keypoints_2d": kp, "confidence": conf, "votes": votes, "voting_ms": (time.perf_counter() - t0) * 1e3}


def _solve(voted: dict, K, keypoints_3d, v, pnp, seed: int) -> dict:
    """PnP of :func:`estimate_pose` on the confident keypoints of ``voted`` (a :func:`_vote` result)."""
    p = pnp if pnp is not None else PnPConfig()
    t1 = time.perf_counter()
    kp, conf, votes = voted["keypoints_2d"], voted["confidence"], voted["votes"]
    P = np.asarray(keypoints_3d, np.float64).reshape(-1, 3)
    if len(P) != len(kp):
        raise ValueError(f"estimate_pose: {len(kp)} voted keypoints but {len(P)} 3D keypoints")
    finite = np.all(np.isfinite(kp), axis=1) & (votes > 0)
    used = np.flatnonzero(finite & (conf >= float(v.min_confidence)))
    n_min = PNP_METHODS[str(p.method)]
    if len(used) < n_min and p.fallback_top:
        cand = np.flatnonzero(finite)
        order = cand[np.argsort(-conf[cand], kind="stable")]
        used = np.sort(order[:n_min])
    R = t = None
    inliers = np.zeros(0, np.int64)
    if len(used) >= n_min:
        found = solve_pose(P[used], kp[used], K, p, seed)
        if found is not None:
            R, t, inl = found
            inliers = used[inl]
    return {**voted, "R": R, "t": t, "used": used, "inliers": inliers, "pnp_ms": (time.perf_counter() - t1) * 1e3}


def infer_instance(prob, field, K, tables: dict, obj_id: int, aspect_prob=None, aspect_conf=None, voting=None,
                   pnp=None, seed: int = 0, bbox_pad: float = 1.3, diameter: float | None = None) -> dict:
    """One instance from network outputs to a pose: mask, voting, aspect-selected 3D keypoints, PnP, fallback.
    With ``voting.aspect_candidates`` = k > 1, PnP runs with the keypoints of each of the k likeliest aspects and
    the pose with the most RANSAC inliers wins (ties: the likelier aspect).

    Example: ``est = infer_instance(p["prob"][0], p["field"][0], K_crop, tab, 1, p["aspect_prob"][0], p["aspect_conf"][0])``.
    """
    v = voting if voting is not None else VotingConfig()
    p = pnp if pnp is not None else PnPConfig()
    prob = np.asarray(prob, np.float32)
    obj_id = int(obj_id)
    candidates = [None]
    if tables["aspect"]:
        n_a = int(tables["n_aspects"][list(tables["obj_ids"]).index(obj_id)])
        ranked = np.argsort(-np.asarray(aspect_prob, np.float64)[:n_a], kind="stable")
        candidates = [int(a) for a in ranked[:max(1, int(v.aspect_candidates))]]
    voted = _vote(prob > float(v.mask_threshold), field, v, prob if v.weighted else None, int(seed))
    est, aspect_pred, pnp_ms = None, candidates[0], 0.0
    for a in candidates:
        trial = _solve(voted, K, aspect_keypoints_3d(tables, obj_id, a), v, p, int(seed))
        pnp_ms += trial["pnp_ms"]
        if est is None or (trial["R"] is not None and len(trial["inliers"]) > len(est["inliers"])):
            est, aspect_pred = trial, a
    est["pnp_ms"] = pnp_ms
    aspect_score = 1.0
    if aspect_pred is not None and aspect_conf is not None:
        aspect_score = float(np.asarray(aspect_conf)[aspect_pred])
    coarse = False
    score = float(np.mean(est["confidence"][est["used"]])) * aspect_score if est["R"] is not None else 0.0
    if est["R"] is None and p.coarse_fallback and diameter is not None:
        R_a = tables["aspect_R"][obj_id][aspect_pred] if tables["aspect"] else None
        est["R"], est["t"] = coarse_pose(K, prob.shape, bbox_pad, float(diameter), R_a)
        coarse, score = True, 0.0
    est.update(aspect=aspect_pred, score=score, coarse=coarse)
    return est


def aspect_tensors(tab: dict, device) -> dict | None:
    """Each object's aspect view directions ``dirs`` (objects, max aspects, 3) and centres ``centers`` (objects, 3)
    from the tables ``tab`` as tensors on ``device``, for the losses; None without aspects.

    Example: ``aspect_tensors(tab, "cpu")["dirs"].shape  # (1, 16, 3)``.
    """
    if not tab["aspect"]:
        return None
    w = max(tab["n_aspects"])
    dirs = torch.zeros(len(tab["obj_ids"]), w, 3)
    centers = torch.zeros(len(tab["obj_ids"]), 3)
    for i, o in enumerate(tab["obj_ids"]):
        d = torch.tensor(tab["aspect_dirs"][o], dtype=torch.float32)
        dirs[i, :len(d)] = d
        centers[i] = torch.tensor(tab["centers"][o], dtype=torch.float32)
    return {"dirs": dirs.to(device), "centers": centers.to(device)}


def make_segmenter(model: torch.nn.Module, tables: dict, device) -> Callable[[torch.Tensor, int], np.ndarray]:
    """``segment(x, obj_id)``: the object probability (s, s) of the network's segmentation head on a (1, 3, s, s) image.

    Example: ``prob = make_segmenter(net.eval(), meta["tables"], "cpu")(x, 1)``.
    """
    lut = object_index_lookup(tables["obj_ids"])

    def segment(x: torch.Tensor, obj_id: int) -> np.ndarray:
        if int(obj_id) >= len(lut) or int(lut[int(obj_id)]) < 0:
            raise KeyError(f"obj_id {obj_id} is not one of the network's objects {tables['obj_ids']}")
        return predict(model, x.to(device), lut[torch.tensor([int(obj_id)])].to(device))["prob"][0]

    return segment
