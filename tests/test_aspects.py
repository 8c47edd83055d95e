"""Tests of synthgen.labels.aspects (pure numpy; no Blender)."""

import json
import warnings

import cv2
import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from synthgen.cli import aspects as aspects_cli
from synthgen.labels import aspects as A
from synthgen.geometry import look_at_rotation, rotation_about_axis


@pytest.fixture(scope="module")
def ico():
    return A.enclosing_icosahedron(np.random.default_rng(0).normal(size=(200, 3)) * 30)


@pytest.fixture(scope="module")
def sphere_aspects():
    m = trimesh.creation.icosphere(3, radius=50.0)
    return A.compute_aspects(m.vertices, m.faces, n_aspects=64, theta=0.2, n_views=2562)


def _face_normals(P, F):
    n, _ = A._face_planes(P, F, P.mean(axis=0))
    return n


def test_enclosing_icosahedron_is_smallest_and_contains():
    X = np.random.default_rng(1).uniform(-1, 1, size=(500, 3)) * [40, 20, 10]
    P, F = A.enclosing_icosahedron(X)
    assert P.shape == (12, 3) and F.shape == (20, 3)
    n, d = A._face_planes(P, F, np.zeros(3))
    vals = X @ n.T - d
    assert vals.max() == pytest.approx(0.0, abs=1e-9)  # touches the point set
    assert np.all(vals <= 1e-9)  # contains it
    # Regular: all edges equal, centred on the origin, canonical orientation.
    e = np.linalg.norm(P[F[:, 0]] - P[F[:, 1]], axis=1)
    assert np.allclose(e, e[0])
    assert np.allclose(P.mean(axis=0), 0)
    assert np.allclose(P / np.linalg.norm(P[0]), A._ICO_V / np.linalg.norm(A._ICO_V[0]))
    P2, _ = A.enclosing_icosahedron(X + 5.0, center=np.full(3, 5.0))
    assert np.allclose(P2, P + 5.0)


def test_view_directions_even_and_deterministic():
    D = A.view_directions(1000)
    assert D.shape == (1000, 3)
    assert np.allclose(np.linalg.norm(D, axis=1), 1)
    assert np.array_equal(D, A.view_directions(1000))

    dist, _ = cKDTree(D).query(D, k=2)
    nn = dist[:, 1]
    assert nn.max() / nn.min() < 2.0
    assert abs(D.mean(axis=0)).max() < 1e-2


def test_batched_look_at_matches_geometry():
    D = A.view_directions(50)
    Rb = A._look_at_batch(D)
    for d, R in zip(D, Rb):
        assert np.allclose(R, look_at_rotation(d, np.zeros(3)))
    Rz = A._look_at_batch(np.array([[0, 0, 1.0], [0, 0, -1.0]]))
    for d, R in zip([[0, 0, 1.0], [0, 0, -1.0]], Rz):
        assert np.allclose(R, look_at_rotation(np.array(d), np.zeros(3)))


def test_straight_on_face_is_the_anchor(ico):
    P, F = ico
    n = _face_normals(P, F)
    only_anchor = A.visibility_sets(P, F, n, theta=1.0)
    assert np.array_equal(only_anchor, np.eye(20, dtype=bool))
    vis = A.visibility_sets(P, F, n, theta=0.2)
    assert vis[np.arange(20), np.arange(20)].all()
    assert (vis.sum(axis=1) > 1).all()


def _ico_symmetries(P):
    v = P / np.linalg.norm(P, axis=1, keepdims=True)
    F = A._ICO_F
    fc = A._unit(P[F].mean(axis=1))
    edge_mid = A._unit(P[F[0, 0]] + P[F[0, 1]])
    return [
        rotation_about_axis(v[0], 2 * np.pi / 5),
        rotation_about_axis(v[3], 4 * np.pi / 5),
        rotation_about_axis(fc[0], 2 * np.pi / 3),
        rotation_about_axis(edge_mid, np.pi),
    ]


