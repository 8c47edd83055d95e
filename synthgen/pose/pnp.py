"""Pose from 2D-3D correspondences (PnP), optionally robust (RANSAC), refined by Levenberg-Marquardt.

Thesis §4.4.2 / §4.5.3: the pose is estimated from the voted, high-confidence keypoints with EPnP
(inside RANSAC) or with Lambda-Twist P3P (Persson & Nordberg 2018). Solvers:

* ``"epnp"`` - OpenCV ``SOLVEPNP_EPNP`` (at least 4 points).
* ``"sqpnp"`` - OpenCV ``SOLVEPNP_SQPNP`` (globally optimal, at least 3 points).
* ``"iterative"`` - OpenCV ``SOLVEPNP_ITERATIVE`` (DLT / homography initialisation + LM; at least 4
  points; with 4-5 non-coplanar points, where OpenCV's DLT needs 6, it starts from SQPnP).
* ``"lambdatwist"`` - Lambda-Twist P3P in PoseLib's LO-RANSAC (optional ``poselib`` package,
  ``pip install poselib``; at least 3 points). PoseLib's pinhole model ignores the skew ``K[0, 1]``
  (zero in BOP data); the final LM refinement uses the full ``K``.

With ``ransac=True`` OpenCV's ``solvePnPRansac`` (or PoseLib's RANSAC) picks the consensus set; the
pose is then refined on the inliers with ``cv2.solvePnPRefineLM`` and the returned inliers are the
correspondences whose reprojection error under the final pose is below ``reprojection_error`` px.
When RANSAC finds no consensus the pose from all correspondences is returned instead (check
``len(inliers)``). Poses follow :mod:`synthgen.geometry`: ``x_cam = R @ x_model + t``, OpenCV camera.
"""

from __future__ import annotations

import numpy as np

from synthgen.geometry import project_points

__all__ = ["PNP_METHODS", "reprojection_errors", "solve_pnp"]

# Minimum number of correspondences per method.
PNP_METHODS = {"epnp": 4, "sqpnp": 3, "iterative": 4, "lambdatwist": 3}


def _cv2():
    import cv2

    return cv2


