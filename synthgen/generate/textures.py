"""PBR texture sets and HDRI environment maps from user folders (pure: no bpy, nothing downloaded).

``materials.textures_dir`` holds texture sets in the common layout (ambientCG, Poly Haven's "ambientCG
style" exports): files named ``<prefix>_Color``, ``<prefix>_Roughness``, ``<prefix>_NormalGL`` (OpenGL
green up) or ``<prefix>_Normal``/``<prefix>_NormalDX`` (DirectX, green down) and optionally
``<prefix>_Displacement``, JPG or PNG, any case, one set per folder or several side by side (flat). A set
is named by its folder and prefix relative to the root, e.g. ``Wood049_1K-JPG/Wood049_1K``; it is usable
when it has a ``_Color`` map. ``lights.hdri_dir`` holds equirectangular ``.hdr``/``.exr`` maps. Both
folders are scanned once into sorted lists, so an index drawn from a seed names the same file on every
machine; a missing or empty folder, or one without a usable file, is one :class:`RecipeError` line that
names the key.

Example::

    sets = find_texture_sets("/data/ambientcg")          # [TextureSet(name='Wood049_1K-JPG/Wood049_1K', ...)]
    hdris = find_hdris("/data/polyhaven/hdris")          # ['studio_small_09_2k.hdr', ...]
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from synthgen.generate.backgrounds import image_size
from synthgen.generate.config import RecipeError
from synthgen.generate.props import Prop
from synthgen.generate.sampling import WorldLight

TEXTURES_KEY = "materials.textures_dir"
HDRI_KEY = "lights.hdri_dir"
MAP_PATTERN = re.compile(r"^(?P<prefix>.+)_(?P<map>color|roughness|normalgl|normaldx|normal|displacement)"
                         r"\.(?:jpe?g|png)$", re.IGNORECASE)
HDRI_SUFFIXES = (".hdr", ".exr")
HEADER_BYTES = 1 << 18  # a JPEG's frame header follows its EXIF block: read this much to find it
TEXTURED_SHAPES = ("box", "cylinder", "sphere", "cone", "torus")


@dataclass(frozen=True)
class TextureSet:
    """One PBR set: ``name`` (folder/prefix relative to the root) and its maps' paths relative to the root
    ("" when absent). ``normal_directx``: the normal map has DirectX's green-down convention."""

    name: str
    color: str
    roughness: str = ""
    normal: str = ""
    normal_directx: bool = False
    displacement: str = ""


def _folder_error(key: str, folder, message: str) -> RecipeError:
    return RecipeError(f"bad value for '{key}': folder '{folder}' {message}")


def _walk(key: str, folder) -> list[tuple[str, str]]:
    """``(relative dir, file name)`` of every file under ``folder``, sorted; errors for a missing folder."""
    root = Path(folder)
    if not root.is_dir():
        raise _folder_error(key, folder, "does not exist" if not root.exists() else "is not a folder")
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        rel = Path(dirpath).relative_to(root).as_posix()
        out += [("" if rel == "." else rel, name) for name in sorted(filenames)]
    if not out:
        raise _folder_error(key, folder, "is empty")
    return out


