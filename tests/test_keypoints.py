"""Tests of synthgen.labels.keypoints (pure numpy; no Blender)."""

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from synthgen.labels import aspects as A
from synthgen.labels import keypoints as KP
from synthgen.geometry import look_at_rotation, project_points
from synthgen.raster import rasterize

SURFACE_TOL = 0.5  # mm


@pytest.fixture(scope="module")
def torus():
    m = trimesh.creation.torus(60.0, 20.0, major_sections=48, minor_sections=16)
    colors = (np.random.default_rng(0).random((len(m.vertices), 3)) * 255).astype(np.uint8)
    return np.asarray(m.vertices), np.asarray(m.faces), colors


@pytest.fixture(scope="module")
def view(torus):
    V, F, _ = torus
    cam = np.array([120.0, -200.0, 160.0])
    R = look_at_rotation(cam, np.zeros(3))
    t = -R @ cam
    K = np.array([[300.0, 0, 127.5], [0, 300.0, 127.5], [0, 0, 1]])
    return R, t, K, 256, 256


def _surface_distance(V, F, P):
    return KP.closest_surface_points(V, F, P)[1]


def test_closest_surface_points_matches_brute_force(torus):
    V, F, _ = torus
    P = np.random.default_rng(1).uniform(-90, 90, size=(40, 3))
    q, d, f = KP.closest_surface_points(V, F, P)
    T = V[F]
    for i in range(len(P)):
        qq = trimesh.triangles.closest_point(T, np.repeat(P[i : i + 1], len(F), axis=0))
        dd = np.linalg.norm(qq - P[i], axis=1)
        assert d[i] == pytest.approx(dd.min(), abs=1e-9)
        assert np.linalg.norm(q[i] - P[i]) == pytest.approx(d[i], abs=1e-9)
    assert np.all(f >= 0)


def test_bbox_corners_and_center():
    V = np.random.default_rng(2).uniform(-1, 1, size=(100, 3)) * [10, 20, 30] + 5
    C = KP.bbox_corners(V)
    lo, hi = V.min(0), V.max(0)
    assert C.shape == (8, 3)
    assert np.allclose(C[0], lo) and np.allclose(C[7], hi)
    assert np.allclose(C[1], [hi[0], lo[1], lo[2]]) and np.allclose(C[4], [lo[0], lo[1], hi[2]])
    assert np.allclose(KP.bbox_center(V), (lo + hi) / 2)


def test_ray_keypoints_on_surface_and_silhouette_border(torus, view):
    V, F, _ = torus
    R, t, K, W, H = view
    pts = KP.ray_silhouette_keypoints(V, F, R, t, K, W, H, alpha_deg=60)
    assert pts.shape == (6, 3)
    assert _surface_distance(V, F, pts).max() < SURFACE_TOL
    mask = rasterize(V, F, K, R, t, W, H).depth > 0
    border = mask & ~ndimage.binary_erosion(mask)
    bv, bu = np.nonzero(border)
    uv, _ = project_points(pts, K, R, t)
    d = np.min(np.hypot(uv[:, None, 0] - bu[None], uv[:, None, 1] - bv[None]), axis=1)
    assert d.max() <= 1.5
    # Rays leave the silhouette in the requested directions (angles counter-clockwise on screen).
    c2 = project_points(KP.bbox_center(V)[None], K, R, t)[0][0]
    ang = np.rad2deg(np.arctan2(-(uv[:, 1] - c2[1]), uv[:, 0] - c2[0])) % 360
    expect = np.arange(6) * 60.0
    diff = (ang - expect + 180) % 360 - 180
    assert np.abs(diff).max() < 3.0
    # Outermost: nothing of the mask lies farther out along each ray.
    for k in range(6):
        dirv = np.array([np.cos(np.deg2rad(expect[k])), -np.sin(np.deg2rad(expect[k]))])
        mv, mu = np.nonzero(mask)
        rel = np.stack([mu, mv], 1) - c2
        near_ray = np.abs(rel[:, 0] * dirv[1] - rel[:, 1] * dirv[0]) < 0.5
        assert (rel[near_ray] @ dirv).max() <= (uv[k] - c2) @ dirv + 1.5


