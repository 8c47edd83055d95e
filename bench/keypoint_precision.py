"""How precise are an ``aspect_keypoints`` network's keypoints, and how precise must they be?

For held-out crops cut around the ground-truth boxes (the method's own ``image_size`` and ``bbox_pad``), prints:

1. **The network**: the median angle between the predicted and the true vector field on the object's pixels,
   the voted keypoints' median distance from the true projections (and the share within 3 px; and voted on the
   true mask instead of the predicted one, which tells the field's error from the segmentation's), and the pose
   that PnP gets from them (median rotation / translation error, ADD(-S)@0.1d), split by whether the aspect
   head picked the true aspect.
2. **What PnP needs**: the same PnP on the true projections of the same keypoints with Gaussian noise of
   ``sigma`` px per coordinate, one row per ``--noise`` value.

Together they say how far the vector field is from the precision a pose accuracy needs.

Usage::

    python bench/keypoint_precision.py RUN/checkpoints/last.pt DATA [--shard 5] [--crops 100] [--noise 0,1,2,3,4,5,8]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from synthgen.pose.metrics import add, adi, re, te
from synthgen.trainers.aspect_inference import aspect_keypoints_3d, estimate_pose, predict
from synthgen.trainers.configs.aspect_keypoints import PnPConfig, VotingConfig
from synthgen.trainers.data import BopShards
from synthgen.trainers.geometry import solve_pose
from synthgen.trainers.nets import object_index_lookup
from synthgen.trainers.registry import checkpoint_setup, read_checkpoint, restore


def field_angle_deg(field: np.ndarray, mask: np.ndarray, keypoints_2d: np.ndarray) -> float:
    """Median angle (deg) between a predicted field (H, W, K, 2) and the unit vectors to ``keypoints_2d`` (K, 2)
    over the pixels of ``mask``."""
    ys, xs = np.nonzero(mask)
    true = keypoints_2d[None] - np.stack([xs, ys], 1)[:, None].astype(np.float64)
    pred = field[ys, xs].astype(np.float64)
    cos = (true * pred).sum(2) / np.maximum(np.linalg.norm(true, axis=2) * np.linalg.norm(pred, axis=2), 1e-12)
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))


def pose_row(found, item: dict, model: dict) -> dict:
    """Rotation / translation error and ADD(-S)@0.1d of a PnP result ``(R, t, inliers)`` or None (a miss)."""
    if found is None:
        return {"re": np.inf, "te": np.inf, "add_ok": False}
    R, t = found[0], np.asarray(found[1], float).reshape(3, 1)
    R_gt, t_gt = item["R"].double().numpy(), item["t"].double().numpy().reshape(3, 1)
    err = (adi if model["symmetric"] else add)(R, t, R_gt, t_gt, model["pts"])
    return {"re": re(R, R_gt), "te": te(t, t_gt), "add_ok": err < 0.1 * model["diameter"]}


def summarise(rows: list[dict]) -> str:
    """``n``, median re / te and the ADD(-S)@0.1d share of ``rows``."""
    if not rows:
        return "0 crops"
    med = {k: float(np.median([r[k] for r in rows])) for k in ("re", "te")}
    return (f"{len(rows)} crops, median re {med['re']:.1f} deg, te {med['te']:.1f} mm, "
            f"ADD(-S)@0.1d {np.mean([r['add_ok'] for r in rows]):.2f}")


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
                   bbox_pad=setup["bbox_pad"], keypoint_set=tab["keypoint_set"])
    items = [ds[int(i)] for i in np.random.default_rng(a.seed).choice(len(ds), min(a.crops, len(ds)), replace=False)]
    models = {o: {"pts": ds.model_points(o), "diameter": ds.diameter(o), "symmetric": len(ds.symmetry_tensor([o])[0]) > 1}
              for o in tab["obj_ids"]}
    lut = object_index_lookup(tab["obj_ids"])
    net_rows = []
    for item in items:
        obj, kp = int(item["obj_id"]), item["keypoints_2d"].numpy().astype(np.float64)
        out = predict(net, item["image"][None], lut[item["obj_id"].view(1)])
        true_aspect = int(item["aspect"]) if tab["aspect"] else None
        picked = int(np.argmax(out["aspect_prob"][0])) if tab["aspect"] else None
        est = estimate_pose(out["prob"][0] > 0.5, out["field"][0], item["K"].double().numpy(),
                            aspect_keypoints_3d(tab, obj, picked), VotingConfig(), PnPConfig(), seed=a.seed)
        dist = np.linalg.norm(est["keypoints_2d"] - kp, axis=1)
        on_true_mask = estimate_pose(item["mask"].numpy() > 0.5, out["field"][0], item["K"].double().numpy(),
                                     aspect_keypoints_3d(tab, obj, picked), VotingConfig(), PnPConfig(), seed=a.seed)
        found = None if est["R"] is None else (est["R"], est["t"])
        net_rows.append({**pose_row(found, item, models[obj]), "aspect_right": picked == true_aspect,
                         "angle": field_angle_deg(out["field"][0], item["mask"].numpy() > 0.5, kp),
                         "kp_px": float(np.nanmedian(dist)), "within3": float(np.mean(dist <= 3.0)),
                         "kp_px_true_mask": float(np.nanmedian(np.linalg.norm(on_true_mask["keypoints_2d"] - kp, axis=1)))})
    print(f"{a.checkpoint} on shard {a.shard} of {a.data}, ground-truth boxes, {len(items)} crops of "
          f"{setup['image_size']} px:")
    print(f"- the network: field angle error {np.median([r['angle'] for r in net_rows]):.1f} deg, voted keypoints "
          f"{np.median([r['kp_px'] for r in net_rows]):.2f} px from the true ones ({np.mean([r['within3'] for r in net_rows]):.0%} "
          f"within 3 px; voted on the true mask {np.median([r['kp_px_true_mask'] for r in net_rows]):.2f} px); "
          f"{summarise(net_rows)}")
    if tab["aspect"]:
        for name, right in (("right", True), ("wrong", False)):
            part = [r for r in net_rows if r["aspect_right"] == right]
            print(f"  - aspect {name}: {summarise(part)}" + (f", voted keypoints {np.median([r['kp_px'] for r in part]):.2f} px"
                                                               if part else ""))
    print("- PnP on the true keypoints with noise:")
    for sigma in (float(s) for s in a.noise.split(",")):
        rows, dists = [], []
        for k, item in enumerate(items):
            obj, kp = int(item["obj_id"]), item["keypoints_2d"].numpy().astype(np.float64)
            uv = kp + np.random.default_rng([a.seed, k]).normal(0.0, sigma, kp.shape)
            P = aspect_keypoints_3d(tab, obj, int(item["aspect"]) if tab["aspect"] else None)
            rows.append(pose_row(solve_pose(P, uv, item["K"].double().numpy(), PnPConfig(), a.seed), item, models[obj]))
            dists.append(float(np.median(np.linalg.norm(uv - kp, axis=1))))
        print(f"  - sigma {sigma:g} px (median keypoint error {np.median(dists):.2f} px): {summarise(rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
