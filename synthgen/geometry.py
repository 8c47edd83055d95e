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


def view_direction(elevation_deg, azimuth_deg) -> np.ndarray:
    """Unit direction(s) from the target to the camera, (..., 3), at ``elevation_deg`` above the xy-plane
    (z up) and ``azimuth_deg`` from +x towards +y: the direction part of a view (:func:`view_pose`).

    Example: ``view_direction(90.0, 0.0)  # array([0., 0., 1.]) up to rounding``.
    """
    el, az = np.deg2rad(np.asarray(elevation_deg, float)), np.deg2rad(np.asarray(azimuth_deg, float))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def view_pose(distance: float, direction, inplane_deg: float, target, look_at):
    """World-to-camera pose ``(R_w2c, t_w2c)`` of a view: the camera at ``target + distance * direction``
    (``direction`` a unit vector, e.g. :func:`view_direction`) looks at ``look_at`` (the target, or the
    target plus a jitter) and is rolled by ``inplane_deg`` about its optical axis. :func:`pose_view` inverts it.

    Example: ``R, t = view_pose(800.0, view_direction(30.0, 45.0), 10.0, np.zeros(3), np.zeros(3))``.
    """
    cam_pos = np.asarray(target, float) + distance * np.asarray(direction, float)
    R_w2c = rotation_about_axis([0, 0, 1], np.deg2rad(inplane_deg)) @ look_at_rotation(cam_pos, look_at)
    return R_w2c, -R_w2c @ cam_pos


def inplane_from_pose(R_m2c) -> np.ndarray:
    """In-plane rotation (degrees, in [-180, 180]) of cameras about their optical axis, model z up.

    ``R_m2c`` is (3, 3) or (N, 3, 3). The reference is the un-rolled look-at camera along the same
    optical axis whose image "up" (-y) is as close as possible to the model's +z (the model's +y when
    looking straight along z, as :func:`look_at_rotation`); the angle ``a`` solves
    ``R_m2c = Rz(a) @ R_ref``, the convention of :func:`view_pose` (synthgen's sampler), so it reproduces
    the sidecar's ``view.inplane``.

    Example: ``inplane_from_pose(as_rotation(gt["cam_R_m2c"]))  # e.g. array(82.6)``.
    """
    R = np.asarray(R_m2c, dtype=np.float64)
    single = R.ndim == 2
    R = R.reshape(-1, 3, 3)
    z = R[:, 2, :]  # optical axis in the model frame
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), z.shape).copy()
    up[np.abs(z[:, 2]) > 1 - 1e-9] = [0.0, 1.0, 0.0]
    x0 = np.cross(z, up)
    x0 /= np.linalg.norm(x0, axis=1, keepdims=True)
    # Rz(a) = R @ R_ref^T; its first column is (R[0].x0, R[1].x0, 0) = (cos a, sin a, 0).
    a = np.degrees(np.arctan2(np.einsum("ni,ni->n", R[:, 1, :], x0), np.einsum("ni,ni->n", R[:, 0, :], x0)))
    return a[0] if single else a


def pose_view(R_m2c, t_m2c) -> dict:
    """The view of model-to-camera poses, the inverse of :func:`view_pose` with the model frame as world
    and the model origin as target: ``distance`` (mm), ``elevation`` (deg, above the model's xy-plane),
    ``azimuth`` (deg in [0, 360), +x towards +y) and ``inplane`` (deg in [-180, 180],
    :func:`inplane_from_pose`) of the camera centre ``C = -R^T t``, plus ``camera_center``. Exactly the
    quantities the sampler records in the sidecar's ``view`` for a target at the world origin.

    ``R_m2c`` (3, 3) or (N, 3, 3), ``t_m2c`` (3,) or (N, 3); the values are arrays of shape (N,) (scalars
    for one pose).

    Example: ``pose_view(as_rotation(gt["cam_R_m2c"]), gt["cam_t_m2c"])["elevation"]``.
    """
    R = np.asarray(R_m2c, np.float64)
    single = R.ndim == 2
    R, t = R.reshape(-1, 3, 3), np.asarray(t_m2c, np.float64).reshape(-1, 3)
    C = -np.einsum("nji,nj->ni", R, t)
    dist = np.linalg.norm(C, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        elev = np.degrees(np.arcsin(np.clip(C[:, 2] / dist, -1.0, 1.0)))
    view = {"distance": dist, "elevation": elev, "azimuth": np.degrees(np.arctan2(C[:, 1], C[:, 0])) % 360.0,
            "inplane": inplane_from_pose(R) if len(R) else np.zeros(0), "camera_center": C}
    return {k: v[0] for k, v in view.items()} if single else view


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
