"""Non-annotated scene geometry ("props"): distractors, occluders, supports and interior furniture.

Plain dataclasses and numpy/trimesh geometry, no bpy. A :class:`Prop` is a unit primitive (or a
model) with a model-to-world pose and a per-axis scale, plus a procedural material. The Blender
layer builds exactly :func:`prop_mesh`'s triangles, so what the planner rasterises to check
visibility is what Cycles renders.

Example::

    p = Prop(shape="box", scale=[100, 50, 20], t=[0, 0, 10])
    mesh = prop_mesh(p)            # trimesh.Trimesh in world mm
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import lru_cache

import numpy as np
import trimesh

from synthgen.generate.lights import LightSpec
from synthgen.geometry import rotation_about_axis

# Unit primitives: boxes and cylinders span [-0.5, 0.5] along each axis before scaling, spheres
# and cones have unit diameter, so ``scale`` is the prop's size in mm along its own axes.
SHAPES = ("box", "cylinder", "sphere", "cone", "torus", "model")
PATTERNS = ("plain", "checker", "noise", "stripes")


@dataclass
class Prop:
    """One untracked object: a unit ``shape`` scaled by ``scale`` (mm) and posed by ``R``/``t`` (model to world).

    ``shape="model"`` uses model ``obj_id`` (mm, unscaled when ``scale`` is [1, 1, 1]) with its own
    material. Other props have a base colour (sRGB 0..1), an optional second colour mixed in by
    ``pattern`` with ``pattern_scale`` repeats per metre of the prop's own size, ``roughness``,
    ``metallic`` and ``emission`` (strength of a glow in the base colour, for lamp shades and screens).
    ``texture``: name of a PBR set of ``materials.textures_dir`` that replaces the procedural material ("": none).
    """

    shape: str
    scale: list = field(default_factory=lambda: [1.0, 1.0, 1.0])
    R: list = field(default_factory=lambda: np.eye(3).tolist())
    t: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    obj_id: int = 0
    color: list = field(default_factory=lambda: [0.5, 0.5, 0.5])
    color2: list = field(default_factory=lambda: [0.2, 0.2, 0.2])
    pattern: str = "plain"
    pattern_scale: float = 10.0  # repeats per metre
    roughness: float = 0.6
    metallic: float = 0.0
    emission: float = 0.0
    role: str = "distractor"
    texture: str = ""

    def to_dict(self) -> dict:
        """JSON-ready dict. Example: ``json.dumps(prop.to_dict())``."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Prop":
        """Inverse of :meth:`to_dict`. Example: ``Prop.from_dict({"shape": "box"})``."""
        return cls(**data)


@lru_cache(maxsize=None)
def unit_mesh(shape: str) -> trimesh.Trimesh:
    """The unit primitive ``shape`` (see module docstring), shared by the planner and Blender.

    Example: ``unit_mesh("cylinder").bounds``.
    """
    if shape == "box":
        return trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    if shape == "cylinder":
        return trimesh.creation.cylinder(radius=0.5, height=1.0, sections=32)
    if shape == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    if shape == "cone":
        cone = trimesh.creation.cone(radius=0.5, height=1.0, sections=32)
        cone.apply_translation((0.0, 0.0, -0.5))
        return cone
    if shape == "torus":
        return trimesh.creation.torus(major_radius=0.35, minor_radius=0.15, major_sections=32, minor_sections=16)
    raise ValueError(f"unknown prop shape '{shape}' (one of {', '.join(SHAPES)})")


