"""A test that fails when learning breaks: a few hundred steps on rendered data beat the constant prediction.

The fixture is one asymmetric builtin object (obj 3) rendered at 160x120 from every azimuth (elevation
20-50 deg, no roll), 4 shards of 40 images; the last shard is held out. ``direct_pose`` (GT-box crops of
64 px, a narrow network, 450 steps of batch 8) must bring the held-out median rotation error well below
that of predicting the mean training pose for every image (the constant baseline, about 60 deg on this
pose range), scored on GT-oracle crops (``eval.crops=gt_oracle``: the rotation, not the tiny budget's
segmentation head, is under test). Measured before SITE / allocentric outputs: 20.3 / 21.8 / 19.3 deg
for seeds 0 / 1 / 2; with them (seed 0) 21.8 deg, and 30.6 deg on detected crops. The threshold is
0.6 x baseline, about 35 deg. A broken data path (crop, K, labels, augmentation), loss or optimiser leaves the network
at the baseline. (The thesis' exponential quaternion regulariser reaches 28-34 deg in this budget, so
the test trains without it; the regulariser has its own unit tests.)
"""

from __future__ import annotations

import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.pose.metrics import mean_pose, re_te_sym, symmetry_transformations
from synthgen.models import load_models

from .conftest import run_cli, tiny_overrides

pytestmark = pytest.mark.bpy

SHARDS, PER_SHARD = 4, 40


@pytest.fixture(scope="module")
def azimuth_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("learning") / "ds"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(
        out, f"num_images={SHARDS * PER_SHARD}", f"frames_per_shard={PER_SHARD}", "workers=2", "objects.obj_ids=[3]",
        "views.elevation_min=20", "views.elevation_max=50", "views.inplane_rot_max=0", "seed=3"))
    assert result.returncode == 0, result.stderr
    return out


def _poses(root, shards):
    out = []
    for sid in shards:
        gts = bop_io.load_json(bop_io.scene_gt_path(bop_io.shard_dir(root, "train_pbr", sid)), keys_to_int=True)
        out += [(np.asarray(g["cam_R_m2c"], float).reshape(3, 3), np.asarray(g["cam_t_m2c"], float))
                for _, insts in sorted(gts.items()) for g in insts]
    return out


def _constant_median_re(root) -> float:
    train, held = _poses(root, range(SHARDS - 1)), _poses(root, [SHARDS - 1])
    R0, t0 = mean_pose([p[0] for p in train], [p[1] for p in train])
    syms = symmetry_transformations(load_models(root / "models")[0].info)
    return float(np.median([re_te_sym(R0, t0, R, t, syms)[0] for R, t in held]))


def test_direct_pose_beats_the_constant_prediction_on_held_out_images(azimuth_dataset, tmp_path):
    from synthgen.trainers import cli, direct_pose

    baseline = _constant_median_re(azimuth_dataset)
    assert baseline > 45.0  # the pose range is wide enough for the test to mean something
    cfg = cli.load_config(direct_pose, [f"data={azimuth_dataset}", f"out={tmp_path / 'run'}", "crop=bbox", "image_size=64",
                       "epochs=30", "batch_size=8", "workers=0", "threads=1", "progress=false", "seed=0",
                       "val_every=0", "iou=false", "model.stem=[16,32,48]", "model.blocks=2", "model.layers=2",
                       "model.growth=16", "model.fc=128", "model.dropout=0.0", "optim.lr=2e-3", "optim.lr_step=20",
                       "augment.occlusion_prob=0", "loss.regularizer=none", "eval.crops=gt_oracle"])
    summary = direct_pose.train(cfg)
    assert summary["n"] == PER_SHARD
    assert summary["median_re_deg"] < 0.6 * baseline, (summary["median_re_deg"], baseline)
