"""BOP19 average recall: matching, VSD, and the score of known estimates on a rendered dataset."""

from __future__ import annotations

import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.pose.bop19 import (MSSD_THRESHOLDS, average_recall, depth_to_distance, evaluate_bop19, match_estimates,
                            vsd)
from synthgen.geometry import rotation_about_axis
from synthgen.raster import rasterize


def _box(size=(60.0, 40.0, 30.0)):
    """A closed box mesh centred at the origin (mm)."""
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], np.float64)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])
T = np.array([0.0, 0.0, 600.0])


def test_match_estimates_is_greedy_by_score_and_one_to_one():
    errors = np.array([[0.1, 0.2], [0.05, 0.9]])
    # The better-scored second estimate takes target 0; the first then takes target 1 (0.2 < 0.3).
    assert match_estimates(errors, np.array([0.5, 0.9]), 0.3) == 2
    # At a threshold of 0.15 the first estimate's only candidate left (0.2) is too far.
    assert match_estimates(errors, np.array([0.5, 0.9]), 0.15) == 1
    # No more estimates are considered than there are targets.
    assert match_estimates(np.array([[0.9], [0.01]]), np.array([1.0, 0.5]), 0.3) == 0


def test_average_recall_of_a_shift_counts_the_thresholds_above_it():
    # One estimate at a relative error of 0.12: correct for thresholds 0.15 ... 0.50, 8 of 10.
    assert average_recall([(np.array([[0.12]]), np.array([1.0]))], MSSD_THRESHOLDS, 1) == pytest.approx(0.8)
    # A missed target halves it.
    assert average_recall([(np.array([[0.12]]), np.array([1.0]))], MSSD_THRESHOLDS, 2) == pytest.approx(0.4)


def test_vsd_is_zero_for_the_gt_pose_and_one_without_overlap():
    v, f = _box()
    depth = rasterize(v, f, K, np.eye(3), T, 160, 120).depth
    assert np.allclose(vsd(np.eye(3), T, np.eye(3), T, depth, K, v, f, 78.1), 0.0)
    far = T + np.array([150.0, 0, 0])
    assert np.allclose(vsd(np.eye(3), far, np.eye(3), T, depth, K, v, f, 78.1), 1.0)


def test_vsd_grows_with_depth_error_through_the_taus():
    v, f = _box()
    depth = rasterize(v, f, K, np.eye(3), T, 160, 120).depth
    # 20 mm behind: every shared pixel is 20 mm (0.256 d) off, so tau <= 0.25 counts it as wrong.
    e = vsd(np.eye(3), T + [0, 0, 20.0], np.eye(3), T, depth, K, v, f, 78.1)
    assert e[0] > 0.9 and e[-1] < 0.3 and np.all(np.diff(e) <= 1e-12)


def test_depth_to_distance_is_the_norm_of_the_back_projected_point():
    depth = np.full((120, 160), 500.0)
    dist = depth_to_distance(depth, K)
    u, v = 10, 100
    p = np.array([(u - 80) / 500.0 * 500, (v - 60) / 500.0 * 500, 500.0])
    assert dist[v, u] == pytest.approx(np.linalg.norm(p))


@pytest.mark.bpy
def test_gt_estimates_score_one_and_rotated_ones_score_less(tiny_dataset):
    shard = bop_io.shard_dir(tiny_dataset, "train_pbr", 0)
    scene_gt = bop_io.load_json(bop_io.scene_gt_path(shard), keys_to_int=True)
    exact, rotated = [], []
    for im_id, gts in scene_gt.items():
        for gt_id, g in enumerate(gts):
            R = np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3)
            t = np.asarray(g["cam_t_m2c"], np.float64)
            exact.append({"scene_id": 0, "im_id": im_id, "obj_id": g["obj_id"], "score": 1.0, "R_est": R, "t_est": t,
                          "gt_id": gt_id})
            rotated.append(dict(exact[-1], R_est=R @ rotation_about_axis([0.3, 1.0, 0.2], np.radians(40))))
    perfect = evaluate_bop19(tiny_dataset, "train_pbr", exact, scenes=[0])
    assert perfect["n_targets"] >= 1
    assert perfect["ar_mssd"] == pytest.approx(1.0) and perfect["ar_mspd"] == pytest.approx(1.0)
    assert perfect["ar_vsd"] > 0.97  # Blender's depth against the reference rasteriser: a few edge pixels
    worse = evaluate_bop19(tiny_dataset, "train_pbr", rotated, scenes=[0])
    assert worse["ar"] < perfect["ar"] - 0.2
    info = bop_io.load_json(bop_io.scene_gt_info_path(shard), keys_to_int=True)
    visible = [e for e in exact if info[e["im_id"]][e["gt_id"]]["visib_fract"] >= 0.1][:1]
    missing = evaluate_bop19(tiny_dataset, "train_pbr", visible, scenes=[0])
    assert missing["ar_mssd"] == pytest.approx(1.0 / perfect["n_targets"])
