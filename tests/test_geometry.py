"""Pose algebra and the OpenCV <-> Blender camera conversion (pure numpy)."""

import numpy as np

from synthgen.geometry import (blender_camera_intrinsics, blender_to_opencv_camera, camera_anisotropy_matrix,
                               compose, invert, look_at_rotation, opencv_to_blender_camera, project_points,
                               rotation_about_axis)


def test_look_at_points_the_optical_axis_at_target():
    pos, target = np.array([300.0, -800, 400]), np.array([10.0, 20, 30])
    R = look_at_rotation(pos, target)
    t = -R @ pos
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    p = R @ target + t
    assert np.allclose(p[:2], 0) and p[2] > 0
    # world up projects to image up (negative y)
    assert (R @ np.array([0, 0, 1.0]))[1] < 0
    R_down = look_at_rotation(np.array([0, 0, 900.0]), np.zeros(3))
    assert np.allclose(R_down @ np.array([0, 0, -1.0]), [0, 0, 1])


def test_compose_and_invert():
    R1, t1 = rotation_about_axis([1, 2, 3], 0.7), np.array([1.0, 2, 3])
    R2, t2 = rotation_about_axis([0, 1, 0], -1.1), np.array([-5.0, 0, 9])
    R, t = compose(R1, t1, R2, t2)
    x = np.array([0.3, -0.2, 4.0])
    assert np.allclose(R @ x + t, R2 @ (R1 @ x + t1) + t2)
    Ri, ti = invert(R, t)
    assert np.allclose(Ri @ (R @ x + t) + ti, x)


def test_opencv_blender_round_trip_and_axes():
    R = look_at_rotation(np.array([100.0, -500, 300]), np.zeros(3))
    t = -R @ np.array([100.0, -500, 300])
    M = opencv_to_blender_camera(R, t)
    assert np.allclose(M[:3, 3], [100, -500, 300])
    # Blender camera looks down its local -z: that axis must point at the target.
    view = -M[:3, 2]
    assert np.allclose(view, -np.array([100, -500, 300]) / np.linalg.norm([100, -500, 300]))
    # Blender camera local +y is image up = OpenCV -y.
    assert np.allclose(M[:3, 1], -R[1])
    R2, t2 = blender_to_opencv_camera(M)
    assert np.allclose(R2, R) and np.allclose(t2, t)


def test_intrinsics_principal_point_uses_pixel_centre_convention():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    p = blender_camera_intrinsics(K, 640, 480)
    assert p["shift_x"] == 0 and p["shift_y"] == 0 and p["y_scale"] == 1
    assert np.isclose(p["lens"], 500 * 36 / 640)
    K2 = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    p2 = blender_camera_intrinsics(K2, 640, 480)
    assert np.isclose(p2["shift_x"], (319.5 - 325.2611) / 640) and np.isclose(p2["shift_y"], (242.04899 - 239.5) / 640)


def test_anisotropy_matrix_turns_fx_projection_into_fy_projection():
    K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    R = look_at_rotation(np.array([300.0, -800, 400]), np.zeros(3))
    t = -R @ np.array([300.0, -800, 400])
    M = opencv_to_blender_camera(R, t)
    A = camera_anisotropy_matrix(M, K[1, 1] / K[0, 0])
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 80
    stretched = (A @ np.c_[pts, np.ones(20)].T).T[:, :3]
    Kx = K.copy()
    Kx[1, 1] = K[0, 0]
    uv_true, z_true = project_points(pts, K, R, t)
    uv_s, z_s = project_points(stretched, Kx, R, t)
    assert np.allclose(uv_true, uv_s, atol=1e-9) and np.allclose(z_true, z_s)
