"""How precise are an ``aspect_keypoints`` network's keypoints, and how precise must they be?

For held-out crops cut around the ground-truth boxes (the method's own ``image_size`` and ``bbox_pad``), prints:

1. **The network**: the median angle between the predicted and the true vector field on the object's pixels (in
   all and per keypoint channel: in the stored order the thesis set lists the centre, six silhouette-ray points,
   then six SIFT points; ``keypoint_order=silhouette`` keeps the first seven),
   the voted keypoints' median distance from the true projections (and the share within 3 px; and voted on the
   true mask instead of the predicted one, which tells the field's error from the segmentation's), and the pose
   that PnP gets from them (median rotation / translation error, ADD(-S)@0.1d), split by whether the aspect
   head picked the true aspect.
2. **What PnP needs**: the same PnP on the true projections of the same keypoints with Gaussian noise of
   ``sigma`` px per coordinate, one row per ``--noise`` value.

Together they say how far the vector field is from the precision a pose accuracy needs. Voting and PnP use the
trainer's default ``voting.`` and ``pnp.`` settings and a 0.5 mask threshold (what the learning benchmark evaluates
with); a crop whose predicted mask is empty counts as a miss and is left out of the keypoint distances.

Usage::

    python bench/keypoint_precision.py RUN/checkpoints/last.pt DATA [--shard 5] [--crops 100] [--noise 0,1,2,3,4,5,8]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from synthgen.pose.metrics import add, adi, re_te_sym
from synthgen.trainers.aspect_inference import aspect_keypoints_3d, estimate_pose, predict
from synthgen.trainers.configs.aspect_keypoints import PnPConfig, VotingConfig
from synthgen.trainers.data import BopShards, symmetric_keypoints_2d
from synthgen.trainers.geometry import solve_pose
from synthgen.trainers.nets import object_index_lookup
from synthgen.trainers.registry import checkpoint_setup, read_checkpoint, restore


def field_angles_deg(field: np.ndarray, mask: np.ndarray, keypoints_2d: np.ndarray) -> np.ndarray:
    """Angles (P, K) in degrees between a predicted field (H, W, K, 2) and the unit vectors to ``keypoints_2d``
    (K, 2) at the P pixels of ``mask``."""
    ys, xs = np.nonzero(mask)
    true = keypoints_2d[None] - np.stack([xs, ys], 1)[:, None].astype(np.float64)
    pred = field[ys, xs].astype(np.float64)
    cos = (true * pred).sum(2) / np.maximum(np.linalg.norm(true, axis=2) * np.linalg.norm(pred, axis=2), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def field_angle_deg(field: np.ndarray, mask: np.ndarray, keypoints_2d: np.ndarray) -> float:
    """Median of :func:`field_angles_deg` over pixels and keypoints."""
    return float(np.median(field_angles_deg(field, mask, keypoints_2d)))


def pose_row(found, R_gt: np.ndarray, t_gt: np.ndarray, model: dict) -> dict:
    """Rotation / translation error and ADD(-S)@0.1d of a PnP result ``(R, t, ...)`` or None (a miss) against the
    true pose; ``model`` is :func:`synthgen.pose.metrics.metric_model`'s (ADI for an object with any symmetry)."""
    if found is None:
        return {"re": np.inf, "te": np.inf, "add_ok": False}
    R, t = np.asarray(found[0], float), np.asarray(found[1], float).reshape(3, 1)
    R_gt, t_gt = np.asarray(R_gt, float), np.asarray(t_gt, float).reshape(3, 1)
    err = (adi if model["symmetric"] else add)(R, t, R_gt, t_gt, model["pts"])
    rot, trans = re_te_sym(R, t, R_gt, t_gt, model.get("syms"))
    return {"re": rot, "te": trans, "add_ok": err < 0.1 * model["diameter"]}


def summarise(rows: list[dict]) -> str:
    """``n``, median re / te and the ADD(-S)@0.1d share of ``rows``."""
    if not rows:
        return "0 crops"
    med = {k: float(np.median([r[k] for r in rows])) for k in ("re", "te")}
    return (f"{len(rows)} crops, median re {med['re']:.1f} deg, te {med['te']:.1f} mm, "
            f"ADD(-S)@0.1d {np.mean([r['add_ok'] for r in rows]):.2f}")


def _true_pose(item: dict) -> tuple[np.ndarray, np.ndarray]:
    return item["R"].double().numpy(), item["t"].double().numpy().reshape(3, 1)


def symmetric_targets(item: dict, symmetries: torch.Tensor) -> np.ndarray:
    """(S, N, 2) true keypoint projections under each of the object's discrete symmetries (the identity first)."""
    b = {k: item[k][None] for k in ("keypoints_3d", "keypoints_2d", "K", "R", "t")}
    return symmetric_keypoints_2d(b["keypoints_3d"], b["keypoints_2d"], b["K"], b["R"], b["t"], symmetries[None])[0].double().numpy()


