"""Tests for synthgen.models and synthgen.builtin_objects (pure numpy/trimesh, no Blender)."""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from synthgen.builtin_objects import builtin_models
from synthgen.models import (
    UNIT_TO_MM,
    ModelError,
    ObjectModel,
    compute_model_info,
    exact_diameter,
    load_mesh,
    load_models,
    model_fingerprint,
    sample_texture,
    write_bop_models,
)

BOP_KEYS = {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}


@pytest.fixture(scope="module")
def builtins():
    return builtin_models()


@pytest.fixture(scope="module")
def bop_folder(builtins, tmp_path_factory):
    out = tmp_path_factory.mktemp("bop") / "models"
    write_bop_models(builtins, out)
    return out


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _assert_maps_onto_itself(model, R, t, tol):
    moved = model.vertices @ R.T + t
    dist, idx = cKDTree(model.vertices).query(moved)
    assert dist.max() < tol, f"{model.name}: symmetry moves a vertex {dist.max()} mm off the vertex set"
    np.testing.assert_array_equal(model.vertex_colors[idx], model.vertex_colors, err_msg=model.name)


# ------------------------------------------------------------------------------------ diameter/info


@pytest.mark.parametrize("n, seed", [(2, 0), (5, 1), (60, 2), (700, 3), (3000, 4)])
def test_exact_diameter_matches_brute_force_on_random_clouds(n, seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * [50.0, 20.0, 5.0]
    assert exact_diameter(pts) == pytest.approx(pdist(pts).max(), rel=1e-12)
    # tiny blocks exercise the chunking
    assert exact_diameter(pts, max_block=97) == pytest.approx(pdist(pts).max(), rel=1e-12)


def test_exact_diameter_degenerate_inputs():
    rng = np.random.default_rng(7)
    plane = np.column_stack([rng.uniform(-10, 10, (200, 2)), np.full(200, 3.0)])  # coplanar
    line = np.outer(rng.uniform(-5, 5, 50), [1.0, 2.0, 2.0])  # collinear
    dup = np.repeat(rng.normal(size=(6, 3)), 4, axis=0)  # duplicates
    for pts in (plane, line, dup):
        assert exact_diameter(pts) == pytest.approx(pdist(pts).max(), rel=1e-12)
    nearly_flat = plane + rng.normal(scale=1e-13, size=plane.shape)
    assert exact_diameter(nearly_flat) == pytest.approx(pdist(nearly_flat).max(), rel=1e-9)
    assert exact_diameter(np.zeros((1, 3))) == 0.0
    assert exact_diameter(np.ones((5, 3))) == 0.0


def test_exact_diameter_on_builtin_models(builtins):
    for m in builtins:
        assert exact_diameter(m.vertices) == pytest.approx(pdist(m.vertices).max(), rel=1e-12), m.name
        assert m.info["diameter"] == pytest.approx(pdist(m.vertices).max(), rel=1e-12), m.name


def test_compute_model_info_bounds_and_symmetries():
    rng = np.random.default_rng(3)
    v = rng.uniform([-10, -20, 5], [30, 40, 9], size=(500, 3))
    sym = np.diag([-1.0, -1.0, 1.0, 1.0])
    sym[:3, 3] = [0.0, 0.0, 2.5]
    info = compute_model_info(v, symmetries_discrete=[sym], symmetries_continuous=[{"axis": [0, 0, 2], "offset": [0, 0, 1]}])
    assert set(info) == BOP_KEYS | {"symmetries_discrete", "symmetries_continuous"}
    for i, ax in enumerate("xyz"):
        assert info[f"min_{ax}"] == v[:, i].min()
        assert info[f"size_{ax}"] == pytest.approx(v[:, i].max() - v[:, i].min())
    assert all(type(info[k]) is float for k in BOP_KEYS)
    assert info["symmetries_discrete"] == [[-1.0, 0, 0, 0, 0, -1.0, 0, 0, 0, 0, 1.0, 2.5, 0, 0, 0, 1.0]]
    assert info["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 1.0]}]
    json.dumps(info)  # plain JSON types
    assert set(compute_model_info(v)) == BOP_KEYS
    with pytest.raises(ValueError, match="rotation"):
        compute_model_info(v, symmetries_discrete=[np.diag([2.0, 1.0, 1.0, 1.0])])
    with pytest.raises(ValueError, match="16"):
        compute_model_info(v, symmetries_discrete=[[1.0, 0.0, 0.0]])


# ------------------------------------------------------------------------------------ builtin models


def test_builtin_ids_names_sizes_and_centring(builtins):
    assert len(builtins) >= 6
    assert [m.obj_id for m in builtins] == list(range(1, len(builtins) + 1))
    assert len({m.name for m in builtins}) == len(builtins)
    for m in builtins:
        assert 80.0 <= m.extents.max() <= 300.0, (m.name, m.extents)
        centre = (m.vertices.min(axis=0) + m.vertices.max(axis=0)) / 2
        np.testing.assert_allclose(centre, 0.0, atol=1e-6, err_msg=m.name)
        assert 1000 <= len(m.faces) <= 6000, (m.name, len(m.faces))
        assert m.faces.dtype == np.int64 and m.vertices.dtype == np.float64
        tm = m.to_trimesh()
        assert tm.is_winding_consistent and tm.volume > 0, m.name  # outward-facing parts
        expected = compute_model_info(
            m.vertices, m.info.get("symmetries_discrete"), m.info.get("symmetries_continuous")
        )
        assert m.info == expected, m.name


def test_builtin_shapes_are_distinct(builtins):
    # different extents ratios / volumes: no two objects are the same shape
    sig = [tuple(np.round(np.sort(m.extents), 0)) + (round(m.to_trimesh().volume, -3),) for m in builtins]
    assert len(set(sig)) == len(sig)


def test_builtin_colours_vary_and_one_is_textured(builtins):
    textured = [m for m in builtins if m.is_textured]
    assert len(textured) >= 1
    for m in builtins:
        if m.is_textured:
            assert m.vertex_colors is None
            assert m.texture.dtype == np.uint8 and m.texture.shape[2] == 3
            assert m.uv.shape == (len(m.vertices), 2) and m.uv.min() >= 0 and m.uv.max() <= 1
            colors = sample_texture(m.texture, m.uv)
        else:
            assert m.vertex_colors is not None and m.vertex_colors.dtype == np.uint8
            colors = m.vertex_colors
        assert len(np.unique(colors, axis=0)) >= 20, m.name
        assert colors.astype(float).std(axis=0).max() > 10, m.name


def test_builtin_models_are_deterministic(builtins):
    again = builtin_models()
    for a, b in zip(builtins, again):
        assert a.name == b.name and a.obj_id == b.obj_id and a.info == b.info
        for attr in ("vertices", "faces", "vertex_colors", "uv", "texture"):
            x, y = getattr(a, attr), getattr(b, attr)
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)
        assert model_fingerprint(a) == model_fingerprint(b)
    again[0].vertices[0, 0] += 1.0  # fresh copies: mutating one does not leak into the next call
    assert builtin_models()[0].vertices[0, 0] == builtins[0].vertices[0, 0]


def test_builtin_declared_symmetries_hold(builtins):
    discrete = [m for m in builtins if m.info.get("symmetries_discrete")]
    assert discrete, "at least one builtin object must declare a discrete symmetry"
    for m in discrete:
        for s in m.info["symmetries_discrete"]:
            T = np.asarray(s).reshape(4, 4)
            _assert_maps_onto_itself(m, T[:3, :3], T[:3, 3], 1e-6)
    for m in builtins:
        for s in m.info.get("symmetries_continuous", []):
            assert s["axis"] == [0.0, 0.0, 1.0] and s["offset"] == [0.0, 0.0, 0.0]
            # the lathe has n sections: every rotation by 2*pi*k/n maps it onto itself
            r = np.hypot(m.vertices[:, 0], m.vertices[:, 1])
            rim = m.vertices[r > 0.5 * r.max()]
            n = len(np.unique(np.round(np.arctan2(rim[:, 1], rim[:, 0]), 4)))
            for k in (1, 3, n // 2):
                _assert_maps_onto_itself(m, _rot_z(2 * np.pi * k / n), np.zeros(3), 1e-5)
    # the eggbox is not symmetric under a 90 degree turn (sanity check of the test itself)
    egg = next(m for m in builtins if m.name == "eggbox")
    dist, _ = cKDTree(egg.vertices).query(egg.vertices @ _rot_z(np.pi / 2).T)
    assert dist.max() > 1.0


# ------------------------------------------------------------------------------------ BOP folders


def test_write_bop_models_round_trip(builtins, bop_folder):
    files = sorted(p.name for p in bop_folder.iterdir())
    for m in builtins:
        assert f"obj_{m.obj_id:06d}.ply" in files
    loaded = load_models(bop_folder)
    assert [m.obj_id for m in loaded] == [m.obj_id for m in builtins]
    for a, b in zip(builtins, loaded):
        assert b.name == a.name
        np.testing.assert_allclose(b.vertices, a.vertices, atol=1e-3)
        np.testing.assert_array_equal(b.faces, a.faces)
        if a.vertex_colors is None:
            assert b.vertex_colors is None
        else:
            np.testing.assert_array_equal(b.vertex_colors, a.vertex_colors)
        assert b.is_textured == a.is_textured
        if a.is_textured:
            np.testing.assert_allclose(b.uv, a.uv, atol=1e-6)
            np.testing.assert_array_equal(b.texture, a.texture)
        for key in ("symmetries_discrete", "symmetries_continuous"):
            assert b.info.get(key) == a.info.get(key), (a.name, key)
        assert b.info["diameter"] == pytest.approx(a.info["diameter"])


def test_written_files_follow_bop(builtins, bop_folder):
    text = (bop_folder / "models_info.json").read_text()
    lines = text.strip().splitlines()
    assert lines[0] == "{" and lines[-1] == "}" and len(lines) == len(builtins) + 2  # one object per line
    info = json.loads(text)
    assert list(info) == [str(m.obj_id) for m in builtins]  # numeric order
    for m in builtins:
        assert BOP_KEYS <= set(info[str(m.obj_id)])
    tex = next(m for m in builtins if m.is_textured)
    head = (bop_folder / f"obj_{tex.obj_id:06d}.ply").read_bytes().split(b"end_header")[0].decode()
    assert f"comment TextureFile obj_{tex.obj_id:06d}.png" in head
    assert "property float texture_u" in head and "property float texture_v" in head
    assert "format binary_little_endian" in head
    plain = (bop_folder / "obj_000001.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property uchar red" in plain and "property float nx" in plain
    png = cv2.imread(str(bop_folder / f"obj_{tex.obj_id:06d}.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(png, tex.texture)


def test_load_models_subset_and_missing_ids(bop_folder):
    sub = load_models(bop_folder, obj_ids=[6, 2])
    assert [m.obj_id for m in sub] == [2, 6]
    with pytest.raises(ModelError, match=r"\[42, 99\]"):
        load_models(bop_folder, obj_ids=[1, 99, 42])
    assert [m.obj_id for m in load_models("builtin", obj_ids=[3, 1])] == [1, 3]
    with pytest.raises(ModelError, match="99"):
        load_models("builtin", obj_ids=[99])


def test_load_models_folder_without_info_and_with_units(builtins, tmp_path):
    folder = tmp_path / "m"
    write_bop_models(builtins[:2], folder)
    (folder / "models_info.json").unlink()
    loaded = load_models(folder)
    assert [m.obj_id for m in loaded] == [1, 2]
    assert loaded[0].info["diameter"] == pytest.approx(builtins[0].info["diameter"], abs=1e-3)
    # a folder in cm: vertices and models_info lengths (incl. symmetry translations) scale by 10
    info = {"1": {**builtins[0].info, "symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0.5, 0, 0, 0, 1]]}}
    (folder / "models_info.json").write_text(json.dumps(info))
    cm = load_models(folder, unit="cm", obj_ids=[1])[0]
    np.testing.assert_allclose(cm.vertices, loaded[0].vertices * 10.0, rtol=1e-12)
    assert cm.info["diameter"] == pytest.approx(builtins[0].info["diameter"] * 10.0)
    assert cm.info["symmetries_discrete"][0][11] == 5.0


def test_load_models_keeps_official_style_symmetries_and_rejects_bad_info(builtins, tmp_path):
    folder = tmp_path / "m"
    write_bop_models(builtins[5:6], folder)  # eggbox, obj_id 6
    # LINEMOD's eggbox entry: 6-digit rotation, translation in mm
    sym = [-0.999964, -0.00333777, -0.0077452, 0.232611, 0.00321462, -0.999869, 0.0158593, 0.694388,
           -0.00780687, 0.0158338, 0.999844, -0.0792063, 0, 0, 0, 1]
    (folder / "models_info.json").write_text(json.dumps({"6": {"diameter": 164.62, "symmetries_discrete": [sym]}}))
    m = load_models(folder)[0]
    assert m.info["diameter"] == 164.62  # the file's values win
    assert m.info["symmetries_discrete"] == [[float(x) for x in sym]]
    assert m.info["size_x"] == pytest.approx(165.0, abs=1e-3)  # missing keys computed
    (folder / "models_info.json").write_text(json.dumps({"6": {"symmetries_discrete": [[1, 2, 3]]}}))
    with pytest.raises(ModelError, match="models_info.json"):
        load_models(folder)
    (folder / "models_info.json").write_text("{not json")
    with pytest.raises(ModelError, match="models_info.json"):
        load_models(folder)


def test_load_models_single_file(builtins, tmp_path):
    path = tmp_path / "duck.ply"
    builtins[0].to_trimesh().export(path)
    models = load_models(path)
    assert len(models) == 1 and models[0].obj_id == 1 and models[0].name == "duck"
    with pytest.raises(ModelError, match="2"):
        load_models(path, obj_ids=[2])


# ------------------------------------------------------------------------------------ mesh files


def _coloured_mesh(scale=1.0):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05 * scale)
    mesh.vertices[:, 2] *= 1.5
    rng = np.random.default_rng(11)
    colors = rng.integers(0, 256, size=(len(mesh.vertices), 3), dtype=np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colors)
    return mesh, colors


@pytest.mark.parametrize("ext", ["ply", "obj", "glb"])
def test_load_trimesh_written_files_in_metres(ext, tmp_path):
    mesh, colors = _coloured_mesh()
    path = tmp_path / f"ball.{ext}"
    mesh.export(path)
    model = load_mesh(path, unit="m", obj_id=7)
    assert model.obj_id == 7 and model.name == "ball"
    assert len(model.faces) == len(mesh.faces)
    np.testing.assert_allclose(model.vertices, mesh.vertices * 1000.0, atol=1e-2)
    np.testing.assert_array_equal(model.vertex_colors, colors)
    assert model.info["size_z"] == pytest.approx(150.0, rel=1e-3)
    mm = load_mesh(path)  # default unit mm: no scaling
    np.testing.assert_allclose(mm.vertices * 1000.0, model.vertices, rtol=1e-12)
    assert UNIT_TO_MM == {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def test_load_linemod_style_ascii_ply(tmp_path):
    # LINEMOD/BOP PLYs carry colours as plain `red green blue` (no alpha) next to normals
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    c = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 99, 199]])
    lines = ["ply", "format ascii 1.0", "comment created by hand", "element vertex 4",
             *[f"property float {p}" for p in ("x", "y", "z", "nx", "ny", "nz")],
             *[f"property uchar {p}" for p in ("red", "green", "blue")],
             "element face 4", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(map(str, [*v[i], 0, 0, 1, *c[i]])) for i in range(4)]
    lines += ["3 " + " ".join(map(str, t)) for t in f]
    path = tmp_path / "obj_000005.ply"
    path.write_text("\n".join(lines) + "\n")
    m = load_mesh(path, unit="cm")
    np.testing.assert_allclose(m.vertices, v * 10.0)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.vertex_colors, c)
    assert m.uv is None and m.texture is None


def test_ply_face_colours_become_vertex_colours(tmp_path):
    box = trimesh.creation.box(extents=(10, 20, 30))
    fc = np.zeros((12, 4), np.uint8)
    fc[:, 3] = 255
    fc[:6, 0] = 255
    fc[6:, 2] = 255
    box.visual = trimesh.visual.ColorVisuals(box, face_colors=fc)
    path = tmp_path / "box.ply"
    box.export(path)
    m = load_mesh(path)
    assert len(m.faces) == 12
    # every face is uniformly coloured with its own colour
    np.testing.assert_array_equal(m.vertex_colors[m.faces[:, 0]], fc[:, :3])
    assert (m.vertex_colors[m.faces] == m.vertex_colors[m.faces[:, :1]]).all()
    np.testing.assert_allclose(m.vertices[m.faces], box.vertices[box.faces])


def _assert_same_uv_vertices(got, ref, tol):
    """Match vertices on (x, y, z, 1000 u, 1000 v): seam vertices share positions but not uv."""
    key_ref = np.hstack([ref.vertices, ref.uv * 1000.0])
    key_got = np.hstack([got.vertices, got.uv * 1000.0])
    d, idx = cKDTree(key_ref).query(key_got)
    assert d.max() < tol
    assert len(np.unique(idx)) == len(ref.vertices)


def test_ply_quads_are_triangulated_with_their_face_colours(tmp_path):
    lines = ["ply", "format ascii 1.0", "element vertex 6", "property float x", "property float y",
             "property float z", "element face 2", "property list uchar int vertex_indices",
             "property uchar red", "property uchar green", "property uchar blue", "end_header",
             "0 0 0", "1 0 0", "1 1 0", "0 1 0", "2 0 0", "2 1 0",
             "4 0 1 2 3 200 10 10", "4 1 4 5 2 10 200 10"]
    path = tmp_path / "quads.ply"
    path.write_text("\n".join(lines) + "\n")
    m = load_mesh(path)
    assert len(m.faces) == 4
    np.testing.assert_array_equal(m.vertex_colors[m.faces[:, 0]], [[200, 10, 10]] * 2 + [[10, 200, 10]] * 2)
    assert len(m.vertices) == 8  # the shared edge is split between the two colours


def test_load_textured_obj_with_mtl(builtins, tmp_path):
    can = next(m for m in builtins if m.is_textured)
    lines = ["mtllib can.mtl", "usemtl label"]
    lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in can.vertices / 1000.0]
    lines += [f"vt {u:.9f} {v:.9f}" for u, v in can.uv]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in face) for face in can.faces]
    (tmp_path / "can.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "can.mtl").write_text("newmtl label\nKd 1.0 1.0 1.0\nmap_Kd label.png\n")
    cv2.imwrite(str(tmp_path / "label.png"), can.texture[:, :, ::-1])
    m = load_mesh(tmp_path / "can.obj", unit="m")
    assert m.is_textured and m.vertex_colors is None
    np.testing.assert_array_equal(m.texture, can.texture)
    # vertices may be re-ordered by the OBJ loader: every (position, uv) pair must survive
    _assert_same_uv_vertices(m, can, 1e-5)
    assert len(m.faces) == len(can.faces)


def test_surface_colors_are_vertex_colours_else_the_texture_at_each_uv(builtins):
    can = next(m for m in builtins if m.is_textured)
    np.testing.assert_array_equal(can.surface_colors(), sample_texture(can.texture, can.uv))
    coloured = next(m for m in builtins if m.vertex_colors is not None)
    assert coloured.surface_colors() is coloured.vertex_colors
    plain = ObjectModel(1, "plain", coloured.vertices, coloured.faces)
    assert plain.surface_colors() is None


def test_obj_base_colour_material_is_baked(tmp_path):
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    text = trimesh.exchange.obj.export_obj(box)
    (tmp_path / "b.obj").write_text("mtllib b.mtl\nusemtl red\n" + text)
    (tmp_path / "b.mtl").write_text("newmtl red\nKd 0.8 0.2 0.1\n")
    m = load_mesh(tmp_path / "b.obj", unit="m")
    assert m.texture is None
    assert len(np.unique(m.vertex_colors, axis=0)) == 1
    np.testing.assert_allclose(m.vertex_colors[0], [204, 51, 25.5], atol=0.5)


def test_glb_scene_is_merged_and_base_colour_baked(tmp_path):
    a, colors = _coloured_mesh()
    b = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    b.visual = trimesh.visual.TextureVisuals(
        material=trimesh.visual.material.PBRMaterial(baseColorFactor=[0, 255, 0, 255])
    )
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="ball")
    scene.add_geometry(b, node_name="cube", transform=trimesh.transformations.translation_matrix([0.2, 0, 0]))
    path = tmp_path / "scene.glb"
    scene.export(path)
    m = load_mesh(path, unit="m")
    assert len(m.faces) == len(a.faces) + len(b.faces)
    assert m.vertices[:, 0].max() == pytest.approx(210.0, abs=1e-3)  # node transform applied
    green = np.all(m.vertex_colors == [0, 255, 0], axis=1)
    assert green.sum() == len(b.vertices)
    assert {tuple(c) for c in m.vertex_colors[~green]} <= {tuple(c) for c in colors}