def _flag(method: str) -> int:
    cv2 = _cv2()
    return {"epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP, "iterative": cv2.SOLVEPNP_ITERATIVE}[method]


def reprojection_errors(points_3d, points_2d, K, R, t) -> np.ndarray:
    """Pixel distances (N,) between ``points_2d`` and ``points_3d`` projected with pose ``(R, t)``.

    Example: ``err = reprojection_errors(kp3d, kp2d, K, R, t); inliers = np.nonzero(err < 3)[0]``.
    """
    uv, z = project_points(np.asarray(points_3d, float).reshape(-1, 3), K, R, np.asarray(t, float).reshape(3))
    err = np.linalg.norm(uv - np.asarray(points_2d, float).reshape(-1, 2), axis=1)
    return np.where(z > 0, err, np.inf)


def _solve_direct(P, uv, K, dist, method):
    """Non-robust OpenCV solve on all given points: (rvec, tvec)."""
    cv2 = _cv2()
    if method == "iterative":
        try:
            ok, rvec, tvec = cv2.solvePnP(P, uv, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
            if ok:
                return rvec, tvec
        except cv2.error:
            pass  # OpenCV's DLT initialisation needs 6 non-coplanar points: start from SQPnP instead.
        ok, rvec, tvec = cv2.solvePnP(P, uv, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        ok, rvec, tvec = cv2.solvePnP(P, uv, K, dist, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        ok, rvec, tvec = cv2.solvePnP(P, uv, K, dist, flags=_flag(method))
    if not ok:
        raise RuntimeError(f"solve_pnp: cv2.solvePnP ({method}) failed on {len(P)} points")
    return rvec, tvec


def _solve_poselib(P, uv, K, ransac, reprojection_error, iterations, seed):
    """Lambda-Twist P3P + LO-RANSAC + bundle adjustment in PoseLib: (R, t, inlier mask)."""
    try:
        import poselib
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "solve_pnp(method='lambdatwist') needs the optional PoseLib package: pip install poselib"
        ) from exc
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    camera = {
        "model": "PINHOLE",
        "width": int(max(1, round(2 * cx + 1))),
        "height": int(max(1, round(2 * cy + 1))),
        "params": [float(fx), float(fy), float(cx), float(cy)],
    }
    thr = float(reprojection_error) if ransac else 1e12
    ransac_opt = {
        "max_reproj_error": thr,
        "max_iterations": int(iterations),
        "min_iterations": int(min(iterations, 100)),
        "seed": int(seed),
    }
    pose, info = poselib.estimate_absolute_pose(list(uv), list(P), camera, ransac_opt, {})
    R = np.asarray(pose.R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(pose.t, dtype=np.float64).reshape(3)
    mask = np.asarray(info.get("inliers", np.ones(len(P), bool)), dtype=bool).reshape(-1)
    return R, t, mask


def solve_pnp(
    points_3d,
    points_2d,
    K,
    method: str = "epnp",
    ransac: bool = True,
    reprojection_error: float = 3.0,
    iterations: int = 500,
    seed: int = 0,
    dist_coeffs=None,
):
    """Estimate the pose ``(R, t)`` that projects ``points_3d`` onto ``points_2d`` with intrinsics ``K``.

    Args:
        points_3d: (N, 3) model points (any unit; ``t`` comes back in the same unit).
        points_2d: (N, 2) pixel coordinates (x, y), OpenCV convention (pixel centres at integers).
        K: 3x3 intrinsics (or a 9-list).
        method: ``"epnp"`` (>= 4 points), ``"sqpnp"`` (>= 3), ``"iterative"`` (>= 4) or
            ``"lambdatwist"`` (>= 3, needs ``pip install poselib``).
        ransac: reject outliers with RANSAC (needs >= 4 points with the OpenCV solvers; with exactly
            3 points a direct solve is used).
        reprojection_error: RANSAC inlier threshold in pixels (also used to report ``inliers``).
        iterations: RANSAC iterations (upper bound for PoseLib).
        seed: RNG seed (``cv2.setRNGSeed`` / PoseLib's seed): results are deterministic for a seed.
        dist_coeffs: optional OpenCV distortion coefficients (None: no distortion; not supported by
            ``lambdatwist``).

    Returns:
        ``(R (3, 3), t (3,), inliers)``: model-to-camera pose and the int indices of the inlier
        correspondences (all indices when ``ransac`` is False).

    Raises:
        ValueError: unknown method, mismatched shapes, or too few points for the method.

    Example: ``R, t, inl = solve_pnp(kp_model_mm, kp_voted_px, K, method="epnp", reprojection_error=5)``.
    """
    cv2 = _cv2()
    method = str(method).lower()
    if method not in PNP_METHODS:
        raise ValueError(f"solve_pnp: unknown method {method!r}; choose one of {sorted(PNP_METHODS)}")
    P = np.ascontiguousarray(np.asarray(points_3d, dtype=np.float64).reshape(-1, 3))
    uv = np.ascontiguousarray(np.asarray(points_2d, dtype=np.float64).reshape(-1, 2))
    if len(P) != len(uv):
        raise ValueError(f"solve_pnp: {len(P)} 3D points but {len(uv)} 2D points")
    n_min = PNP_METHODS[method]
    if len(P) < n_min:
        raise ValueError(f"solve_pnp: method {method!r} needs at least {n_min} correspondences, got {len(P)}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(uv))):
        raise ValueError("solve_pnp: points contain NaN or inf")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    dist = None if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64).ravel()
    cv2.setRNGSeed(int(seed))
    all_idx = np.arange(len(P))

    if method == "lambdatwist":
        if dist is not None and np.any(dist != 0):
            raise ValueError("solve_pnp: method 'lambdatwist' does not support distortion coefficients")
        R, t, mask = _solve_poselib(P, uv, K, ransac, reprojection_error, iterations, seed)
        rvec, tvec = cv2.Rodrigues(R)[0], t.reshape(3, 1).copy()
        inl = np.nonzero(mask)[0] if ransac else all_idx
        if len(inl) < 3:
            inl = all_idx
    else:
        inl = all_idx
        rvec = tvec = None
        if ransac and len(P) >= 4:
            try:
                ok, rvec, tvec, found = cv2.solvePnPRansac(
                    P, uv, K, dist, iterationsCount=int(iterations), reprojectionError=float(reprojection_error),
                    confidence=0.999, flags=_flag(method))
            except cv2.error:
                ok, found = False, None
            if ok and found is not None and len(found) >= n_min:
                inl = np.sort(np.asarray(found, dtype=np.int64).ravel())
            else:
                rvec = tvec = None
        if rvec is None:
            rvec, tvec = _solve_direct(P, uv, K, dist, method)

    # Levenberg-Marquardt refinement on the inliers.
    if len(inl) >= 3:
        rvec, tvec = cv2.solvePnPRefineLM(P[inl], uv[inl], K, dist, np.asarray(rvec, np.float64).reshape(3, 1),
                                          np.asarray(tvec, np.float64).reshape(3, 1))
    R = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    t = np.asarray(tvec, dtype=np.float64).reshape(3)
    if ransac:
        if dist is None or not np.any(dist):
            err = reprojection_errors(P, uv, K, R, t)
        else:
            proj, _ = cv2.projectPoints(P, cv2.Rodrigues(R)[0], t, K, dist)
            err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
        inliers = np.nonzero(err < float(reprojection_error))[0]
    else:
        inliers = all_idx
    return R, t, inliers