def test_visibility_symmetric_under_icosahedral_rotations(ico):
    P, F = ico
    fc = P[F].mean(axis=1)
    D = A._unit(np.random.default_rng(2).normal(size=(300, 3)))
    vis = A.visibility_sets(P, F, D, theta=0.2)
    for S in _ico_symmetries(P):
        # The rotation maps the polyhedron to itself; induced face permutation by centroids.
        moved = fc @ S.T
        perm = np.argmin(np.linalg.norm(moved[:, None] - fc[None], axis=2), axis=1)
        assert np.allclose(moved, fc[perm])
        assert len(set(perm)) == 20
        vis_rot = A.visibility_sets(P, F, D @ S.T, theta=0.2)
        mapped = np.zeros_like(vis)
        mapped[:, perm] = vis
        assert np.array_equal(vis_rot, mapped)


def test_theta_shrinks_sets_monotonically(ico):
    P, F = ico
    D = A.view_directions(500)
    prev = None
    for theta in (0.05, 0.1, 0.2, 0.4, 0.7, 1.0):
        vis = A.visibility_sets(P, F, D, theta=theta)
        assert vis.any(axis=1).all()
        if prev is not None:
            assert np.all(vis <= prev)  # subset
            assert vis.sum() <= prev.sum()
        prev = vis
    assert prev.sum(axis=1).max() == 1  # theta = 1 leaves the anchor only (no exact ties here)


def _class_connected(labels, edges):
    for c in np.unique(labels):
        idx = np.nonzero(labels == c)[0]
        pos = -np.ones(len(labels), int)
        pos[idx] = np.arange(len(idx))
        e = edges[(labels[edges[:, 0]] == c) & (labels[edges[:, 1]] == c)]
        g = coo_matrix((np.ones(len(e)), (pos[e[:, 0]], pos[e[:, 1]])), shape=(len(idx), len(idx)))
        if connected_components(g, directed=False)[0] != 1:
            return False
    return True


def test_group_aspects_count_and_contiguity(ico):
    P, F = ico
    D = A.view_directions(1500)
    vis = A.visibility_sets(P, F, D, theta=0.2)
    edges = A.neighbor_edges(D)
    assert connected_components(coo_matrix((np.ones(len(edges)), edges.T), shape=(1500, 1500)), directed=False)[0] == 1
    for n in (64, 20, 5, 1):
        labels = A.group_aspects(vis, D, n_aspects=n)
        assert len(np.unique(labels)) == n
        assert set(np.unique(labels)) == set(range(n))
        assert _class_connected(labels, edges)


def test_group_aspects_warns_when_too_few_sets():
    D = A.view_directions(300)
    vis = np.zeros((300, 4), bool)
    vis[:, 0] = True
    vis[D[:, 2] > 0, 1] = True  # two contiguous regions
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        labels = A.group_aspects(vis, D, n_aspects=10)
    assert len(np.unique(labels)) == 2
    assert any("2 distinct" in str(x.message) for x in w)


def test_sphere_aspects_near_equal_solid_angle(sphere_aspects):
    counts = np.bincount(sphere_aspects.labels)
    assert len(counts) == 64
    assert counts.min() > 0
    assert counts.max() / counts.min() <= 4.0
    assert counts.max() / counts.mean() < 2.0


def test_aspect_table_fields(sphere_aspects):
    asp = sphere_aspects
    assert asp.n_aspects == 64 and asp.n_views == 2562 and asp.polyhedron == "icosahedron"
    canon = [a.canonical_index for a in asp.aspects]
    assert canon == sorted(canon)  # ids ordered by canonical viewpoint
    for a in asp.aspects:
        assert asp.labels[a.canonical_index] == a.id
        assert np.array_equal(np.sort(a.members), np.nonzero(asp.labels == a.id)[0])
        assert np.allclose(a.R_m2c @ a.R_m2c.T, np.eye(3))
        assert np.allclose(a.R_m2c @ a.canonical_direction, [0, 0, -1])  # camera looks at the centre
        assert len(a.visibility) > 0