def _write_textured_glb(path, vertices, faces, uv_gl, image_rgb):
    """Minimal glTF 2.0 binary with POSITION, TEXCOORD_0 and a PNG base-colour texture."""
    png = cv2.imencode(".png", image_rgb[:, :, ::-1])[1].tobytes()
    pos = vertices.astype(np.float32).tobytes()
    tc = np.column_stack([uv_gl[:, 0], 1.0 - uv_gl[:, 1]]).astype(np.float32).tobytes()  # glTF: v down
    idx = faces.astype(np.uint32).tobytes()
    blobs, views, offset = [pos, tc, idx, png], [], 0
    for blob in blobs:
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(blob)})
        offset += (len(blob) + 3) // 4 * 4
    binary = b"".join(blob + b"\0" * ((-len(blob)) % 4) for blob in blobs)
    gltf = {
        "asset": {"version": "2.0"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"name": "label", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}], "images": [{"bufferView": 3, "mimeType": "image/png"}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
             "min": vertices.min(0).tolist(), "max": vertices.max(0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": len(vertices), "type": "VEC2"},
            {"bufferView": 2, "componentType": 5125, "count": faces.size, "type": "SCALAR"},
        ],
        "bufferViews": views, "buffers": [{"byteLength": len(binary)}],
    }
    js = json.dumps(gltf).encode()
    js += b" " * ((-len(js)) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


def test_load_textured_glb(builtins, tmp_path):
    can = next(m for m in builtins if m.is_textured)
    path = tmp_path / "can.glb"
    _write_textured_glb(path, can.vertices / 1000.0, can.faces, can.uv, can.texture)
    m = load_mesh(path, unit="m")
    assert m.is_textured
    np.testing.assert_array_equal(m.texture, can.texture)
    _assert_same_uv_vertices(m, can, 1e-3)  # uv back in the OpenGL (v up) convention


def test_sample_texture_uses_opengl_v_up():
    tex = np.zeros((8, 2, 3), np.uint8)
    tex[:4] = (255, 0, 0)  # top half of the image
    tex[4:] = (0, 0, 255)  # bottom half
    out = sample_texture(tex, np.array([[0.25, 0.9], [0.25, 0.1]]))
    np.testing.assert_array_equal(out, [[255, 0, 0], [0, 0, 255]])


# ------------------------------------------------------------------------------------ errors, misc


def test_errors_for_missing_bad_and_empty_files(tmp_path):
    missing = tmp_path / "nope.ply"
    with pytest.raises(ModelError, match="nope.ply"):
        load_mesh(missing)
    with pytest.raises(ModelError, match="nope"):
        load_models(tmp_path / "nope")
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a mesh\n")
    with pytest.raises(ModelError, match="junk.ply"):
        load_mesh(junk)
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                     "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(ModelError, match="empty.ply"):
        load_mesh(empty)
    broken_glb = tmp_path / "broken.glb"
    broken_glb.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(ModelError, match="broken.glb"):
        load_mesh(broken_glb)
    (tmp_path / "x.xyz123").write_text("1 2 3")
    with pytest.raises(ModelError, match="unsupported"):
        load_mesh(tmp_path / "x.xyz123")
    with pytest.raises(ModelError, match="unit"):
        load_mesh(junk, unit="inch")
    with pytest.raises(ModelError, match="no obj_"):
        load_models(tmp_path)
    assert issubclass(ModelError, ValueError)
    # error messages are one line
    try:
        load_mesh(missing)
    except ModelError as exc:
        assert "\n" not in str(exc)


def test_object_model_normals_trimesh_and_validation(builtins):
    m = builtins[0]
    n = m.vertex_normals
    assert n.shape == m.vertices.shape
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    tm = m.to_trimesh()
    np.testing.assert_array_equal(np.asarray(tm.visual.vertex_colors)[:, :3], m.vertex_colors)
    tex = next(x for x in builtins if x.is_textured).to_trimesh()
    assert tex.visual.kind == "texture" and tex.metadata["texture"].shape[2] == 3
    with pytest.raises(ModelError):
        ObjectModel(1, "bad", np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(ModelError):
        ObjectModel(1, "bad", np.zeros((3, 3)), np.array([[0, 1, 2]]), vertex_colors=np.zeros((2, 3)))
    tri = ObjectModel(2, "tri", [[0, 0, 0], [3, 0, 0], [0, 4, 0]], [[0, 1, 2]])
    assert tri.info["diameter"] == 5.0  # info computed when not given


def test_model_fingerprint_tracks_content(builtins):
    a = builtins[0]
    fp = model_fingerprint(a)
    assert len(fp) == 64 and fp == model_fingerprint(a)
    moved = ObjectModel(a.obj_id, a.name, a.vertices + [0, 0, 1e-9], a.faces, a.vertex_colors, info=a.info)
    recoloured = ObjectModel(a.obj_id, a.name, a.vertices, a.faces, 255 - a.vertex_colors, info=a.info)
    renamed = ObjectModel(99, "other", a.vertices, a.faces, a.vertex_colors)
    assert model_fingerprint(moved) != fp
    assert model_fingerprint(recoloured) != fp
    assert model_fingerprint(renamed) == fp  # id/name/info are not content
    fps = {model_fingerprint(m) for m in builtins}
    assert len(fps) == len(builtins)



@pytest.mark.parametrize("ext", ["glb", "obj"])
def test_trimesh_exported_textured_files_with_pillow(builtins, tmp_path, ext):
    pytest.importorskip("PIL")  # trimesh only writes texture images through Pillow
    can = next(m for m in builtins if m.is_textured)
    mesh = can.to_trimesh()
    mesh.apply_scale(0.001)
    mesh.export(tmp_path / f"can.{ext}")
    m = load_mesh(tmp_path / f"can.{ext}", unit="m")
    assert m.is_textured
    np.testing.assert_array_equal(m.texture, can.texture)
    _assert_same_uv_vertices(m, can, 1e-2)


def test_builtin_car_is_an_extra_object_with_front_and_back():
    from synthgen.models import ModelError

    car = load_models("builtin:car")
    assert [m.obj_id for m in car] == [1] and car[0].name == "car"
    again = load_models("builtin:car")[0]
    np.testing.assert_array_equal(car[0].vertices, again.vertices)
    V = car[0].vertices
    # The cabin is set back: more volume above the body towards -x than +x (front and back differ).
    top = V[V[:, 2] > V[:, 2].min() + 150]
    assert top[:, 0].mean() < -10
    with pytest.raises(ModelError, match="unknown built-in object 'bus'"):
        load_models("builtin:bus")
