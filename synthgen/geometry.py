"""Rigid transforms, pinhole projection and camera-convention conversions (pure numpy).

Conventions used everywhere in synthgen:

* Poses are ``(R, t)`` pairs mapping points ``x_dst = R @ x_src + t``; translations in millimetres.
* Cameras follow OpenCV: x right, y down, z forward; integer pixel coordinates are pixel centres.
* Blender cameras look down their local -z with y up. :func:`opencv_to_blender_camera` and
  :func:`blender_to_opencv_camera` are the only places that know this.
"""

from __future__ import annotations

import numpy as np

# Rotation that turns an OpenCV camera frame into a Blender camera frame (and back: it is its own inverse).
CV_TO_BLENDER_CAM = np.diag([1.0, -1.0, -1.0])


def as_rotation(R) -> np.ndarray:
    """Return ``R`` as a float (3, 3) array; accepts the 9-element row-major lists of BOP JSON.

    Example: ``as_rotation(scene_gt[0]["cam_R_m2c"])``.
    """
    return np.asarray(R, dtype=np.float64).reshape(3, 3)


def compose(R_ab: np.ndarray, t_ab: np.ndarray, R_bc: np.ndarray, t_bc: np.ndarray):
    """Compose two poses: ``a->b`` followed by ``b->c`` gives ``a->c``.

    Example: ``R_m2c, t_m2c = compose(R_m2w, t_m2w, R_w2c, t_w2c)``.
    """
    R_ab, R_bc = as_rotation(R_ab), as_rotation(R_bc)
    return R_bc @ R_ab, R_bc @ np.asarray(t_ab, float).reshape(3) + np.asarray(t_bc, float).reshape(3)


def invert(R: np.ndarray, t: np.ndarray):
    """Invert a rigid pose ``(R, t)``.

    Example: ``R_c2w, t_c2w = invert(R_w2c, t_w2c)``.
    """
    R = as_rotation(R)
    return R.T, -R.T @ np.asarray(t, float).reshape(3)


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply pose ``(R, t)`` to (N, 3) points.

    Example: ``pts_cam = transform_points(model_pts, R_m2c, t_m2c)``.
    """
    return np.asarray(points, float) @ as_rotation(R).T + np.asarray(t, float).reshape(1, 3)


def project_points(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Project (N, 3) model points with pose ``(R, t)`` and intrinsics ``K``.

    Returns ``(uv, z)``: (N, 2) pixel coordinates (OpenCV, pixel centres at integers) and (N,) depths.

    Example: ``uv, z = project_points(vertices, K, R_m2c, t_m2c)``.
    """
    cam = transform_points(points, R, t)
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        hom = cam @ np.asarray(K, float).reshape(3, 3).T
        uv = hom[:, :2] / hom[:, 2:3]
    return uv, z


def look_at_rotation(cam_pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera rotation (OpenCV convention) of a camera at ``cam_pos`` looking at ``target``.

    The camera's -y axis (image up) is aligned as closely as possible with ``up``; when the viewing
    direction is parallel to ``up`` the world y axis is used instead, so straight-down views are defined.

    Example: ``R_w2c = look_at_rotation(np.array([0, -800, 400.]), np.zeros(3))``.
    """
    z = np.asarray(target, float) - np.asarray(cam_pos, float)
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    if abs(np.dot(z, up) / np.linalg.norm(up)) > 1 - 1e-9:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    # Rows are the camera axes expressed in world coordinates.
    return np.stack([x, y, z])


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation matrix for a rotation of ``angle_rad`` about ``axis``.

    Example: ``R = rotation_about_axis([0, 0, 1], np.pi)``.
    """
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def opencv_to_blender_camera(R_w2c: np.ndarray, t_w2c: np.ndarray) -> np.ndarray:
    """Blender camera ``matrix_world`` (4x4, camera-to-world, Blender camera axes) from an OpenCV w2c pose.

    Units are whatever ``t_w2c`` uses; the Blender layer converts mm to metres itself.

    Example: ``cam_obj.matrix_world = Matrix(opencv_to_blender_camera(R_w2c, t_w2c / 1000))``.
    """
    R_c2w, t_c2w = invert(R_w2c, t_w2c)
    M = np.eye(4)
    M[:3, :3] = R_c2w @ CV_TO_BLENDER_CAM
    M[:3, 3] = t_c2w
    return M


def blender_to_opencv_camera(matrix_world: np.ndarray):
    """Inverse of :func:`opencv_to_blender_camera`: OpenCV ``(R_w2c, t_w2c)`` from a Blender camera matrix.

    Example: ``R_w2c, t_w2c = blender_to_opencv_camera(np.array(cam_obj.matrix_world))``.
    """
    M = np.asarray(matrix_world, float)
    R_c2w = M[:3, :3] @ CV_TO_BLENDER_CAM
    return invert(R_c2w, M[:3, 3])


def blender_camera_intrinsics(K: np.ndarray, width: int, height: int) -> dict:
    """Blender camera settings that reproduce OpenCV intrinsics ``K`` exactly.

    Returns a dict with ``sensor_fit`` ("HORIZONTAL"), ``sensor_width`` (mm, arbitrary but fixed),
    ``lens`` (mm), ``shift_x``, ``shift_y`` and ``y_scale``.

    Blender's optical axis with zero shift passes through the image centre, which in OpenCV's
    pixel-centre convention is ``((W - 1) / 2, (H - 1) / 2)`` — not ``(W / 2, H / 2)``. With a
    horizontal sensor fit, shifts are in units of the image width.

    ``fx != fy`` is not done with Blender's pixel aspect (Blender 5.0 then fails to write multilayer
    EXR files), but by rendering with ``f = fx`` and square pixels while scaling the scene by
    ``y_scale = fy / fx`` along the camera's y axis (see :func:`camera_anisotropy_matrix`). That
    reproduces ``K`` exactly and leaves planar depth unchanged.

    Example: ``blender_camera_intrinsics(K, 640, 480)["lens"]``.
    """
    K = np.asarray(K, float).reshape(3, 3)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    sensor_width = 36.0
    return {
        "sensor_fit": "HORIZONTAL",
        "sensor_width": sensor_width,
        "lens": fx * sensor_width / width,
        "shift_x": ((width - 1) / 2.0 - cx) / width,
        "shift_y": (cy - (height - 1) / 2.0) / width,
        "y_scale": fy / fx,
    }


def camera_anisotropy_matrix(cam_matrix_world: np.ndarray, y_scale: float) -> np.ndarray:
    """World-space 4x4 transform that stretches the scene by ``y_scale`` along the camera's y axis.

    Every scene object (not the camera) must be rendered under this matrix to get ``fy != fx`` with
    square pixels; see :func:`blender_camera_intrinsics`. Identity when ``y_scale == 1``. It is a shear
    in world coordinates, so it cannot be set as one Blender object's ``matrix_world`` (loc/rot/scale
    drops the shear); ``synthgen.blender.scene`` splits it into ``C @ S`` on an outer empty and ``C^-1``
    as the inner empty's parent inverse.

    Example: ``np.allclose(camera_anisotropy_matrix(cam_M, 1.0), np.eye(4))``.
    """
    C = np.asarray(cam_matrix_world, float)
    S = np.diag([1.0, float(y_scale), 1.0, 1.0])
    return C @ S @ np.linalg.inv(C)