def _readable_image(path: Path) -> bool:
    """A PNG/JPEG header with a size in the file's first bytes (most JPEGs need the first few kB only)."""
    with open(path, "rb") as f:
        head = f.read(HEADER_BYTES // 16)
        return image_size(head) is not None or image_size(head + f.read(HEADER_BYTES)) is not None


def find_texture_sets(folder, key: str = TEXTURES_KEY) -> list[TextureSet]:
    """Every usable texture set under ``folder`` (recursively), sorted by name.

    Files are grouped by folder and by the prefix before ``_Color``/``_Roughness``/... (case-insensitive).
    A set's maps must be readable PNG/JPEG files (header checked); ``_NormalGL`` wins over a DirectX normal.

    Example: ``[s.name for s in find_texture_sets("textures")]  # ['Bricks/Bricks_1K', 'Wood_1K']``.
    """
    groups: dict[tuple[str, str], dict[str, str]] = {}
    for rel, name in _walk(key, folder):
        match = MAP_PATTERN.match(name)
        if match:
            group = groups.setdefault((rel, match["prefix"]), {})
            group.setdefault(match["map"].lower(), f"{rel}/{name}" if rel else name)
    sets = []
    for (rel, prefix), maps in groups.items():
        if "color" not in maps or not all(_readable_image(Path(folder) / p) for p in maps.values()):
            continue
        directx = "normalgl" not in maps and ("normal" in maps or "normaldx" in maps)
        normal = maps.get("normalgl") or maps.get("normal") or maps.get("normaldx", "")
        sets.append(TextureSet(f"{rel}/{prefix}" if rel else prefix, maps["color"], maps.get("roughness", ""),
                               normal, directx, maps.get("displacement", "")))
    if not sets:
        raise _folder_error(key, folder, "holds no usable texture set (readable *_Color.jpg/.png maps, with "
                                         "optional *_Roughness, *_NormalGL/*_Normal, *_Displacement)")
    return sorted(sets, key=lambda s: s.name)


def _hdri_header_ok(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(10)
    if path.suffix.lower() == ".exr":
        return head[:4] == b"\x76\x2f\x31\x01"
    return head.startswith((b"#?RADIANCE", b"#?RGBE"))


def find_hdris(folder, key: str = HDRI_KEY) -> list[str]:
    """Paths (relative to ``folder``, sorted) of every readable ``.hdr`` (Radiance) or ``.exr`` (OpenEXR) map.

    Example: ``find_hdris("hdris")  # ['outdoor/park_2k.hdr', 'studio.exr']``.
    """
    found = [f"{rel}/{name}" if rel else name for rel, name in _walk(key, folder)
             if name.lower().endswith(HDRI_SUFFIXES)]
    found = [p for p in found if _hdri_header_ok(Path(folder) / p)]
    if not found:
        raise _folder_error(key, folder, "holds no readable .hdr/.exr environment map")
    return sorted(found)


def texturable(prop: Prop) -> bool:
    """Whether a prop gets a texture set: a primitive that does not glow (lamp shades keep theirs).

    Example: ``texturable(Prop("box"))  # True``.
    """
    return prop.shape in TEXTURED_SHAPES and prop.emission <= 0


def draw_textures(rng: np.random.Generator, props: list, sets: list) -> list[str]:
    """A texture set name per :class:`Prop` ("" for those not :func:`texturable`): one draw per material, so
    props that share a material (a table top and its legs, the boards of a shelf) share the set.

    Example: ``draw_textures(np.random.default_rng(0), [Prop("box")], sets)  # ['Wood_1K']``.
    """
    chosen: dict[tuple, str] = {}
    out = []
    for p in props:
        if not texturable(p):
            out.append("")
            continue
        key = (tuple(p.color), tuple(p.color2), p.pattern, p.role)
        if key not in chosen:
            chosen[key] = sets[int(rng.integers(len(sets)))].name
        out.append(chosen[key])
    return out


def draw_world(rng: np.random.Generator, hdris: list, strength: float) -> WorldLight:
    """The frame's environment light: an HDRI, its rotation about world z (degrees) and its strength.

    Example: ``draw_world(np.random.default_rng(0), ["sky.hdr"], 0.8)  # WorldLight(hdri='sky.hdr', ...)``.
    """
    return WorldLight(hdri=hdris[int(rng.integers(len(hdris)))], rotation_deg=float(rng.uniform(0.0, 360.0)),
                      strength=float(strength))


def textured(props: list, names: list) -> list[Prop]:
    """Copies of ``props`` with their ``texture`` set to ``names`` (the same order).

    Example: ``spec.props = textured(spec.props, draw_textures(rng, spec.props, sets))``.
    """
    return [replace(p, texture=n) for p, n in zip(props, names)]

