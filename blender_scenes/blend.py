"""Scene kind ``blend``: targets on the support surfaces of the user's own .blend (``scene.blend=PATH``).

The triangles of a .blend are exported once by ``python -m synthgen.blender.export_scene`` and cached by
file content in ``$SYNTHGEN_CACHE/scenes``; the room box is the scene's bounding box, so cameras stay
inside the modelled space. Frames are planned by :class:`synthgen.blender_scenes.interior.InteriorPlanner`;
the worker opens the file itself (builder ``blend_file``) and uses its lamps and world as they are.

Example::

    env = BLEND.environment(load_recipe("junkshop", ["scene.blend=shop.blend"]), models_by_id)
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from synthgen.generate.config import require
from synthgen.errors import SynthgenError
from synthgen.labels.prepare import cache_root
from synthgen.generate.planning import make_environment
from synthgen.generate.props import SceneLayout
from synthgen.blender_scenes.interior import InteriorPlanner
from synthgen.blender_scenes.kind import SceneKind


class SceneError(SynthgenError, RuntimeError):
    """A scene file cannot be used (unreadable, no geometry)."""


def blend_layout(path: Path):
    """``(SceneLayout, vertices_mm, faces)`` of the .blend at ``path``.

    Example: ``layout, V, F = blend_layout(Path("junkshop.blend"))``.
    """
    path = Path(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:24]
    cached = cache_root() / "scenes" / f"{digest}.npz"
    if not cached.is_file():
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_name(f"{cached.stem}.{os.getpid()}.tmp.npz")
        result = subprocess.run([sys.executable, "-m", "synthgen.blender.export_scene", str(path.resolve()), str(tmp)],
                                capture_output=True, text=True)
        if result.returncode != 0 or not tmp.is_file():
            lines = [l for l in result.stderr.strip().splitlines() if l.strip()]
            raise SceneError(lines[-1] if lines else f"scene.blend={path}: Blender could not read it")
        tmp.replace(cached)
    data = np.load(cached)
    V, F = data["vertices"], data["faces"]
    layout = SceneLayout(props=[], lights=[], room_min=V.min(axis=0).tolist(), room_max=V.max(axis=0).tolist(),
                         world_strength=1.0)
    return layout, V, F


class BlendFile(SceneKind):
    """``scene.kind=blend``: the interior is the user's .blend file, opened by the worker as it is."""

    name = "blend"
    planner = InteriorPlanner
    builder = "blend_file"

    def validate(self, cfg) -> None:
        """``scene.blend`` names an existing .blend file. Example: ``BLEND.validate(cfg)``."""
        blend = cfg.scene.blend
        if blend:
            require(Path(blend).is_file() and blend.endswith(".blend"), "scene.blend", f"'{blend}' is not a .blend file")
        require(bool(blend), "scene.kind", "blend needs scene.blend=PATH")

    def environment_key(self, cfg) -> tuple:
        """The file, the seed of its supports and their flatness. Example: ``BLEND.environment_key(cfg)``."""
        return cfg.scene.blend, cfg.scene.layout_seed, cfg.scene.support_min_normal_z

    def environment(self, cfg, models_by_id: dict):
        """The file's triangles (exported once, cached by content) and their supports.

        Example: ``env = BLEND.environment(cfg, models_by_id)``.
        """
        layout, V, F = blend_layout(Path(cfg.scene.blend))
        return make_environment(layout, cfg.scene.layout_seed, cfg.scene.support_min_normal_z, vertices=V, faces=F)


BLEND = BlendFile()
