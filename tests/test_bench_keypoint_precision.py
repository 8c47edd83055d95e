"""bench/keypoint_precision.py: its measures (field angle, pose row) and a run on a one-epoch network of the tiny dataset."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["image_size=64", "backbone.width_mult=0.35", "decoder.channels=[32,16,16,16]", "decoder.aspect_hidden=32",
         "voting.n_hypotheses=64", "progress=false", "workers=0", "threads=1"]


def _bench():
    spec = importlib.util.spec_from_file_location("keypoint_precision", ROOT / "bench" / "keypoint_precision.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_field_angle_is_zero_for_the_true_field_and_180_for_its_opposite():
    from synthgen.pose.voting import keypoint_vector_field

    bench, mask = _bench(), np.zeros((20, 30), bool)
    mask[5:15, 8:22] = True
    kp = np.array([[3.0, 2.0], [25.5, 17.0]])
    field = keypoint_vector_field(kp, mask)
    assert bench.field_angle_deg(field, mask, kp) == pytest.approx(0.0, abs=1e-3)
    assert bench.field_angle_deg(-field, mask, kp) == pytest.approx(180.0, abs=1e-3)
    turned = np.stack([-field[..., 1], field[..., 0]], -1)  # every vector turned by 90 degrees
    assert bench.field_angle_deg(turned, mask, kp) == pytest.approx(90.0, abs=1e-3)
    mixed = field.copy()
    mixed[..., 1, :] *= -1  # channel 1 reversed, channel 0 exact
    per_channel = np.median(bench.field_angles_deg(mixed, mask, kp), axis=0)
    np.testing.assert_allclose(per_channel, [0.0, 180.0], atol=1e-3)


def test_pose_row_counts_add_within_a_tenth_of_the_diameter_and_adi_for_symmetric_objects():
    bench = _bench()
    square = np.array([[50.0, 0, 0], [-50, 0, 0], [0, 50, 0], [0, -50, 0]])  # symmetric under 90 deg about z
    model = {"pts": square, "diameter": 100.0, "symmetric": False}
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    near, far = (R, t + [0, 0, 9.9]), (R, t + [0, 0, 10.1])
    assert bench.pose_row(near, R, t, model)["add_ok"] and not bench.pose_row(far, R, t, model)["add_ok"]
    assert bench.pose_row(far, R, t, model)["te"] == pytest.approx(10.1)
    turned = (np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), t)
    assert not bench.pose_row(turned, R, t, model)["add_ok"]  # ADD: every point moved by 70 mm
    assert bench.pose_row(turned, R, t, {**model, "symmetric": True})["add_ok"]  # ADI: the same point set
    assert bench.pose_row(turned, R, t, model)["re"] == pytest.approx(90.0)
    assert bench.pose_row(None, R, t, model) == {"re": np.inf, "te": np.inf, "add_ok": False}


@pytest.mark.bpy
def test_keypoint_precision_reports_the_network_and_exact_pnp(tiny_dataset, tmp_path, capsys):
    from synthgen.trainers.aspect_keypoints import main

    run = tmp_path / "ak"
    assert main([f"data={tiny_dataset}", f"out={run}", "epochs=1", "batch_size=2", "holdout=0", *SMALL]) == 0
    capsys.readouterr()
    assert _bench().main([str(run / "checkpoints" / "last.pt"), str(tiny_dataset), "--shard", "1", "--crops", "3",
                          "--noise", "0,4"]) == 0
    out = capsys.readouterr().out
    angle = float(re.search(r"field angle error ([0-9.]+) deg", out).group(1))
    assert 0.0 <= angle <= 180.0
    assert "aspect right:" in out and "aspect wrong:" in out
    channels = re.search(r"by keypoint channel \(thesis set, stored order; median over crops\): ([0-9. ]+) deg", out)
    assert channels, out
    per_channel = [float(a) for a in channels.group(1).split()]
    assert len(per_channel) == 13 and all(0.0 <= a <= 180.0 for a in per_channel)
    # The true keypoints give PnP the exact pose; noise of 4 px per coordinate moves them by a median 4 * sqrt(2 ln 2) = 4.7 px.
    exact = re.search(r"sigma 0 px \(median keypoint error 0.00 px\): [23] crops, median re ([0-9.]+) deg, te ([0-9.]+) mm, "
                      r"ADD\(-S\)@0.1d 1.00", out)
    assert exact, out
    assert float(exact.group(1)) < 0.1 and float(exact.group(2)) < 0.1
    noisy = float(re.search(r"sigma 4 px \(median keypoint error ([0-9.]+) px\)", out).group(1))
    assert 1.0 < noisy < 10.0