def test_aspect_of_matches_viewpoint_table(sphere_aspects):
    asp = sphere_aspects
    idx = np.arange(0, asp.n_views, 7)
    D = asp.directions[idx]
    dist = np.random.default_rng(3).uniform(100, 900, size=len(idx))
    cams = D * dist[:, None]
    R = np.stack([look_at_rotation(c, np.zeros(3)) for c in cams])
    # An in-plane roll does not change the viewing direction.
    roll = rotation_about_axis([0, 0, 1], 0.7)
    R = np.einsum("ij,bjk->bik", roll, R)
    t = -np.einsum("bij,bj->bi", R, cams)
    ids = A.aspect_of(asp, R, t)
    assert np.array_equal(ids, asp.labels[idx])
    assert A.aspect_of(asp, R[5], t[5]) == asp.labels[idx[5]]
    assert isinstance(A.aspect_of(asp, R[5].ravel().tolist(), t[5].tolist()), int)


def test_ids_stable_and_json_round_trip(sphere_aspects, tmp_path):
    m = trimesh.creation.icosphere(3, radius=50.0)
    again = A.compute_aspects(m.vertices, m.faces, n_aspects=64, theta=0.2, n_views=2562)
    assert np.array_equal(again.labels, sphere_aspects.labels)
    p = tmp_path / "aspects.json"
    sphere_aspects.to_json(p)
    back = A.Aspects.from_json(p)
    assert np.array_equal(back.labels, sphere_aspects.labels)
    assert np.array_equal(back.directions, sphere_aspects.directions)
    for a, b in zip(back.aspects, sphere_aspects.aspects):
        assert a.id == b.id and a.canonical_index == b.canonical_index
        assert np.allclose(a.R_m2c, b.R_m2c)
        assert np.array_equal(a.visibility, b.visibility)
    assert A.Aspects.from_json(sphere_aspects.to_json()).n_aspects == 64
    assert json.loads(p.read_text())["format"] == "synthgen-aspects"


def _brute_hull_visibility(V, F, HV, HF, D, dist, eps):
    """Independent reference: every camera->hull-vertex segment against every triangle."""
    A0, B0, C0 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    out = np.zeros((len(D), len(HF)), bool)
    for k, d in enumerate(D):
        cam = dist * d
        reach = np.ones(len(HV), bool)
        for i, h in enumerate(HV):
            seg = h - cam
            L = np.linalg.norm(seg)
            # Plane crossing of the segment, then inside-triangle test by barycentrics.
            n = np.cross(B0 - A0, C0 - A0)
            den = n @ seg
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.einsum("ij,ij->i", n, A0 - cam) / den
            X = cam + s[:, None] * seg
            v0, v1, v2 = B0 - A0, C0 - A0, X - A0
            d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
            d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
            dn = d00 * d11 - d01 * d01
            with np.errstate(divide="ignore", invalid="ignore"):
                b1 = (d11 * d20 - d01 * d21) / dn
                b2 = (d00 * d21 - d01 * d20) / dn
            inside = (b1 >= -1e-9) & (b2 >= -1e-9) & (b1 + b2 <= 1 + 1e-9)
            hit = (np.abs(den) > 1e-12) & (s >= 0) & ((1 - s) * L > eps) & inside
            reach[i] = not hit.any()
        out[k] = reach[HF].sum(axis=1) >= 2
    return out


def _star_prism(arms=6, outer=40.0, inner=12.0, height=30.0) -> trimesh.Trimesh:
    """Watertight prism over a star polygon: deep notches between the arms, so arms hide each other's tips."""
    k = 2 * arms
    ang = 2 * np.pi * np.arange(k) / k
    rad = np.where(np.arange(k) % 2 == 0, outer, inner)
    ring = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    V = np.concatenate([np.column_stack([ring, np.full(k, -height / 2)]), np.column_stack([ring, np.full(k, height / 2)]), [[0, 0, -height / 2], [0, 0, height / 2]]])
    i, j = np.arange(k), (np.arange(k) + 1) % k
    F = np.concatenate(
        [np.column_stack([np.full(k, 2 * k), j, i]), np.column_stack([np.full(k, 2 * k + 1), k + i, k + j]), np.column_stack([i, j, k + j]), np.column_stack([i, k + j, k + i])]
    )
    return trimesh.Trimesh(V, F, process=False)