def test_ray_keypoints_alpha():
    m = trimesh.creation.box((40.0, 60.0, 80.0)).subdivide()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    cam = np.array([150.0, -100.0, 120.0])
    R = look_at_rotation(cam, np.zeros(3))
    K = np.array([[250.0, 0, 99.5], [0, 250.0, 99.5], [0, 0, 1]])
    pts = KP.ray_silhouette_keypoints(V, F, R, -R @ cam, K, 200, 200, alpha_deg=45)
    assert pts.shape == (8, 3)
    assert _surface_distance(V, F, pts).max() < SURFACE_TOL


def test_sift_keypoints_farthest_selection(torus, view):
    V, F, C = torus
    R, t, K, W, H = view
    ex = np.concatenate([KP.bbox_center(V)[None], KP.ray_silhouette_keypoints(V, F, R, t, K, W, H)])
    pts = KP.sift_keypoints(V, F, C, R, t, K, W, H, n=6, exclude=ex)
    assert pts.shape == (6, 3)
    assert _surface_distance(V, F, pts).max() < SURFACE_TOL
    allp = np.concatenate([ex, pts])
    dmin = np.min(np.linalg.norm(allp[:, None] - allp[None], axis=2) + np.eye(len(allp)) * 1e9, axis=1)
    assert dmin.min() > 1.0  # spread out, no duplicates
    # Without colours (grey shading) it still returns n points on the object.
    grey = KP.sift_keypoints(V, F, None, R, t, K, W, H, n=6)
    assert grey.shape == (6, 3) and _surface_distance(V, F, grey).max() < SURFACE_TOL


def test_thesis_keypoints_per_aspect(torus):
    V, F, C = torus
    asp = A.compute_aspects(V, F, n_aspects=4, n_views=300)
    kp = KP.thesis_keypoints(V, F, C, asp, image_size=192)
    assert sorted(kp) == [0, 1, 2, 3]
    for pts in kp.values():
        assert pts.shape == (13, 3)
        assert np.allclose(pts[0], KP.bbox_center(V))
        assert _surface_distance(V, F, pts[1:]).max() < SURFACE_TOL


def test_fps_random_and_round_trip(torus, tmp_path):
    V, F, _ = torus
    fps = KP.farthest_point_keypoints(V, F, n=8, seed=0)
    assert fps.shape == (9, 3)
    assert np.allclose(fps[-1], KP.bbox_center(V))
    assert _surface_distance(V, F, fps[:-1]).max() < SURFACE_TOL
    assert np.array_equal(fps, KP.farthest_point_keypoints(V, F, n=8, seed=0))
    rnd = KP.random_vertex_keypoints(V, n=18, seed=0)
    assert rnd.shape == (19, 3)
    assert np.all(np.min(np.linalg.norm(rnd[:-1, None] - V[None], axis=2), axis=1) == 0)
    assert len(np.unique(rnd[:-1], axis=0)) == 18
    assert np.array_equal(rnd, KP.random_vertex_keypoints(V, n=18, seed=0))
    data = {"thesis": {0: np.ones((13, 3)), 5: np.zeros((13, 3))}, "fps8": fps, "random18": rnd, "bbox8": KP.bbox_corners(V)}
    p = KP.save_keypoints(tmp_path / "kp.json", data)
    back = KP.load_keypoints(p)
    assert set(back) == set(data) and set(back["thesis"]) == {0, 5}
    assert np.array_equal(back["fps8"], fps) and np.array_equal(back["thesis"][5], data["thesis"][5])
    assert set(KP.compute_keypoints(V, F)) == {"fps8", "random18", "bbox8"}


