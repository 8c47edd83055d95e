"""Object models: loading meshes (PLY/OBJ/GLB/GLTF), BOP ``models/`` folders and ``models_info.json``.

Everything here is plain numpy/trimesh/scipy (no bpy). Conventions:

* Vertices are float64 millimetres in the object frame (BOP: origin at the bounding-box centre for
  the datasets, but meshes loaded from arbitrary files are *not* moved).
* ``vertex_colors`` are (N, 3) uint8 RGB; ``uv`` are per-vertex (N, 2) texture coordinates in the
  OpenGL convention (``v`` points up: ``v = 0`` is the *bottom* row of the image); ``texture`` is an
  (H, W, 3) uint8 RGB image whose row 0 is the top of the image.
* Texture images are read and written with OpenCV, so textures work whether or not Pillow is
  installed (trimesh only decodes images through Pillow; where it could not, the image is read from
  the file the mesh references).
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import trimesh

from synthgen.dataset import bop_io

from synthgen.errors import SynthgenError

log = logging.getLogger(__name__)

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

# models_info.json keys that carry a length (scaled when a folder is loaded with unit != "mm").
_LENGTH_KEYS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
_PLY_NAME_COMMENT = "object_name"


class ModelError(SynthgenError, ValueError):
    """A mesh or models folder that cannot be used; the message names the offending path.

    Example: ``try: load_mesh("x.ply") except ModelError as e: print(e)``.
    """


# --------------------------------------------------------------------------------------------------
# ObjectModel
# --------------------------------------------------------------------------------------------------


@dataclass(eq=False)
class ObjectModel:
    """One object: triangle mesh in millimetres plus colours or a UV texture and its BOP info.

    ``info`` is the object's ``models_info.json`` entry; it is computed from the vertices with
    :func:`compute_model_info` when left empty. Arrays are normalised to the documented dtypes.

    Example: ``m = ObjectModel(1, "cube", verts_mm, faces); m.info["diameter"]``.
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.obj_id = int(self.obj_id)
        self.name = str(self.name)
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ModelError(f"object {self.obj_id}: vertices must be (N, 3), got {self.vertices.shape}")
        n = len(self.vertices)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ModelError(f"object {self.obj_id}: faces must be (M, 3), got {self.faces.shape}")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ModelError(f"object {self.obj_id}: face indices out of range for {n} vertices")
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
                raise ModelError(f"object {self.obj_id}: vertex_colors must be (N, 3), got {c.shape}")
            self.vertex_colors = np.ascontiguousarray(_to_uint8(c[:, :3]))
        if self.uv is not None:
            uv = np.ascontiguousarray(self.uv, dtype=np.float64)
            if uv.shape != (n, 2):
                raise ModelError(f"object {self.obj_id}: uv must be (N, 2), got {uv.shape}")
            self.uv = uv
        if self.texture is not None:
            self.texture = np.ascontiguousarray(_to_rgb8(self.texture))
            if self.uv is None:
                raise ModelError(f"object {self.obj_id}: a texture needs per-vertex uv")
        if not self.info:
            self.info = compute_model_info(self.vertices)

    @property
    def is_textured(self) -> bool:
        """True when the model has both a UV map and a texture image.

        Example: ``if model.is_textured: save_png(model.texture)``.
        """
        return self.uv is not None and self.texture is not None

    def surface_colors(self) -> np.ndarray | None:
        """(N, 3) uint8 colour of each vertex: the vertex colours, else the texture sampled at each vertex's uv
        (:func:`sample_texture`, texture detail at vertex density only), else None. What the keypoint detector sees.

        Example: ``compute_keypoints(model.vertices, model.faces, model.surface_colors(), aspects)``.
        """
        if self.vertex_colors is not None:
            return self.vertex_colors
        if self.is_textured:
            return sample_texture(self.texture, self.uv)
        return None

    @property
    def vertex_normals(self) -> np.ndarray:
        """(N, 3) unit vertex normals (area-weighted face normals, via trimesh).

        Example: ``n = model.vertex_normals``.
        """
        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        return np.asarray(mesh.vertex_normals, dtype=np.float64)

    @property
    def diameter(self) -> float:
        """Model diameter in mm (largest vertex distance, from ``info``)."""
        return float(self.info["diameter"])

    @property
    def extents(self) -> np.ndarray:
        """(3,) axis-aligned bounding-box size in mm.

        Example: ``sx, sy, sz = model.extents``.
        """
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    def to_trimesh(self) -> trimesh.Trimesh:
        """Build a ``trimesh.Trimesh`` (mm) carrying the colours or the UV texture.

        For a textured model the visual is a ``TextureVisuals``; the image is attached as a PIL image
        when Pillow is installed and is always available as ``mesh.metadata["texture"]`` (numpy RGB).

        Example: ``model.to_trimesh().export("duck.glb")``.
        """
        mesh = trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)
        if self.is_textured:
            image = _numpy_to_pil(self.texture)
            mesh.visual = trimesh.visual.TextureVisuals(
                uv=self.uv.copy(),
                # white diffuse: exporters (glTF baseColorFactor) multiply the texture by it
                material=trimesh.visual.material.SimpleMaterial(image=image, diffuse=[255, 255, 255, 255]),
            )
            mesh.metadata["texture"] = self.texture.copy()
        elif self.vertex_colors is not None:
            mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=self.vertex_colors.copy())
        mesh.metadata["name"] = self.name
        mesh.metadata["obj_id"] = self.obj_id
        return mesh