@pytest.mark.parametrize("shape", ["torus", "bumpy", "open", "star"])
def test_hull_visibility_matches_brute_force(shape):
    if shape == "star":
        m = _star_prism()
    elif shape == "torus":
        m = trimesh.creation.torus(40.0, 15.0, major_sections=16, minor_sections=8)
    elif shape == "bumpy":
        m = trimesh.creation.icosphere(1, radius=30.0)
        m.vertices *= (1 + 0.1 * np.random.default_rng(4).random(len(m.vertices)))[:, None]
    else:  # open cup: not watertight, so no inside shortcuts
        m = trimesh.creation.cylinder(20.0, 40.0, sections=12)
        top = np.nonzero(np.all(m.vertices[m.faces][:, :, 2] > 19.0, axis=1))[0]
        m = trimesh.Trimesh(m.vertices, np.delete(m.faces, top, axis=0))
        assert not m.is_watertight
    D = A.view_directions(24)
    vis, HV, HF = A.hull_visibility_sets(m.vertices, m.faces, D, return_hull=True)
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=True)
    r = np.max(np.linalg.norm(HV, axis=1))
    ref = _brute_hull_visibility(np.asarray(mesh.vertices), np.asarray(mesh.faces), HV, HF, D, 3.0 * r, 1e-4 * r)
    assert np.array_equal(vis, ref)


@pytest.mark.parametrize("shape", ["bumpy", "torus", "open", "star"])
def test_hull_visibility_and_aspects_match_reference(shape):
    """The bit-table + Embree implementation gives exactly the visibility sets and aspects of the
    first (grid-marching) implementation, kept in tests/hull_reference.py."""
    from tests.hull_reference import reference_hull_visibility_sets

    if shape == "bumpy":  # rough: most hull vertices are not flush, many rays graze
        m = trimesh.creation.icosphere(3, radius=60.0)
        m.vertices *= (1 + 0.03 * np.random.default_rng(5).random(len(m.vertices)))[:, None]
    elif shape == "torus":  # concave: rays through the hole
        m = trimesh.creation.torus(50.0, 18.0, major_sections=48, minor_sections=16)
    elif shape == "star":  # arms occlude each other's tips: many segments cast, some blocked, some free
        m = _star_prism(arms=7, outer=45.0, inner=10.0, height=40.0)
    else:  # open cup: not watertight, no solid shortcuts
        m = trimesh.creation.cylinder(20.0, 40.0, sections=24)
        m = trimesh.Trimesh(m.vertices, np.delete(m.faces, np.nonzero(np.all(m.vertices[m.faces][:, :, 2] > 19.0, axis=1))[0], axis=0))
    D = A.view_directions(600)
    vis, HV, HF = A.hull_visibility_sets(m.vertices, m.faces, D, return_hull=True)
    ref, RV, RF = reference_hull_visibility_sets(m.vertices, m.faces, D, return_hull=True)
    assert np.array_equal(HV, RV) and np.array_equal(HF, RF)
    assert vis.dtype == bool and vis.shape == (600, len(HF)) and vis.flags.c_contiguous
    assert np.array_equal(vis, ref)
    assert 0 < vis.mean() < 1
    packed = A.hull_visibility_sets(m.vertices, m.faces, D, packed=True)
    assert packed.n_faces == len(HF) and np.array_equal(packed.bits, np.packbits(ref, axis=1))
    for threads in (1, 3):  # the views split over threads: the same bits
        assert np.array_equal(A.hull_visibility_sets(m.vertices, m.faces, D, packed=True, threads=threads).bits, packed.bits)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        labels = A.group_aspects(vis, D, n_aspects=16)
        assert np.array_equal(labels, A.group_aspects(ref, D, n_aspects=16))
        assert np.array_equal(labels, A.group_aspects(packed, D, n_aspects=16))
        asp = A.compute_aspects(m.vertices, m.faces, n_aspects=16, n_views=600, polyhedron="hull")
    assert np.array_equal(asp.labels, labels)