def prop_local_mesh(prop: Prop, models_by_id: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (scaled, in the prop's own frame, mm) and faces of ``prop``.

    Example: ``V, F = prop_local_mesh(Prop("sphere", scale=[50, 50, 50]))``.
    """
    if prop.shape == "model":
        model = models_by_id[prop.obj_id]
        V, F = np.asarray(model.vertices, float), np.asarray(model.faces)
    else:
        mesh = unit_mesh(prop.shape)
        V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    return V * np.asarray(prop.scale, float), F


def prop_mesh(prop: Prop, models_by_id: dict | None = None) -> trimesh.Trimesh:
    """``prop``'s triangles in the world frame (mm).

    Example: ``prop_mesh(Prop("box", scale=[10, 10, 10], t=[0, 0, 5])).bounds``.
    """
    V, F = prop_local_mesh(prop, models_by_id)
    return trimesh.Trimesh(V @ np.asarray(prop.R, float).T + np.asarray(prop.t, float), F, process=False)


def props_mesh(props: list, models_by_id: dict | None = None) -> trimesh.Trimesh | None:
    """All ``props`` as one world-frame mesh (None when there are none).

    Example: ``scene_mesh = props_mesh(layout.props)``.
    """
    meshes = [prop_mesh(p, models_by_id) for p in props]
    return trimesh.util.concatenate(meshes) if meshes else None


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation matrix (from a random unit quaternion).

    Example: ``R = random_rotation(np.random.default_rng(0))``.
    """
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_yaw(rng: np.random.Generator) -> np.ndarray:
    """Rotation about world z by a uniform angle. Example: ``random_yaw(rng)``."""
    return rotation_about_axis([0.0, 0.0, 1.0], rng.uniform(0.0, 2 * np.pi))


def random_material(rng: np.random.Generator, pattern_prob: float = 0.5) -> dict:
    """Random prop material fields (colours, pattern, roughness, metallic) for :class:`Prop`.

    Example: ``Prop("box", **random_material(rng))``.
    """
    color = rng.uniform(0.05, 0.95, 3)
    color2 = np.clip(color * rng.uniform(0.2, 0.8) + rng.uniform(0, 0.3, 3), 0, 1)
    pattern = PATTERNS[1 + int(rng.integers(len(PATTERNS) - 1))] if rng.uniform() < pattern_prob else "plain"
    return {"color": color.tolist(), "color2": color2.tolist(), "pattern": pattern,
            "pattern_scale": float(rng.uniform(10.0, 60.0)), "roughness": float(rng.uniform(0.15, 0.95)),
            "metallic": float(rng.uniform() < 0.15)}


def muted_material(rng: np.random.Generator) -> dict:
    """A plausible wall/floor finish: a desaturated light colour, a subtle pattern, matte.

    Example: ``Prop("box", role="scene", **muted_material(rng))``.
    """
    grey = rng.uniform(0.35, 0.85)
    color = np.clip(grey + rng.uniform(-0.08, 0.08, 3), 0, 1)
    return {"color": color.tolist(), "color2": np.clip(color * rng.uniform(0.75, 0.95), 0, 1).tolist(),
            "pattern": ("plain", "noise", "checker", "stripes")[int(rng.integers(4))],
            "pattern_scale": float(rng.uniform(1.0, 6.0)), "roughness": float(rng.uniform(0.5, 0.95)),
            "metallic": 0.0}


def random_primitive(rng: np.random.Generator, size_mm: float, role: str) -> Prop:
    """A random primitive of about ``size_mm`` (largest extent), random proportions and material, at the origin.

    Example: ``random_primitive(rng, 80.0, "distractor")``.
    """
    shape = ("box", "cylinder", "sphere", "cone", "torus")[int(rng.integers(5))]
    aspect = rng.uniform(0.3, 1.0, 3)
    if shape in ("sphere", "torus"):
        aspect[:] = aspect[0] if shape == "sphere" else [1.0, 1.0, 1.0]
    elif shape in ("cylinder", "cone"):
        aspect[1] = aspect[0]
    scale = size_mm * aspect / aspect.max()
    return Prop(shape=shape, scale=scale.tolist(), role=role, **random_material(rng))


def bounding_radius(prop: Prop, models_by_id: dict | None = None) -> float:
    """Radius (mm) of the sphere about the prop's origin that contains it.

    Example: ``bounding_radius(Prop("box", scale=[10, 10, 10]))  # 8.66``.
    """
    V, _ = prop_local_mesh(prop, models_by_id)
    return float(np.linalg.norm(V, axis=1).max())


@dataclass
class SceneLayout:
    """A static 3D environment (an interior, a tabletop): props, its own lights and the free box.

    ``room_min``/``room_max`` bound the interior (mm, world frame, z up); cameras are kept inside it.
    ``lights`` are :class:`synthgen.generate.lights.LightSpec` (practical lamps); ``world_strength`` is the
    uniform world light that stands in for light from outside.
    """

    props: list = field(default_factory=list)
    lights: list[LightSpec] = field(default_factory=list)
    room_min: list = field(default_factory=lambda: [-1e9, -1e9, -1e9])
    room_max: list = field(default_factory=lambda: [1e9, 1e9, 1e9])
    world_strength: float = 0.2

    def to_dict(self) -> dict:
        """JSON-ready dict (props as :meth:`Prop.to_dict`). Example: ``json.dumps(layout.to_dict())``."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "SceneLayout":
        """Inverse of :meth:`to_dict`. Example: ``SceneLayout.from_dict(json.loads(text)).props[0].shape``."""
        return cls(**{**data, "props": [Prop.from_dict(p) for p in data["props"]],
                      "lights": [LightSpec(**light) for light in data.get("lights", [])]})
