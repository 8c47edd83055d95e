"""User .blend scenes as planning environments (pure side; Blender runs in a subprocess).

The triangles of a .blend are exported once by ``python -m synthgen.blender.export_scene`` and cached by
file content in ``$SYNTHGEN_CACHE/scenes``; the room box is the scene's bounding box, so cameras stay
inside the modelled space. The scene's own lamps and world are used as they are when rendering.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from .errors import SynthgenError
from .labels import cache_root
from .props import SceneLayout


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
