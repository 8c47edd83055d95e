"""The BOP challenge's pose score: average recall over VSD, MSSD and MSPD (bop_toolkit ``eval_bop19_pose.py``).

The score of BOP 2019+ for 6D localisation, computed from a BOP results CSV and a scenewise BOP split
exactly as bop_toolkit does it, without its OpenGL renderer (depth images of the estimated and GT
poses come from :mod:`synthgen.raster`):

* **Targets** are GT instances of the evaluated objects with ``visib_fract >= 0.1`` (how
  ``test_targets_bop19.json`` files are made), or the instances a targets file lists.
* **Matching** (bop_toolkit ``pose_matching.match_poses``): per image and object, the estimates
  sorted by score (best first), at most as many as the image has targets of that object; each one is
  matched to the not-yet-matched target with the lowest error, if that error is below the threshold.
* **Recall** = matched targets / all targets, pooled over images and objects
  (``score.calc_localization_scores``' ``recall``), for every threshold; AR of an error = the mean
  recall over its thresholds.
* **VSD** (``pose_error.vsd``, ``visib_mode=bop19``, step cost, ``delta = 15`` mm, ``tau`` and
  distances normalised by the diameter): ``tau`` in 0.05, 0.10, ..., 0.50 and correctness thresholds
  0.05 ... 0.50, i.e. 100 recalls; **MSSD** thresholds 0.05 ... 0.50 of the diameter; **MSPD**
  thresholds 5, 10, ..., 50 px times ``image width / 640``. ``AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3``.
* MSSD and MSPD use the model's vertices and its ``models_info`` symmetries (continuous ones
  discretised with :func:`synthgen.pose.metrics.symmetry_transformations`).

Example::

    from synthgen.pose.bop19 import evaluate_bop19
    scores = evaluate_bop19("out/lm3", "train_pbr", "runs/ak/aspectkeypoints-detected_lm3-train_pbr.csv",
                            scenes=[5])
    print(scores["ar"], scores["ar_vsd"], scores["ar_mssd"], scores["ar_mspd"])
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import Frame, GtInstance, load_targets, read_shard
from synthgen.dataset.targets import VISIB_GT_MIN, visible_instances  # noqa: F401  (VISIB_GT_MIN re-exported)
from synthgen.pose.metrics import mspd, mssd, read_bop_results_csv, symmetry_transformations
from synthgen.raster import rasterize

__all__ = [
    "MSPD_THRESHOLDS_PX",
    "MSSD_THRESHOLDS",
    "VISIB_GT_MIN",
    "VSD_DELTA_MM",
    "VSD_TAUS",
    "VSD_THRESHOLDS",
    "average_recall",
    "depth_to_distance",
    "evaluate_bop19",
    "match_estimates",
    "vsd",
]

VSD_TAUS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 2))  # misalignment tolerance, fractions of the diameter
VSD_THRESHOLDS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 2))  # correctness thresholds on the VSD error
VSD_DELTA_MM = 15.0  # visibility tolerance (bop_toolkit vsd_deltas, 15 mm for every dataset but ITODD)
MSSD_THRESHOLDS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 2))  # fractions of the diameter
MSPD_THRESHOLDS_PX = tuple(float(v) for v in np.arange(5, 51, 5))  # px at 640 px image width


def depth_to_distance(depth: np.ndarray, K) -> np.ndarray:
    """Distance of each pixel's 3D point from the camera centre, from planar depth (bop_toolkit ``depth_im_to_dist_im_fast``).

    Example: ``dist = depth_to_distance(depth_mm, K)``.
    """
    K = np.asarray(K, np.float64).reshape(3, 3)
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """bop_toolkit ``_estimate_visib_mask`` in ``bop19`` mode: model surface not behind the scene by more than delta."""
    return ((dist_model - dist_test <= delta) | (dist_test == 0)) & (dist_model > 0)


def vsd(R_est, t_est, R_gt, t_gt, depth_test: np.ndarray, K, vertices, faces, diameter: float,
        taus=VSD_TAUS, delta: float = VSD_DELTA_MM) -> np.ndarray:
    """Visible surface discrepancy per ``tau`` (bop_toolkit ``pose_error.vsd``, bop19 visibility, step cost).

    ``depth_test`` is the test image's depth (mm); the model (``vertices`` mm, ``faces``) is
    rasterised at both poses with ``K``; distances and ``taus`` are relative to ``diameter``.
    Returns an array of errors in [0, 1], one per tau (1 where neither pose is visible).

    Example: ``e = vsd(R_e, t_e, R_g, t_g, depth, K, model.vertices, model.faces, 102.1)``.
    """
    h, w = depth_test.shape
    dist_test = depth_to_distance(depth_test, K)
    dist_est = depth_to_distance(rasterize(vertices, faces, K, R_est, t_est, w, h).depth, K)
    dist_gt = depth_to_distance(rasterize(vertices, faces, K, R_gt, t_gt, w, h).depth, K)
    visib_gt = _visible(dist_test, dist_gt, delta)
    visib_est = _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return np.ones(len(taus))
    outside = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / float(diameter)
    return np.array([(np.count_nonzero(dists >= tau) + outside) / union_count for tau in taus])


def match_estimates(errors: np.ndarray, scores: np.ndarray, threshold: float) -> int:
    """Targets matched by bop_toolkit's greedy matching for one image and object; returns the count.

    ``errors`` (n_estimates, n_targets), ``scores`` (n_estimates,): the best-scored estimates first,
    at most ``n_targets`` of them, each taking the unmatched target with the lowest error when that
    error is below ``threshold``.

    Example: ``match_estimates(np.array([[0.1, 0.7]]), np.array([1.0]), 0.3)  # 1``.
    """
    n_targets = errors.shape[1]
    free = np.ones(n_targets, dtype=bool)
    matched = 0
    for e in np.argsort(-scores, kind="stable")[:n_targets]:
        cand = np.where(free & (errors[e] < threshold), errors[e], np.inf)
        best = int(np.argmin(cand))
        if np.isfinite(cand[best]):
            free[best] = False
            matched += 1
    return matched


def average_recall(groups: list[tuple[np.ndarray, np.ndarray]], thresholds, n_targets: int) -> float:
    """Mean over ``thresholds`` of the recall of :func:`match_estimates` pooled over ``groups`` of (errors, scores).

    Example: ``average_recall([(errs, scores)], MSSD_THRESHOLDS, n_targets=1)``.
    """
    if n_targets == 0:
        return 0.0
    recalls = [sum(match_estimates(err, sc, th) for err, sc in groups if err.size) / n_targets for th in thresholds]
    return float(np.mean(recalls))


def _targets(frame: Frame, instances: list[GtInstance], obj_id: int, wanted: dict | None) -> list[GtInstance]:
    """The frame's target instances of ``obj_id``: visible enough, and as many as the targets file lists."""
    visib = [g for g in visible_instances(instances, VISIB_GT_MIN) if g.obj_id == obj_id]
    if wanted is None:
        return visib
    return visib[: wanted.get((frame.scene_id, frame.im_id, obj_id), 0)]


