"""Tests of the pure-numpy reference rasterizer (synthgen.raster)."""

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from synthgen.geometry import project_points, rotation_about_axis
from synthgen.raster import rasterize, silhouette

# Simple camera: with z = 100 and fx = fy = 100, a camera-space x of 1 mm moves 1 px.
K_SIMPLE = np.array([[100.0, 0.0, 20.0], [0.0, 100.0, 15.0], [0.0, 0.0, 1.0]])
K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
I3, ZERO = np.eye(3), np.zeros(3)


def _quad(u0, u1, v0, v1, z, K=K_SIMPLE):
    """Camera-space quad (2 triangles) whose corners project to the given pixel coordinates."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    us, vs = np.array([u0, u1, u1, u0]), np.array([v0, v0, v1, v1])
    V = np.c_[(us - cx) * z / fx, (vs - cy) * z / fy, np.full(4, z)]
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_square_covers_exact_pixel_set():
    # Corners at half-pixel positions: centres 10..19 (cols) and 5..14 (rows) are strictly inside.
    V, F = _quad(9.5, 19.5, 4.5, 14.5, 100.0)
    r = rasterize(V, F, K_SIMPLE, I3, ZERO, 40, 30)
    expected = np.zeros((30, 40), bool)
    expected[5:15, 10:20] = True
    np.testing.assert_array_equal(r.depth > 0, expected)
    np.testing.assert_allclose(r.depth[expected], 100.0, rtol=0, atol=1e-9)
    assert np.all(r.depth[~expected] == 0)
    assert set(np.unique(r.face_index[expected])) == {0, 1}
    assert np.all(r.face_index[~expected] == -1)
    assert r.rgb is None
    np.testing.assert_array_equal(silhouette(V, F, K_SIMPLE, I3, ZERO, 40, 30), expected)


def test_square_through_pixel_centres_half_open():
    # Corners at integer pixel centres: outer edges and the shared diagonal pass through centres.
    # Half-open rule: each pixel covered exactly once, union is 20 x 20 pixels.
    V, F = _quad(10.0, 30.0, 5.0, 25.0, 100.0)
    counts = np.zeros((30, 40), int)
    for f in F:
        counts += silhouette(V, f[None], K_SIMPLE, I3, ZERO, 40, 30)
    assert counts.max() == 1
    assert counts.sum() == 400
    assert np.all(counts[6:25, 11:30] == 1)  # strictly inside
    union = rasterize(V, F, K_SIMPLE, I3, ZERO, 40, 30).depth > 0
    np.testing.assert_array_equal(union, counts == 1)


def test_tilted_plane_depth_is_perspective_correct():
    # Plane z = 500 + 0.3 x - 0.2 y (camera frame); large quad in that plane.
    xs, ys = np.array([-300.0, 300, 300, -300]), np.array([-250.0, -250, 250, 250])
    V = np.c_[xs, ys, 500 + 0.3 * xs - 0.2 * ys]
    F = np.array([[0, 1, 2], [0, 2, 3]])
    W, H = 64, 48
    K = np.array([[60.0, 0, 31.7], [0, 61.0, 23.2], [0, 0, 1]])
    r = rasterize(V, F, K, I3, ZERO, W, H)
    m = r.depth > 0
    assert m.sum() > 0.5 * W * H
    v, u = np.nonzero(m)
    dx, dy = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    z = 500.0 / (1 - 0.3 * dx + 0.2 * dy)
    np.testing.assert_allclose(r.depth[m], z, rtol=1e-10)


def test_nearer_triangle_occludes_farther():
    near, fn = _quad(5.5, 15.5, 5.5, 15.5, 100.0)
    far, ff = _quad(0.5, 25.5, 0.5, 25.5, 200.0)
    # Far quad listed first and second alike: order must not matter.
    for order in (0, 1):
        if order == 0:
            V, F = np.r_[far, near], np.r_[ff, fn + 4]
            near_ids = {2, 3}
        else:
            V, F = np.r_[near, far], np.r_[fn, ff + 4]
            near_ids = {0, 1}
        r = rasterize(V, F, K_SIMPLE, I3, ZERO, 40, 30)
        np.testing.assert_allclose(r.depth[6:16, 6:16], 100.0)
        assert set(np.unique(r.face_index[6:16, 6:16])) == near_ids
        np.testing.assert_allclose(r.depth[1:26, 1:6], 200.0)
        assert not (set(np.unique(r.face_index[1:26, 1:6])) & near_ids)


def test_closed_cube_has_no_holes():
    box = trimesh.creation.box(extents=[100.0, 100.0, 100.0])
    R = rotation_about_axis([1, 2, 0.5], 0.7)
    t = np.array([3.0, -7.0, 600.0])
    W, H = 640, 480
    r = rasterize(box.vertices, box.faces, K_LM, R, t, W, H)
    mask = r.depth > 0
    # Expected: pixel centres inside the convex hull of the projected cube corners.
    uv, _ = project_points(box.vertices, K_LM, R, t)
    eq = ConvexHull(uv).equations  # unit outward normals n, offsets c: n.x + c <= 0 inside
    vv, uu = np.mgrid[0:H, 0:W]
    P = np.c_[uu.ravel(), vv.ravel()].astype(float)
    dist = -(P @ eq[:, :2].T + eq[:, 2]).max(axis=1).reshape(H, W)  # > 0 inside
    inside, outside = dist > 1e-6, dist < -1e-6
    assert inside.sum() > 5000
    assert mask[inside].all(), "holes inside the cube silhouette"
    assert not mask[outside].any()
    assert np.all(r.face_index[inside] >= 0)
    # Visible (front) faces cover each pixel exactly once; back faces are hidden.
    normals = box.face_normals @ R.T
    centres = box.triangles_center @ R.T + t
    front = np.nonzero(np.einsum("ij,ij->i", normals, centres) < 0)[0]
    counts = np.zeros((H, W), int)
    for f in front:
        counts += silhouette(box.vertices, box.faces[f][None], K_LM, R, t, W, H)
    assert counts.max() == 1
    np.testing.assert_array_equal(counts == 1, mask)
    assert set(np.unique(r.face_index[mask])) <= set(front.tolist())


def test_disc_centroid_matches_projected_centre():
    n = 256
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    radius = 150.0  # ~120 px: lattice sampling noise of the centroid is ~0.01 px
    V = np.r_[[[0.0, 0.0, 0.0]], np.c_[radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)]]
    F = np.c_[np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n]
    t = np.array([13.37, -21.3, 700.0])
    mask = silhouette(V, F, K_LM, I3, t, 640, 480)
    v, u = np.nonzero(mask)
    (c_uv,), _ = project_points(np.zeros((1, 3)), K_LM, I3, t)
    assert abs(u.mean() - c_uv[0]) < 0.05
    assert abs(v.mean() - c_uv[1]) < 0.05
    np.testing.assert_array_equal(mask, rasterize(V, F, K_LM, I3, t, 640, 480).depth > 0)


def test_vertex_colors_and_shading():
    V, F = _quad(9.5, 19.5, 4.5, 14.5, 100.0)
    cols = np.tile(np.array([[200, 100, 50]], np.uint8), (4, 1))
    r = rasterize(V, F, K_SIMPLE, I3, ZERO, 40, 30, vertex_colors=cols)
    assert r.rgb.dtype == np.uint8 and r.rgb.shape == (30, 40, 3)
    np.testing.assert_array_equal(r.rgb[5:15, 10:20], np.broadcast_to([200, 100, 50], (10, 10, 3)))
    assert not r.rgb[0, 0].any()
    s = rasterize(V, F, K_SIMPLE, I3, ZERO, 40, 30, shade=True)
    # Fronto-parallel quad near the axis: cos ~ 1, so nearly white, and never brighter than white.
    assert s.rgb[5:15, 10:20].min() >= 250


def test_triangles_behind_camera_dropped_and_empty_mesh():
    V = np.array([[0.0, 0, -10], [10, 0, 100], [0, 10, 100]])
    r = rasterize(V, np.array([[0, 1, 2]]), K_SIMPLE, I3, ZERO, 40, 30)
    assert not (r.depth > 0).any() and (r.face_index == -1).all()
    r = rasterize(np.zeros((0, 3)), np.zeros((0, 3), int), K_SIMPLE, I3, ZERO, 40, 30)
    assert r.depth.shape == (30, 40) and not r.depth.any()


def test_clip_near_keeps_the_visible_part_of_a_triangle_reaching_behind_the_camera():
    from synthgen.raster import clip_near

    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    V = np.array([[-4000.0, -3000.0, -500.0], [4000.0, -3000.0, -500.0], [0.0, 3000.0, 3000.0]])
    F = np.array([[0, 1, 2]])
    I, zero = np.eye(3), np.zeros(3)
    assert not (rasterize(V, F, K, I, zero, 100, 80).depth > 0).any()  # dropped whole without clipping
    Vc, Fc = clip_near(V, F, 10.0)
    assert (Vc[np.unique(Fc)][:, 2] >= 10.0 - 1e-9).all()
    depth = rasterize(Vc, Fc, K, I, zero, 100, 80).depth
    # Independent: intersect each pixel's ray with the triangle's plane, keep hits inside it and in front.
    u, v = np.meshgrid(np.arange(100.0), np.arange(80.0))
    rays = np.stack([(u - 49.5) / 100.0, (v - 39.5) / 100.0, np.ones_like(u)], axis=-1)
    n = np.cross(V[1] - V[0], V[2] - V[0])
    s = (V[0] @ n) / (rays @ n)
    P = rays * s[..., None]
    bary_ok = np.ones(u.shape, bool)
    for i in range(3):
        e = V[(i + 1) % 3] - V[i]
        bary_ok &= (np.cross(e, P - V[i]) @ n) >= 0
    expected = bary_ok & (P[..., 2] >= 10.0)
    covered = depth > 0
    assert (covered == expected).mean() > 0.99 and covered.sum() > 1000
    both = covered & expected
    np.testing.assert_allclose(depth[both], P[..., 2][both], rtol=1e-6)


def test_clip_near_leaves_meshes_in_front_unchanged():
    from synthgen.raster import clip_near

    V = np.array([[0.0, 0, 100], [10, 0, 100], [0, 10, 120], [5, 5, -1]])
    F = np.array([[0, 1, 2], [0, 1, 3]])
    Vc, Fc = clip_near(V, F, 1.0)
    assert Fc[0].tolist() == [0, 1, 2] and len(Fc) == 3  # second face: two inside -> two triangles