def test_keypoint_labels_on_constructed_mask():
    K = np.array([[100.0, 0, 50.0], [0, 100.0, 40.0], [0, 0, 1]])
    R, t = np.eye(3), np.zeros(3)
    mask = np.zeros((80, 100), bool)
    mask[30:50, 40:70] = True
    # Pixels (u, v): (50, 40) inside, (45.4, 31.2) rounds to (45, 31) inside, (20, 40) outside the mask,
    # (150, 40) outside the image, and one point behind the camera.
    uv_target = np.array([[50, 40], [45.4, 31.2], [20, 40], [150, 40], [50, 40]], float)
    z = np.array([500.0, 300.0, 400.0, 200.0, -100.0])
    X = np.stack([(uv_target[:, 0] - 50) / 100 * z, (uv_target[:, 1] - 40) / 100 * z, z], axis=1)
    uv, vis = KP.keypoint_labels(X, K, R, t, mask)
    assert np.allclose(uv[:4], uv_target[:4])
    assert vis.tolist() == [True, True, False, False, False]
    # Pose is applied: shifting the object by t moves the projections.
    uv2, vis2 = KP.keypoint_labels(X[:1] - [0, 0, 100.0], K, R, [0, 0, 100.0], mask)
    assert np.allclose(uv2, uv[:1]) and vis2[0]


def test_matched_order_gives_each_channel_one_place_across_aspects():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(13, 3)) * 50.0
    base[0] = 0.0
    sets, shuffles = [], []
    for _ in range(12):  # each aspect: the same points, slightly moved, listed in another order after the centre
        perm = np.concatenate([[0], 1 + rng.permutation(12)])
        sets.append((base + rng.normal(size=base.shape))[perm])
        shuffles.append(perm)
    perms = KP.matched_keypoint_order(sets)
    ordered = [s[p] for s, p in zip(sets, perms)]
    for s, p in zip(sets, perms):
        assert p[0] == 0 and sorted(p) == list(range(13))  # a permutation keeping the centre first
    spread = np.max([np.linalg.norm(o - ordered[0], axis=1).max() for o in ordered])
    assert spread < 10.0  # every channel is the same point (up to the 1 mm noise) in every aspect
    stored = np.max([np.linalg.norm(s - sets[0], axis=1).max() for s in sets])
    assert stored > 50.0
    assert [list(p) for p in KP.matched_keypoint_order(sets)] == [list(p) for p in perms]  # deterministic


def test_ordered_keypoints_reorders_only_the_thesis_sets():
    rng = np.random.default_rng(1)
    kps = {"fps8": rng.normal(size=(9, 3)), "thesis": {a: rng.normal(size=(13, 3)) for a in range(4)}}
    same, none = KP.ordered_keypoints(kps, "stored")
    assert same is kps and none == {}
    out, perms = KP.ordered_keypoints(kps, "matched")
    assert out["fps8"] is kps["fps8"] and sorted(perms) == [0, 1, 2, 3]
    for a in range(4):
        np.testing.assert_array_equal(out["thesis"][a], kps["thesis"][a][perms[a]])
    with pytest.raises(ValueError, match="keypoint order"):
        KP.ordered_keypoints(kps, "sorted")


def test_silhouette_order_keeps_the_centre_and_ray_points_only():
    rng = np.random.default_rng(2)
    kps = {"fps8": rng.normal(size=(9, 3)), "thesis": {a: rng.normal(size=(13, 3)) for a in range(3)}}
    out, perms = KP.ordered_keypoints(kps, "silhouette")
    assert KP.SILHOUETTE_POINTS == 7 and out["fps8"] is kps["fps8"]
    for a in range(3):
        np.testing.assert_array_equal(perms[a], np.arange(7))
        np.testing.assert_array_equal(out["thesis"][a], kps["thesis"][a][:7])  # centre + 6 rays, SIFT left out
    with pytest.raises(ValueError, match="silhouette"):
        KP.ordered_keypoints({"thesis": {0: rng.normal(size=(7, 3))}}, "silhouette")  # no SIFT points to leave out