def test_hull_visibility_star_occlusion():
    """On a non-convex solid occlusion decides visibility: segments are cast, and the result differs
    from the hull's own (convex) visibility sets; the step split is reported."""
    m = _star_prism(arms=7, outer=45.0, inner=10.0, height=40.0)
    D = A.view_directions(200)
    stages: dict = {}
    vis, HV, HF = A.hull_visibility_sets(m.vertices, m.faces, D, return_hull=True, stages=stages)
    assert set(stages) == {"hull", "front", "solid", "cast", "table", "rays"} and stages["rays"] > 0
    assert all(stages[k] >= 0 for k in ("hull", "front", "solid", "cast", "table"))
    convex = A.hull_visibility_sets(HV, HF, D)
    assert (vis != convex).any()
    r = np.max(np.linalg.norm(HV, axis=1))
    assert np.array_equal(vis, _brute_hull_visibility(np.asarray(m.vertices), np.asarray(m.faces), HV, HF, D, 3.0 * r, 1e-4 * r))


def test_convex_hull_matches_trimesh():
    """The hull of hull_problem (qhull, oriented, no Trimesh built) is trimesh's convex_hull, vertex for vertex and face for face."""
    bumpy = trimesh.creation.icosphere(3, radius=60.0)
    bumpy.vertices *= (1 + 0.03 * np.random.default_rng(5).random(len(bumpy.vertices)))[:, None]
    shapes = [bumpy, trimesh.creation.icosphere(4, radius=10.0), trimesh.creation.torus(50.0, 18.0, major_sections=48, minor_sections=16),
              trimesh.creation.box((10, 20, 30)), trimesh.creation.cylinder(20.0, 40.0, sections=24), _star_prism(arms=7, outer=45.0, inner=10.0, height=40.0)]
    for m in shapes:
        mesh = trimesh.Trimesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), process=True)
        HV, HF, index = A._convex_hull(mesh)
        hull = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True).convex_hull
        assert HV.dtype == np.float64 and HF.dtype == np.int64
        assert np.array_equal(HV, hull.vertices) and np.array_equal(HF, hull.faces)
        assert np.array_equal(mesh.vertices[index], HV) and np.array_equal(index, cKDTree(mesh.vertices).query(HV)[1])


def test_view_parts_cover_whole_bytes():
    for n, k in [(1, 1), (5000, 2), (5000, 3), (17, 4), (8, 4), (600, 7)]:
        parts = A._view_parts(n, k)
        assert 1 <= len(parts) <= k and parts[0][0] == 0 and parts[-1][1] == n
        assert all(a % 8 == 0 and a < b for a, b in parts) and all(b == c for (_, b), (c, _) in zip(parts, parts[1:]))


def test_dense_plane_tests_are_exact_next_to_the_plane():
    """Entries within the float32 margin of their plane are decided in float64 (the unsure rows' path)."""
    rng = np.random.default_rng(11)
    n, p = rng.normal(size=(64, 3)), rng.normal(size=(200, 3)) * 300
    exact = n @ p.T
    o = exact[np.arange(64), rng.integers(0, 200, 64)] + rng.choice([-1e-9, 0.0, 1e-9], 64)  # on a point's plane
    for points in (p, np.asfortranarray(p)):
        bits = A._dense_above_bits(n, o, points, beta=1e-3)
        assert np.array_equal(bits, np.packbits(exact > o[:, None], axis=1))
    q = p[A._byte_order(p)]  # the whole pass, with its own margin
    assert np.array_equal(A._above_bits(n, o, q), np.packbits(n @ q.T > o[:, None], axis=1))