# --------------------------------------------------------------------------------------------------
# Geometry: diameter and models_info
# --------------------------------------------------------------------------------------------------


def _extreme_point_indices(points: np.ndarray) -> np.ndarray:
    """Indices of a subset of ``points`` that contains every pair realising the diameter.

    Convex-hull vertices for a 3-D cloud; for (nearly) planar clouds the hull of the projection onto
    the best-fit plane; for collinear ones the two extremes along the line.
    """
    from scipy.spatial import ConvexHull, QhullError

    n = len(points)
    if n <= 4:
        return np.arange(n)
    centred = points - points.mean(axis=0)
    if float(np.abs(centred).max()) == 0.0:
        return np.arange(1)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    rank = int((s > s[0] * 1e-9).sum())
    if rank >= 3:
        try:
            return np.asarray(ConvexHull(points).vertices)
        except QhullError:  # nearly flat: treat as planar (error bounded by the flatness)
            rank = 2
    if rank == 2:
        try:
            return np.asarray(ConvexHull(centred @ vt[:2].T).vertices)
        except QhullError:  # pragma: no cover - nearly collinear
            pass
    proj = centred @ vt[0]
    return np.array([int(np.argmin(proj)), int(np.argmax(proj))])


def exact_diameter(vertices: np.ndarray, max_block: int = 1 << 21) -> float:
    """Exact largest distance between two vertices (the BOP ``diameter``), in input units.

    The farthest pair always lies on the convex hull, so only hull vertices are compared, by
    blocks of rows so that at most ``max_block`` distances are held at once.

    Example: ``exact_diameter(model.vertices)  # -> 109.04...``.
    """
    from scipy.spatial.distance import cdist

    pts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return 0.0
    hull = pts[_extreme_point_indices(pts)]
    m = len(hull)
    rows = max(1, int(max_block) // max(m, 1))
    best = 0.0
    for start in range(0, m, rows):
        block = cdist(hull[start : start + rows], hull[start:])
        if block.size:
            best = max(best, float(block.max()))
    return best


def _symmetry_discrete_list(symmetries) -> list[list[float]]:
    out = []
    for i, s in enumerate(symmetries):
        arr = np.asarray(s, dtype=np.float64)
        if arr.size != 16:
            raise ValueError(f"discrete symmetry {i} must be a 4x4 matrix (16 values), got shape {arr.shape}")
        T = arr.reshape(4, 4)
        R = T[:3, :3]
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(f"discrete symmetry {i}: last row must be [0, 0, 0, 1]")
        # tolerance allows the 6-digit rotations of the official BOP models_info files
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise ValueError(f"discrete symmetry {i}: the 3x3 part is not a rotation")
        out.append([float(x) for x in T.reshape(16)])
    return out


def _symmetry_continuous_list(symmetries) -> list[dict]:
    out = []
    for i, s in enumerate(symmetries):
        axis = np.asarray(s["axis"], dtype=np.float64).reshape(-1)
        offset = np.asarray(s.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(-1)
        if axis.size != 3 or offset.size != 3:
            raise ValueError(f"continuous symmetry {i}: axis and offset must have 3 values")
        norm = float(np.linalg.norm(axis))
        if norm == 0.0:
            raise ValueError(f"continuous symmetry {i}: axis is zero")
        out.append({"axis": [float(x) for x in axis / norm], "offset": [float(x) for x in offset]})
    return out


def compute_model_info(vertices, symmetries_discrete=None, symmetries_continuous=None) -> dict:
    """BOP ``models_info.json`` entry for a model: diameter, min_x/y/z, size_x/y/z (plain floats).

    ``symmetries_discrete``: 4x4 transforms (arrays or 16-value row-major lists, translation in
    mm); ``symmetries_continuous``: dicts with ``axis`` (normalised here) and ``offset``. Their keys
    are only added when given.

    Example: ``compute_model_info(v, symmetries_discrete=[np.diag([-1., -1., 1., 1.])])``.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError("compute_model_info: no vertices")
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = hi - lo
    info = {
        "diameter": exact_diameter(v),
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(size[0]),
        "size_y": float(size[1]),
        "size_z": float(size[2]),
    }
    if symmetries_discrete is not None:
        info["symmetries_discrete"] = _symmetry_discrete_list(symmetries_discrete)
    if symmetries_continuous is not None:
        info["symmetries_continuous"] = _symmetry_continuous_list(symmetries_continuous)
    return info


def _scale_info(entry: dict, scale: float) -> dict:
    """Scale the length-valued fields of a models_info entry (unit conversion)."""
    out = dict(entry)
    if scale == 1.0:
        return out
    for k in _LENGTH_KEYS:
        if k in out:
            out[k] = float(out[k]) * scale
    if "symmetries_discrete" in out:
        syms = []
        for s in out["symmetries_discrete"]:
            s = [float(x) for x in s]
            for i in (3, 7, 11):
                s[i] *= scale
            syms.append(s)
        out["symmetries_discrete"] = syms
    if "symmetries_continuous" in out:
        out["symmetries_continuous"] = [
            {**s, "offset": [float(x) * scale for x in s.get("offset", [0, 0, 0])]}
            for s in out["symmetries_continuous"]
        ]
    return out


# --------------------------------------------------------------------------------------------------
# Images (OpenCV based, Pillow optional)
# --------------------------------------------------------------------------------------------------


def _to_uint8(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == np.uint8:
        return a
    if np.issubdtype(a.dtype, np.floating):
        if a.size and float(np.nanmax(a)) <= 1.0:
            a = a * 255.0
        return np.clip(np.round(a), 0, 255).astype(np.uint8)
    if a.dtype == np.uint16:
        return (a >> 8).astype(np.uint8)
    return np.clip(a, 0, 255).astype(np.uint8)


def _to_rgb8(img) -> np.ndarray:
    """Any image (numpy gray/RGB/RGBA of any depth, or a PIL image) -> (H, W, 3) uint8 RGB."""
    if hasattr(img, "convert") and hasattr(img, "mode"):  # PIL image
        img = np.asarray(img.convert("RGB"))
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ModelError(f"texture must be an (H, W, 3) image, got shape {a.shape}")
    if a.shape[2] in (1, 2):
        a = np.repeat(a[:, :, :1], 3, axis=2)
    return _to_uint8(a[:, :, :3])


def _numpy_to_pil(rgb: np.ndarray):
    try:
        from PIL import Image  # optional dependency
    except ImportError:
        return None
    return Image.fromarray(np.ascontiguousarray(rgb))


def _decode_image(data: bytes, where: str) -> np.ndarray:
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise ModelError(f"cannot decode texture image: {where}")
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = arr[:, :, ::-1]
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[:, :, [2, 1, 0, 3]]
    return _to_rgb8(arr)


def _read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise ModelError(f"texture image not found: {path}")
    return _decode_image(path.read_bytes(), str(path))


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:  # pragma: no cover
        raise ModelError(f"cannot encode texture PNG: {path}")
    path.write_bytes(buf.tobytes())


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinearly sample an RGB texture at (N, 2) OpenGL uv (v up, repeat wrap) -> (N, 3) uint8.

    Example: ``colors = sample_texture(model.texture, model.uv)``.
    """
    tex = _to_rgb8(texture).astype(np.float64)
    h, w = tex.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    x = (uv[:, 0] % 1.0) * w - 0.5
    y = (1.0 - (uv[:, 1] % 1.0)) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0i, y0i = x0.astype(np.int64), y0.astype(np.int64)
    x1i, y1i = (x0i + 1) % w, (y0i + 1) % h
    x0i, y0i = x0i % w, y0i % h
    c = (
        tex[y0i, x0i] * (1 - fx) * (1 - fy)
        + tex[y0i, x1i] * fx * (1 - fy)
        + tex[y1i, x0i] * (1 - fx) * fy
        + tex[y1i, x1i] * fx * fy
    )
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------
# Mesh loading
# --------------------------------------------------------------------------------------------------


@dataclass
class _Part:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None


def _unit_scale(unit: str) -> float:
    try:
        return UNIT_TO_MM[unit]
    except KeyError:
        raise ModelError(f"unknown unit {unit!r}; expected one of {sorted(UNIT_TO_MM)}") from None


def _split_face_colors(vertices, faces, face_colors):
    """Give each vertex one colour by duplicating vertices shared by faces of different colours.

    Returns ``(source_index, faces, colors)``: new vertex ``i`` is a copy of ``vertices[source_index[i]]``.
    """
    fc = _to_uint8(np.asarray(face_colors)[:, :3])
    _, color_id = np.unique(fc, axis=0, return_inverse=True)
    keys = np.stack([faces.reshape(-1), np.repeat(color_id.reshape(-1), 3)], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    new_colors = np.zeros((len(uniq), 3), dtype=np.uint8)
    new_colors[inverse] = np.repeat(fc, 3, axis=0)
    return uniq[:, 0], inverse.reshape(-1, 3).astype(np.int64), new_colors


def _ply_header(path: Path) -> list[str]:
    lines = []
    with open(path, "rb") as f:
        for raw in f:
            line = raw.decode("latin-1").rstrip("\r\n")
            lines.append(line)
            if line.strip() == "end_header" or len(lines) > 10000:
                break
    if not lines or lines[0].strip() != "ply":
        raise ModelError(f"not a PLY file: {path}")
    return lines


def _ply_comments(path: Path) -> tuple[str | None, str | None]:
    """The ``TextureFile`` and ``object_name`` comments of a PLY file's header (None where absent)."""
    texture_name = None
    object_name = None
    for line in _ply_header(path):
        parts = line.strip().split(None, 2)
        if len(parts) >= 3 and parts[0] == "comment":
            if parts[1].lower() == "texturefile":
                texture_name = parts[2].strip()
            elif parts[1] == _PLY_NAME_COMMENT:
                object_name = parts[2].strip()
    return texture_name, object_name


def _ply_field(data, props, names, n):
    """Column-stack the first set of ``names`` fully present in a PLY element, else None."""
    for group in names:
        if all(k in props for k in group):
            cols = [np.asarray(data[k]).reshape(-1) for k in group]
            if all(len(c) == n for c in cols):
                return np.column_stack(cols)
    return None


def _read_ply(path: Path) -> tuple[_Part, str | None]:
    from trimesh.exchange.ply import load_ply

    texture_name, object_name = _ply_comments(path)
    with open(path, "rb") as f:
        kw = load_ply(f, resolver=None, fix_texture=False, skip_materials=True)
    raw = kw.get("metadata", {}).get("_ply_raw", {})
    vertices = kw.get("vertices")
    faces = kw.get("faces")
    if vertices is None or faces is None or len(vertices) == 0 or len(faces) == 0:
        raise ModelError(f"mesh has no vertices or no faces: {path}")
    vertices = np.asarray(vertices, dtype=np.float64)
    fel = raw.get("face", {})
    fprops = fel.get("properties", {})
    fdata = fel.get("data")
    n_elem = int(fel.get("length", 0))
    faces = np.asarray(faces)
    face_src = None  # triangle -> index of its PLY face element, where known
    if faces.ndim == 2 and faces.shape[1] == 4:  # all quads: split each into two triangles
        face_src = np.repeat(np.arange(len(faces)), 2)
        faces = np.stack([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
    elif faces.ndim == 2 and faces.shape[1] == 3:
        if len(faces) == n_elem:
            face_src = np.arange(len(faces))
    else:
        raise ModelError(f"unsupported PLY face layout {faces.shape}: {path}")
    faces = faces.astype(np.int64)
    n = len(vertices)
    vel = raw["vertex"]
    vprops, vdata = vel["properties"], vel["data"]
    colors = _ply_field(
        vdata, vprops, [("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"), ("r", "g", "b")], n
    )
    if colors is not None:
        colors = _to_uint8(colors)
    uv = _ply_field(vdata, vprops, [("texture_u", "texture_v"), ("u", "v"), ("s", "t")], n)
    if uv is None and "texcoord" in fprops and fdata is not None and face_src is not None and len(faces) == n_elem:
        # Per-corner texture coordinates (MeshLab style): give every corner its own vertex.
        tc = np.asarray([np.asarray(t, dtype=np.float64).reshape(-1) for t in fdata["texcoord"]])
        if tc.ndim == 2 and tc.shape == (len(faces), 6):
            corners = faces.reshape(-1)
            vertices = vertices[corners]
            colors = None if colors is None else colors[corners]
            uv = tc.reshape(-1, 2)
            faces = np.arange(len(corners), dtype=np.int64).reshape(-1, 3)
    if colors is None and fdata is not None and face_src is not None:
        fcolors = _ply_field(fdata, fprops, [("red", "green", "blue")], n_elem)
        if fcolors is not None:
            src, faces, colors = _split_face_colors(vertices, faces, fcolors[face_src])
            vertices = vertices[src]
            uv = None if uv is None else uv[src]
    texture = None
    if texture_name is not None and uv is not None:
        texture = _read_image(path.parent / texture_name)
    elif uv is not None:
        log.warning("%s: texture coordinates without a 'comment TextureFile' line; uv dropped", path)
        uv = None
    return _Part(vertices, faces, colors, None if texture is None else uv.astype(np.float64), texture), object_name


def _obj_material_images(path: Path) -> dict[str, Path]:
    """Material name -> map_Kd image path, read from the MTL files an OBJ references."""
    out: dict[str, Path] = {}
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        if not line.startswith("mtllib"):
            continue
        mtl = path.parent / line[len("mtllib") :].strip()
        if not mtl.is_file():
            continue
        current = None
        for ml in mtl.read_text(errors="replace").splitlines():
            tok = ml.strip().split()
            if not tok:
                continue
            if tok[0] == "newmtl":
                current = " ".join(tok[1:])
            elif tok[0].lower() == "map_kd" and current is not None and len(tok) > 1:
                out[current] = mtl.parent / tok[-1]
    return out


def _gltf_material_images(path: Path) -> dict[str, np.ndarray]:
    """Material name (or ``"#index"``) -> base-colour image, read straight from a GLB/GLTF file."""
    data = path.read_bytes()
    binary = b""
    if data[:4] == b"glTF":
        pos = 12
        header = None
        while pos + 8 <= len(data):
            length, kind = struct.unpack_from("<II", data, pos)
            chunk = data[pos + 8 : pos + 8 + length]
            if kind == 0x4E4F534A:
                header = json.loads(chunk.decode("utf-8"))
            elif kind == 0x004E4942:
                binary = chunk
            pos += 8 + length
        if header is None:
            return {}
    else:
        header = json.loads(data.decode("utf-8"))

    def buffer_bytes(index: int) -> bytes:
        buf = header["buffers"][index]
        uri = buf.get("uri")
        if uri is None:
            return binary
        if uri.startswith("data:"):
            return base64.b64decode(uri.split(",", 1)[1])
        return (path.parent / uri).read_bytes()

    def image_array(index: int) -> np.ndarray | None:
        img = header.get("images", [])[index]
        if "bufferView" in img:
            bv = header["bufferViews"][img["bufferView"]]
            blob = buffer_bytes(bv.get("buffer", 0))
            off = bv.get("byteOffset", 0)
            blob = blob[off : off + bv["byteLength"]]
        elif "uri" in img:
            uri = img["uri"]
            blob = base64.b64decode(uri.split(",", 1)[1]) if uri.startswith("data:") else (path.parent / uri).read_bytes()
        else:
            return None
        return _decode_image(blob, f"{path} image {index}")

    out: dict[str, np.ndarray] = {}
    textures = header.get("textures", [])
    for mi, mat in enumerate(header.get("materials", [])):
        ref = mat.get("pbrMetallicRoughness", {}).get("baseColorTexture")
        if ref is None or ref.get("index", -1) >= len(textures):
            continue
        source = textures[ref["index"]].get("source")
        if source is None:
            continue
        img = image_array(source)
        if img is None:
            continue
        out[f"#{mi}"] = img
        if mat.get("name"):
            out[mat["name"]] = img
    return out


def _material_image(material):
    if material is None:
        return None
    for attr in ("image", "baseColorTexture"):
        img = getattr(material, attr, None)
        if img is not None:
            try:
                return _to_rgb8(img)
            except Exception:  # noqa: BLE001 - unusable image: fall back to reading the file
                return None
    return None


def _trimesh_part(mesh: trimesh.Trimesh, fallback_images: dict) -> _Part:
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        return _Part(vertices, faces, _to_uint8(np.asarray(visual.vertex_colors)[:, :3]))
    if kind == "face":
        src, f, c = _split_face_colors(vertices, faces, np.asarray(visual.face_colors))
        return _Part(vertices[src], f, c)
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = visual.material
        uv = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float64)
        image = _material_image(material)
        if image is None and fallback_images:
            name = getattr(material, "name", None)
            if name in fallback_images:
                image = fallback_images[name]
            elif len({id(v) for v in fallback_images.values()}) == 1:
                image = next(iter(fallback_images.values()))
        if image is not None and uv is not None and uv.shape == (len(vertices), 2):
            factor = getattr(material, "baseColorFactor", None)
            if factor is not None:
                f = np.asarray(factor, dtype=np.float64).reshape(-1)[:3]
                f = f / 255.0 if f.max() > 1.0 else f
                if not np.allclose(f, 1.0):
                    image = np.clip(np.round(image * f), 0, 255).astype(np.uint8)
            return _Part(vertices, faces, None, uv, image)
        if material is not None:
            main = np.asarray(material.main_color, dtype=np.uint8).reshape(-1)[:3]
            return _Part(vertices, faces, np.tile(main, (len(vertices), 1)))
    return _Part(vertices, faces)


def _read_with_trimesh(path: Path) -> list[_Part]:
    """OBJ/GLB/GLTF/...: one part per scene geometry (node transforms applied).

    The scene is loaded with ``force="scene"`` and merged by :func:`_merge_parts` rather than with
    ``force="mesh"``: trimesh's own concatenation drops vertex colours when parts mix colour and
    material visuals, and it needs Pillow to pack textures.
    """
    loaded = trimesh.load(str(path), force="scene", process=False)
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, trimesh.Trimesh):
        meshes = [loaded]
    else:
        meshes = []
    fallback: dict = {}
    needs_images = any(
        isinstance(m.visual, trimesh.visual.TextureVisuals)
        and m.visual.uv is not None
        and _material_image(m.visual.material) is None
        for m in meshes
    )
    if needs_images:
        ext = path.suffix.lower()
        if ext == ".obj":
            fallback = {k: _read_image(p) for k, p in _obj_material_images(path).items() if p.is_file()}
        elif ext in (".glb", ".gltf"):
            fallback = _gltf_material_images(path)
    return [_trimesh_part(m, fallback) for m in meshes if len(m.faces)]


def _merge_parts(parts: Sequence[_Part]) -> _Part:
    parts = [p for p in parts if len(p.vertices) and len(p.faces)]
    if not parts:
        return _Part(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    if len(parts) == 1:
        return parts[0]
    textured = [p for p in parts if p.texture is not None]
    one_texture = bool(textured) and len(textured) == len(parts) and all(
        p.texture.shape == textured[0].texture.shape and np.array_equal(p.texture, textured[0].texture)
        for p in textured
    )
    if textured and not one_texture:
        log.warning("mesh parts use different textures or mix textures and colours; baking to vertex colours")
        parts = [
            _Part(p.vertices, p.faces, sample_texture(p.texture, p.uv)) if p.texture is not None else p
            for p in parts
        ]
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    colors = None
    if any(p.colors is not None for p in parts):
        grey = np.array([128, 128, 128], dtype=np.uint8)
        colors = np.concatenate(
            [p.colors if p.colors is not None else np.tile(grey, (len(p.vertices), 1)) for p in parts]
        )
    if one_texture:
        return _Part(vertices, faces, colors, np.concatenate([p.uv for p in parts]), parts[0].texture)
    return _Part(vertices, faces, colors)


def load_mesh(path, unit: str = "mm", obj_id: int = 1, name: str | None = None) -> ObjectModel:
    """Load a PLY, OBJ (+MTL/texture) or GLB/GLTF mesh as one :class:`ObjectModel` in millimetres.

    Scenes are flattened into a single mesh (transforms applied). Vertex colours (PLY
    ``red green blue``, glTF ``COLOR_0``, face colours) become per-vertex RGB; UV textures are kept as
    ``uv`` + ``texture``; a material with only a base colour is baked into vertex colours. Vertex order
    is kept as the file stores it (trimesh ``process=False``); the model is not re-centred.

    Example: ``duck = load_mesh("duck.glb", unit="m", obj_id=9)``.
    """
    path = Path(path)
    scale = _unit_scale(unit)
    if not path.exists():
        raise ModelError(f"mesh file not found: {path}")
    if not path.is_file():
        raise ModelError(f"not a mesh file: {path}")
    ext = path.suffix.lower().lstrip(".")
    if ext not in trimesh.available_formats():
        raise ModelError(f"unsupported mesh format {ext!r}: {path}")
    object_name = None
    try:
        if ext == "ply":
            part, object_name = _read_ply(path)
            parts = [part]
        else:
            parts = _read_with_trimesh(path)
    except ModelError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parser failure becomes one clear error
        raise ModelError(f"cannot read mesh {path}: {type(exc).__name__}: {exc}") from exc
    merged = _merge_parts(parts)
    if len(merged.vertices) == 0 or len(merged.faces) == 0:
        raise ModelError(f"mesh has no vertices or no faces: {path}")
    vertices = merged.vertices * scale
    if not np.isfinite(vertices).all():
        raise ModelError(f"mesh has non-finite vertex coordinates: {path}")
    return ObjectModel(
        obj_id=obj_id,
        name=name if name is not None else (object_name or path.stem),
        vertices=vertices,
        faces=merged.faces,
        vertex_colors=merged.colors,
        uv=merged.uv,
        texture=merged.texture,
    )


# --------------------------------------------------------------------------------------------------
# BOP models folders
# --------------------------------------------------------------------------------------------------


def rescale_to_diameter(models: Sequence[ObjectModel], diameter_mm: float) -> list[ObjectModel]:
    """Copies of ``models`` scaled about their origin so each has diameter ``diameter_mm`` (0: unchanged).

    Example: ``cars = rescale_to_diameter(load_models("builtin", obj_ids=[3]), 4500.0)``.
    """
    if diameter_mm <= 0:
        return list(models)
    out = []
    for m in models:
        s = diameter_mm / m.diameter
        out.append(ObjectModel(m.obj_id, m.name, m.vertices * s, m.faces, m.vertex_colors, m.uv, m.texture,
                               _scale_info(m.info, s)))
    return out


def _select(models: list[ObjectModel], obj_ids, source) -> list[ObjectModel]:
    models = sorted(models, key=lambda m: m.obj_id)
    if obj_ids is None:
        return models
    wanted = sorted({int(i) for i in obj_ids})
    have = {m.obj_id for m in models}
    missing = [i for i in wanted if i not in have]
    if missing:
        raise ModelError(f"obj_ids {missing} not found in {source}; available: {sorted(have)}")
    return [m for m in models if m.obj_id in set(wanted)]


def _bop_model_files(folder: Path) -> dict[int, Path]:
    files: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        m = bop_io.MODEL_NAME_RE.match(p.name)
        if m and p.is_file():
            oid = int(m.group(1))
            if oid in files:
                raise ModelError(f"two model files for obj_id {oid} in {folder}: {files[oid].name}, {p.name}")
            files[oid] = p
    return files


def model_names(models_dir) -> dict[int, str]:
    """``{obj_id: name}`` of a BOP models folder, read from the PLY headers only (no mesh is loaded).

    The name is the ``object_name`` comment synthgen writes (what :func:`load_mesh` calls the model),
    else the file's stem (``obj_000001``). A missing folder gives ``{}``.

    Example: ``model_names("out/lm/models")  # {1: 'ape', 2: 'benchvise', ...}``.
    """
    folder = Path(models_dir)
    if not folder.is_dir():
        return {}
    return {oid: _ply_comments(p)[1] or p.stem for oid, p in _bop_model_files(folder).items()}


def load_models(source, unit: str = "mm", obj_ids: Iterable[int] | None = None) -> list[ObjectModel]:
    """Load object models from ``"builtin"``, ``"builtin:car"``, a BOP ``models/`` folder or a single mesh file.

    A folder must hold ``obj_XXXXXX.ply`` files (obj_id from the name); its ``models_info.json``
    entries are kept (symmetries included, lengths scaled by ``unit``) and any missing key is
    computed. A single file becomes obj_id 1. ``obj_ids`` selects a subset; the result is sorted by
    obj_id. ``unit`` is ignored for ``"builtin"`` (defined in mm).

    Example: ``models = load_models("/data/lm/models", obj_ids=[1, 5, 9])``.
    """
    _unit_scale(unit)
    if isinstance(source, str) and source == "builtin":
        from synthgen.builtin_objects import builtin_models

        return _select(builtin_models(), obj_ids, "builtin models")
    if isinstance(source, str) and source.startswith("builtin:"):
        from synthgen.builtin_objects import builtin_extra

        try:
            return _select([builtin_extra(source.split(":", 1)[1])], obj_ids, source)
        except ValueError as exc:
            raise ModelError(str(exc)) from None
    path = Path(source)
    if not path.exists():
        raise ModelError(f"model source not found: {path}")
    if path.is_file():
        return _select([load_mesh(path, unit=unit, obj_id=1)], obj_ids, path)

    files = _bop_model_files(path)
    if not files:
        raise ModelError(f"no obj_XXXXXX.ply model files in folder: {path}")
    if obj_ids is not None:
        wanted = sorted({int(i) for i in obj_ids})
        missing = [i for i in wanted if i not in files]
        if missing:
            raise ModelError(f"obj_ids {missing} not found in {path}; available: {sorted(files)}")
        files = {i: files[i] for i in wanted}
    info_path = path / "models_info.json"
    file_info: dict = {}
    if info_path.is_file():
        try:
            file_info = {int(k): v for k, v in json.loads(info_path.read_text()).items()}
        except (ValueError, TypeError, AttributeError) as exc:
            raise ModelError(f"cannot parse models info {info_path}: {exc}") from exc
    scale = UNIT_TO_MM[unit]
    models = []
    for oid, ply in sorted(files.items()):
        model = load_mesh(ply, unit=unit, obj_id=oid)
        if oid in file_info:
            info = dict(model.info)
            try:
                entry = _scale_info(file_info[oid], scale)
                if "symmetries_discrete" in entry:
                    entry["symmetries_discrete"] = _symmetry_discrete_list(entry["symmetries_discrete"])
                if "symmetries_continuous" in entry:
                    entry["symmetries_continuous"] = _symmetry_continuous_list(entry["symmetries_continuous"])
            except (ValueError, TypeError, KeyError, AttributeError) as exc:
                raise ModelError(f"bad entry for obj_id {oid} in {info_path}: {exc}") from exc
            info.update(entry)
            model.info = info
        models.append(model)
    return models


def _models_info_text(info_by_id: dict[int, dict]) -> str:
    """BOP-style JSON: integer-string keys in numeric order, one object per line."""
    lines = [
        f'  "{oid}": {json.dumps(_jsonable(info_by_id[oid]), sort_keys=True)}' for oid in sorted(info_by_id)
    ]
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    return x


def _save_models_info(path: Path, info_by_id: dict[int, dict]) -> None:
    try:
        from synthgen.dataset.bop_io import save_json  # written concurrently; optional
    except ImportError:
        save_json = None
    if save_json is not None:
        save_json(path, {int(k): _jsonable(v) for k, v in info_by_id.items()})
    else:
        path.write_text(_models_info_text(info_by_id))


def _ply_bytes(model: ObjectModel, texture_file: str | None) -> bytes:
    from trimesh.exchange.ply import export_ply

    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    if model.vertex_colors is not None:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=model.vertex_colors)
    if texture_file is not None:
        mesh.vertex_attributes["texture_u"] = model.uv[:, 0].astype(np.float32)
        mesh.vertex_attributes["texture_v"] = model.uv[:, 1].astype(np.float32)
    data = export_ply(mesh, encoding="binary", vertex_normal=True, include_attributes=True)
    head, sep, body = data.partition(b"end_header\n")
    lines = head.decode("ascii").splitlines()
    extra = []
    if texture_file is not None:
        extra.append(f"comment TextureFile {texture_file}")
    if model.name and "\n" not in model.name:
        extra.append(f"comment {_PLY_NAME_COMMENT} {model.name}")
    # comments go right after the "format" line, before the element definitions
    lines[2:2] = extra
    return ("\n".join(lines) + "\n").encode("ascii") + sep + body


def write_bop_models(models: Sequence[ObjectModel], models_dir) -> Path:
    """Write ``obj_XXXXXX.ply`` (binary, mm, normals, colours or texture_u/v) and ``models_info.json``.

    Textured models also get ``obj_XXXXXX.png`` referenced by a ``comment TextureFile`` header line
    (as in BOP's YCB-V/HB models). Returns the folder.

    Example: ``write_bop_models(load_models("builtin"), out / "models")``.
    """
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    ids = [m.obj_id for m in models]
    if len(set(ids)) != len(ids):
        raise ModelError(f"duplicate obj_ids in models to write to {models_dir}: {sorted(ids)}")
    info_by_id = {}
    for m in models:
        stem = bop_io.model_stem(m.obj_id)
        texture_file = None
        if m.is_textured:
            texture_file = f"{stem}.png"
            _write_png(models_dir / texture_file, m.texture)
        (models_dir / f"{stem}.ply").write_bytes(_ply_bytes(m, texture_file))
        info_by_id[m.obj_id] = m.info if m.info else compute_model_info(m.vertices)
    _save_models_info(models_dir / "models_info.json", info_by_id)
    return models_dir


def model_fingerprint(model: ObjectModel) -> str:
    """SHA-256 hex digest of a model's geometry and appearance (vertices, faces, colours, uv, texture).

    Stable across processes; independent of ``obj_id``, ``name`` and ``info``. Use it as a cache key
    for per-object derived data.

    Example: ``cache_dir / f"{model_fingerprint(m)[:16]}.npz"``.
    """
    h = hashlib.sha256(b"synthgen-model-v1")
    for tag, arr, dtype in (
        (b"vertices", model.vertices, np.float64),
        (b"faces", model.faces, np.int64),
        (b"colors", model.vertex_colors, np.uint8),
        (b"uv", model.uv, np.float64),
        (b"texture", model.texture, np.uint8),
    ):
        h.update(tag)
        if arr is None:
            h.update(b"<none>")
            continue
        a = np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<"))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()
