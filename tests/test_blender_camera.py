"""Blender's own projection of our camera settings equals OpenCV projection with K (needs bpy)."""

import numpy as np
import pytest

from synthgen.geometry import (blender_camera_intrinsics, camera_anisotropy_matrix, look_at_rotation,
                               opencv_to_blender_camera, project_points)

pytestmark = pytest.mark.bpy

CASES = [
    (np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]]), 640, 480),  # LINEMOD, fy > fx
    (np.array([[500.0, 0, 300], [0, 450, 260], [0, 0, 1]]), 640, 480),  # fx > fy
    (np.array([[400.0, 0, 100], [0, 420, 150], [0, 0, 1]]), 200, 300),  # portrait
]


@pytest.mark.parametrize("K, W, H", CASES)
def test_blender_projection_matches_opencv(K, W, H):
    bpy = pytest.importorskip("bpy")
    from mathutils import Matrix

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    scene.render.resolution_x, scene.render.resolution_y = W, H
    p = blender_camera_intrinsics(K, W, H)
    for key in ("sensor_fit", "sensor_width", "lens", "shift_x", "shift_y"):
        setattr(cam.data, key, p[key])
    pos = np.array([300.0, -800, 400])
    R = look_at_rotation(pos, np.zeros(3))
    t = -R @ pos
    M = opencv_to_blender_camera(R, t)
    cam.matrix_world = Matrix(M.tolist())
    P = np.array(cam.calc_matrix_camera(bpy.context.evaluated_depsgraph_get(), x=W, y=H))
    V = np.array(cam.matrix_world.inverted())
    A = camera_anisotropy_matrix(M, p["y_scale"])
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 100
    clip = (P @ V @ A @ np.c_[pts, np.ones(len(pts))].T).T
    ndc = clip[:, :2] / clip[:, 3:4]
    # NDC [-1, 1] spans the image edges, i.e. [-0.5, W - 0.5] in OpenCV pixel-centre coordinates.
    uv_blender = np.stack([(ndc[:, 0] + 1) / 2 * W - 0.5, (1 - ndc[:, 1]) / 2 * H - 0.5], axis=1)
    uv_cv, _ = project_points(pts, K, R, t)
    assert np.abs(uv_blender - uv_cv).max() < 1e-3