def network_row(net, lut, tab: dict, item: dict, model: dict, symmetries: torch.Tensor, seed: int) -> dict:
    """One crop through the network: field angle error, voted keypoints' distances (predicted and true mask), pose.
    For a symmetric object the keypoints are compared with the symmetric copy of the true ones they are closest to,
    as the training loss does."""
    obj, K = int(item["obj_id"]), item["K"].double().numpy()
    out = predict(net, item["image"][None], lut[item["obj_id"].view(1)])
    picked = int(np.argmax(out["aspect_prob"][0])) if tab["aspect"] else None
    P, true_mask = aspect_keypoints_3d(tab, obj, picked), item["mask"].numpy() > 0.5
    est = estimate_pose(out["prob"][0] > 0.5, out["field"][0], K, P, VotingConfig(), PnPConfig(), seed=seed)
    on_true_mask = estimate_pose(true_mask, out["field"][0], K, P, VotingConfig(), PnPConfig(), seed=seed)
    targets = symmetric_targets(item, symmetries)
    kp = targets[int(np.argmin([np.nanmedian(np.linalg.norm(on_true_mask["keypoints_2d"] - c, axis=1)) for c in targets]))]
    dist = np.linalg.norm(est["keypoints_2d"] - kp, axis=1)  # NaN where nothing voted (an empty predicted mask)
    found = None if est["R"] is None else (est["R"], est["t"])
    angles = field_angles_deg(out["field"][0], true_mask, kp)  # (pixels, keypoints)
    return {**pose_row(found, *_true_pose(item), model),
            "aspect_right": tab["aspect"] and picked == int(item["aspect"]),
            "angle": float(np.median(angles)),
            "channel_angles": np.median(angles, axis=0),
            "kp_px": float(np.median(dist)) if np.isfinite(dist).all() else np.nan,
            "within3": float(np.mean(dist <= 3.0)),
            "kp_px_true_mask": float(np.median(np.linalg.norm(on_true_mask["keypoints_2d"] - kp, axis=1)))}


def _median(rows: list[dict], key: str) -> float:
    return float(np.nanmedian([r[key] for r in rows])) if rows else float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("data", type=Path, help="the dataset the checkpoint was trained on")
    p.add_argument("--shard", type=int, default=5, help="held-out shard (the learning benchmark holds out 5)")
    p.add_argument("--crops", type=int, default=100)
    p.add_argument("--noise", default="0,1,2,3,4,5,8", help="sigmas (px) of the noise added to the true keypoints")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    state = read_checkpoint(a.checkpoint, method="aspect_keypoints")
    setup, net = checkpoint_setup(state), restore(state, "cpu").eval()
    tab = setup["tables"]
    ds = BopShards(a.data, shards=[a.shard], obj_ids=tab["obj_ids"], image_size=setup["image_size"], crop="bbox",
                   bbox_pad=setup["bbox_pad"], keypoint_set=tab["keypoint_set"],
                   keypoint_order=tab.get("keypoint_order", "stored"))  # the channel order the network was trained on
    items = [ds[int(i)] for i in np.random.default_rng(a.seed).choice(len(ds), min(a.crops, len(ds)), replace=False)]
    models = {o: ds.metric_model(o) for o in tab["obj_ids"]}
    lut = object_index_lookup(tab["obj_ids"])
    syms = ds.symmetry_tensor(tab["obj_ids"])
    rows = [network_row(net, lut, tab, item, models[int(item["obj_id"])], syms[lut[int(item["obj_id"])]], a.seed)
            for item in items]
    empty = sum(1 for r in rows if not np.isfinite(r["kp_px"]))
    print(f"{a.checkpoint} on shard {a.shard} of {a.data}, ground-truth boxes, {len(items)} crops of "
          f"{setup['image_size']} px:")
    print(f"- the network: field angle error {_median(rows, 'angle'):.1f} deg, voted keypoints {_median(rows, 'kp_px'):.2f} px "
          f"from the true ones ({np.mean([r['within3'] for r in rows]):.0%} within 3 px; voted on the true mask "
          f"{_median(rows, 'kp_px_true_mask'):.2f} px; {empty} crops with an empty predicted mask); {summarise(rows)}")
    if rows:
        by_channel = np.nanmedian([r["channel_angles"] for r in rows], axis=0)
        print(f"  - field angle error by keypoint channel ({tab['keypoint_set']} set, {tab.get('keypoint_order', 'stored')} "
              f"order; median over crops): {' '.join(f'{a:.1f}' for a in by_channel)} deg")
    if tab["aspect"]:
        for name, right in (("right", True), ("wrong", False)):
            part = [r for r in rows if r["aspect_right"] == right]
            print(f"  - aspect {name}: {summarise(part)}, voted keypoints {_median(part, 'kp_px'):.2f} px")
    print("- PnP on the true keypoints with noise:")
    for sigma in (float(s) for s in a.noise.split(",")):
        poses, dists = [], []
        for k, item in enumerate(items):
            obj, kp = int(item["obj_id"]), item["keypoints_2d"].numpy().astype(np.float64)
            uv = kp + np.random.default_rng([a.seed, k]).normal(0.0, sigma, kp.shape)
            P = aspect_keypoints_3d(tab, obj, int(item["aspect"]) if tab["aspect"] else None)
            poses.append(pose_row(solve_pose(P, uv, item["K"].double().numpy(), PnPConfig(), a.seed), *_true_pose(item),
                                  models[obj]))
            dists.append(float(np.median(np.linalg.norm(uv - kp, axis=1))))
        print(f"  - sigma {sigma:g} px (median keypoint error {np.median(dists):.2f} px): {summarise(poses)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