def test_bit_table_helpers_match_dense():
    rng = np.random.default_rng(6)
    for rows, cols in [(1, 1), (5, 9), (300, 1000), (64 * 3 + 5, 77), (8 * 64 * 2 + 3, 16)]:
        n, o, p = rng.normal(size=(rows, 3)), rng.normal(size=rows) * 100, rng.normal(size=(cols, 3)) * 300
        p = p[A._byte_order(p)]
        dense = n @ p.T > o[:, None]
        assert np.array_equal(A._above_bits(n, o, p), np.packbits(dense, axis=1))
        assert np.array_equal(A._above_bits(n, o, p, rng.permutation(rows)), np.packbits(dense, axis=1))  # any row order: same bits
        perm = rng.permutation(cols)
        table = A._transpose_bits(np.packbits(dense, axis=1), cols, perm)
        assert table.flags.c_contiguous and np.array_equal(table[perm], np.packbits(dense.T, axis=1))
        bits = A.VisibilityBits(table, rows)
        assert np.array_equal(bits.to_bool()[perm], dense.T) and np.array_equal(bits.rows(perm[:2]), dense.T[:2])
    assert sorted(A._byte_order(rng.normal(size=(101, 3)))) == list(range(101))


def test_hull_visibility_convex_front_faces_visible():
    m = trimesh.creation.icosphere(2, radius=40.0)
    D = A.view_directions(40)
    vis, HV, HF = A.hull_visibility_sets(m.vertices, m.faces, D, return_hull=True)
    n, d = A._face_planes(HV, HF, np.zeros(3))
    front = (3.0 * 40.0 * D) @ n.T - d > 0
    assert np.all(vis[front])
    assert not vis.all()


def test_compute_aspects_hull_small():
    m = trimesh.creation.box((40.0, 60.0, 80.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        asp = A.compute_aspects(m.vertices, m.faces, n_aspects=8, n_views=400, polyhedron="hull")
    assert asp.polyhedron == "hull" and asp.n_aspects == 8
    assert len(asp.poly_faces) == 12
    assert _class_connected(asp.labels, A.neighbor_edges(asp.directions))


def test_save_aspect_figure(sphere_aspects, tmp_path):
    p = A.save_aspect_figure(sphere_aspects, None, None, tmp_path / "fig" / "aspects.png")
    img = cv2.imread(str(p))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 1200
    packed = img.reshape(-1, 3).astype(np.int64) @ np.array([1, 256, 65536])
    assert len(np.unique(packed)) > 64  # coloured aspects


def test_main_errors(tmp_path, capsys):
    assert aspects_cli.main(["--mesh", str(tmp_path / "missing.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing.ply" in err
    box = tmp_path / "box.ply"
    trimesh.creation.box((10, 20, 30)).export(box)
    for bad in (["--aspects", "0"], ["--theta", "0"], ["--theta", "1.5"], ["--polyhedron", "cube"]):
        assert aspects_cli.main(["--mesh", str(box)] + bad) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("synthgen: error: aspects:") and err.count("\n") == 0


def test_main_writes_outputs(tmp_path):
    box = tmp_path / "box.ply"
    trimesh.creation.box((40, 60, 80)).export(box)
    assert aspects_cli.main(["--mesh", str(box), "--aspects", "6", "--views", "300"]) == 0
    out = tmp_path / "box_aspects"
    asp = A.Aspects.from_json(out / "aspects.json")
    assert asp.n_aspects == 6
    assert cv2.imread(str(out / "aspects.png")) is not None
    from synthgen.labels.keypoints import load_keypoints

    kp = load_keypoints(out / "keypoints.json")
    assert set(kp) == {"thesis", "fps8", "random18", "bbox8"}
    assert set(kp["thesis"]) == set(range(6))
    assert kp["thesis"][0].shape == (13, 3)