def _model_tables(root: Path, obj_ids) -> dict:
    """Vertices, faces, diameter and symmetries of each evaluated object from ``root/models``."""
    from synthgen.models import load_models

    return {m.obj_id: {"vertices": m.vertices, "faces": m.faces, "diameter": float(m.info["diameter"]),
                       "syms": symmetry_transformations(m.info)}
            for m in load_models(root / "models", obj_ids=sorted(obj_ids))}


def _instance_errors(est: dict, gt: GtInstance, model: dict, K, depth, width: int, vsd_taus) -> dict:
    """VSD (per tau), MSSD / diameter and MSPD * 640 / width of one estimate against one GT instance."""
    R_e, t_e = est["R_est"], est["t_est"]
    R_g, t_g = gt.R, gt.t
    v, d = model["vertices"], model["diameter"]
    return {
        "vsd": vsd(R_e, t_e, R_g, t_g, depth, K, v, model["faces"], d, vsd_taus),
        "mssd": mssd(R_e, t_e, R_g, t_g, v, model["syms"]) / d,
        "mspd": mspd(R_e, t_e, R_g, t_g, K, v, model["syms"]) * 640.0 / width,
    }


def evaluate_bop19(root, split: str, results, scenes=None, targets=None, obj_ids=None, vsd_taus=VSD_TAUS) -> dict:
    """AR_VSD, AR_MSSD, AR_MSPD and their mean ``ar`` of a BOP results CSV on a scenewise split.

    ``results`` a results CSV path or records ``[{scene_id, im_id, obj_id, score, R_est, t_est}]``;
    ``scenes`` limits the evaluation to those scene ids (default: every scene with an estimate);
    ``targets`` a BOP targets file (default: all GT instances with ``visib_fract >= 0.1``);
    ``obj_ids`` only these objects' targets (default: every object of the targets, or with a GT
    instance in the evaluated scenes, so an object never estimated counts as missed). Objects come from ``root/models`` (``models_info.json`` symmetries),
    depth from each image's ``depth/`` PNG with its ``depth_scale``. Images without an estimate count
    as misses.

    Returns ``{"ar", "ar_vsd", "ar_mssd", "ar_mspd", "n_targets", "n_estimates"}``.

    Example: ``evaluate_bop19("/data/lm", "test", "m_lm-test.csv", targets="/data/lm/test_targets_bop19.json")``.
    """
    root, split = bop_io.split_root(Path(root), split)
    records = read_bop_results_csv(results) if isinstance(results, (str, Path)) else list(results)
    wanted = load_targets(targets) if targets else None
    scene_ids = sorted(set(scenes) if scenes is not None else {int(r["scene_id"]) for r in records})
    frames = [f for sid in scene_ids for f in read_shard(bop_io.shard_dir(root, split, sid))]
    if obj_ids is None:
        obj_ids = {k[2] for k in wanted} if wanted else {int(o) for f in frames for o in f.obj_ids}
    obj_ids = {int(o) for o in obj_ids}
    models = _model_tables(root, obj_ids)
    by_image: dict = {}
    for r in records:
        by_image.setdefault((int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])), []).append(r)
    groups: dict = {"vsd": [], "mssd": [], "mspd": []}
    n_targets = 0
    for frame in frames:
        instances = frame.instances()
        for obj_id in sorted(obj_ids):
            tgt = _targets(frame, instances, obj_id, wanted)
            n_targets += len(tgt)
            ests = by_image.get((frame.scene_id, frame.im_id, obj_id), [])
            if not tgt or not ests:
                continue
            K = frame.K
            depth = bop_io.load_depth(frame.depth_path(), float(frame.camera.get("depth_scale", 1.0)))
            errs = [[_instance_errors(e, g, models[obj_id], K, depth, depth.shape[1], vsd_taus)
                     for g in tgt] for e in ests]
            scores = np.array([float(e.get("score", 1.0)) for e in ests])
            for kind in ("mssd", "mspd"):
                groups[kind].append((np.array([[x[kind] for x in row] for row in errs]), scores))
            vsd_all = np.array([[x["vsd"] for x in row] for row in errs])  # (est, tgt, tau)
            groups["vsd"].append((vsd_all, scores))
    ar_vsd = float(np.mean([average_recall([(e[:, :, i], s) for e, s in groups["vsd"]], VSD_THRESHOLDS, n_targets)
                            for i in range(len(vsd_taus))]))
    ar_mssd = average_recall(groups["mssd"], MSSD_THRESHOLDS, n_targets)
    ar_mspd = average_recall(groups["mspd"], MSPD_THRESHOLDS_PX, n_targets)
    return {"ar": (ar_vsd + ar_mssd + ar_mspd) / 3.0, "ar_vsd": ar_vsd, "ar_mssd": ar_mssd, "ar_mspd": ar_mspd,
            "n_targets": n_targets, "n_estimates": len(records)}
