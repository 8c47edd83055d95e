"""PnP recovers known poses from perfect, noisy and outlier-contaminated correspondences."""

import numpy as np
import pytest

from synthgen.geometry import project_points, rotation_about_axis
from synthgen.pose.metrics import re, te
from synthgen.pose.pnp import reprojection_errors, solve_pnp

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
R_GT = rotation_about_axis([0.3, -1.0, 0.5], 0.8)
T_GT = np.array([30.0, -20.0, 700.0])
OPENCV_METHODS = ["epnp", "sqpnp", "iterative"]


def keypoints(n=13, seed=0):
    P = np.random.default_rng(seed).uniform(-60, 60, (n, 3))
    uv, _ = project_points(P, K, R_GT, T_GT)
    return P, uv


def rot_err_rad(R):
    return np.radians(re(R, R_GT))


@pytest.mark.parametrize("method", OPENCV_METHODS)
@pytest.mark.parametrize("ransac", [True, False])
def test_perfect_keypoints_give_the_exact_pose(method, ransac):
    P, uv = keypoints()
    R, t, inl = solve_pnp(P, uv, K, method=method, ransac=ransac)
    assert R.shape == (3, 3) and t.shape == (3,)
    assert rot_err_rad(R) < 1e-6 and te(t, T_GT) < 1e-4
    assert np.array_equal(inl, np.arange(len(P)))


@pytest.mark.parametrize("method", OPENCV_METHODS)
def test_minimal_point_counts(method):
    P, uv = keypoints(4, seed=1)
    R, t, _ = solve_pnp(P, uv, K, method=method)
    assert rot_err_rad(R) < 1e-6 and te(t, T_GT) < 1e-4
    with pytest.raises(ValueError, match="at least"):
        solve_pnp(P[:2], uv[:2], K, method=method)
    if method != "sqpnp":
        with pytest.raises(ValueError, match="at least 4"):
            solve_pnp(P[:3], uv[:3], K, method=method)


def test_bad_arguments():
    P, uv = keypoints()
    with pytest.raises(ValueError, match="unknown method"):
        solve_pnp(P, uv, K, method="p4pf")
    with pytest.raises(ValueError, match="3D points but"):
        solve_pnp(P, uv[:-1], K)


@pytest.mark.parametrize("method", OPENCV_METHODS)
def test_one_pixel_noise_gives_a_small_error(method):
    P, uv = keypoints()
    for seed in range(5):
        noisy = uv + np.random.default_rng(seed).normal(0.0, 1.0, uv.shape)
        R, t, inl = solve_pnp(P, noisy, K, method=method)
        assert re(R, R_GT) < 3.0  # degrees
        assert te(t, T_GT) < 25.0  # mm, at 700 mm
        assert len(inl) >= 11
        assert np.sqrt(np.mean(reprojection_errors(P, noisy, K, R, t) ** 2)) < 2.0  # ~sqrt(2) expected


@pytest.mark.parametrize("method", OPENCV_METHODS)
def test_ransac_rejects_30_percent_outliers(method):
    P, uv = keypoints(60, seed=2)
    rng = np.random.default_rng(5)
    outlier = np.zeros(len(P), bool)
    outlier[rng.choice(len(P), 18, replace=False)] = True
    bad = uv.copy()
    bad[outlier] = rng.uniform([0, 0], [640, 480], (outlier.sum(), 2))
    bad[outlier] += np.sign(bad[outlier] - uv[outlier]) * 20.0  # every outlier at least 20 px off
    noisy = bad + np.where(outlier[:, None], 0.0, rng.normal(0, 0.5, uv.shape))
    R, t, inl = solve_pnp(P, noisy, K, method=method, ransac=True, reprojection_error=3.0)
    assert re(R, R_GT) < 1.0 and te(t, T_GT) < 10.0
    assert set(inl) == set(np.nonzero(~outlier)[0])
    # exact inliers: exact pose
    R, t, _ = solve_pnp(P, bad, K, method=method)
    assert rot_err_rad(R) < 1e-6 and te(t, T_GT) < 1e-4
    # without RANSAC the outliers ruin it
    R, t, _ = solve_pnp(P, bad, K, method=method, ransac=False)
    assert te(t, T_GT) > 1.0


def test_deterministic_for_a_seed():
    P, uv = keypoints(40, seed=3)
    uv = uv.copy()
    uv[::3] += 50.0
    a = solve_pnp(P, uv, K, seed=7)
    b = solve_pnp(P, uv, K, seed=7)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])


def test_units_follow_the_3d_points():
    P, uv = keypoints()
    R, t, _ = solve_pnp(P / 1000.0, uv, K)  # metres in, metres out
    assert np.allclose(t, T_GT / 1000.0, atol=1e-7)


def test_lambdatwist_with_poselib():
    pytest.importorskip("poselib")
    P, uv = keypoints(30, seed=4)
    bad = uv.copy()
    bad[:9] += 40.0
    R, t, inl = solve_pnp(P, bad, K, method="lambdatwist")
    assert rot_err_rad(R) < 1e-6 and te(t, T_GT) < 1e-4
    assert set(inl) == set(range(9, 30))
    R, t, _ = solve_pnp(P[:3], uv[:3], K, method="lambdatwist", ransac=False)
    assert R.shape == (3, 3)


def test_lambdatwist_without_poselib_says_how_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "poselib", None)  # makes "import poselib" fail
    P, uv = keypoints()
    with pytest.raises(ImportError, match="pip install poselib"):
        solve_pnp(P, uv, K, method="lambdatwist")
