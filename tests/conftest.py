"""Shared fixtures: tiny datasets rendered once per test session with real Blender."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# A per-session label cache: tests neither read nor pollute the user's ~/.cache/synthgen.
os.environ["SYNTHGEN_CACHE"] = tempfile.mkdtemp(prefix="synthgen-test-cache-")

# Small images keep the suite fast; K is LINEMOD's scaled to 160x120 and the camera moves closer so
# objects still cover a few thousand pixels.
TINY = [
    "camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
    "camera.cy=60.3", "views.r_min=330", "views.r_max=450", "views.lookat_jitter_mm=10", "views.margin_px=2",
    "render.samples=8", "render.denoise=false", "progress=false", "labels.n_aspects=16", "labels.views=600",
]


def tiny_overrides(out: Path, *extra: str) -> list[str]:
    """Overrides for a tiny linemod dataset in ``out``."""
    return [f"out={out}", *TINY, *extra]


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``synthgen`` in a subprocess and capture its output."""
    return subprocess.run([sys.executable, "-m", "synthgen.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=timeout, env=dict(os.environ))


def worker_pids(log_dir: Path) -> list[int]:
    """Blender worker processes logging into ``log_dir``: this test's only, never another run's."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if b"synthgen.blender.worker" not in (proc / "cmdline").read_bytes():
                continue
            env = dict(kv.split(b"=", 1) for kv in (proc / "environ").read_bytes().split(b"\0") if b"=" in kv)
        except OSError:
            continue
        if env.get(b"SYNTHGEN_WORKER_LOG", b"").decode().startswith(str(log_dir) + os.sep):
            pids.append(int(proc.name))
    return pids


def wait_dead(pid: int, timeout: float = 5.0) -> None:
    """Until ``pid`` has exited (a zombie counts): then it writes nothing more."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
                return
        except (OSError, IndexError):
            return
        time.sleep(0.005)


def write_room_blend(path: Path) -> Path:
    """Write, with a Blender subprocess, a .blend holding a floor, a table at 0.72 m, a wall and a lamp."""
    code = (
        "import bpy\n"
        "bpy.ops.wm.read_factory_settings(use_empty=True)\n"
        "bpy.ops.mesh.primitive_plane_add(size=8, location=(0, 0, 0))\n"
        "bpy.ops.mesh.primitive_cube_add(size=1, location=(0, 0, 0.7))\n"
        "bpy.context.object.scale = (1.2, 0.8, 0.04)\n"
        "bpy.ops.mesh.primitive_cube_add(size=1, location=(0, 2.0, 1.5))\n"
        "bpy.context.object.scale = (8, 0.1, 3)\n"
        "bpy.ops.object.light_add(type='POINT', location=(0.5, -0.5, 2.5))\n"
        "bpy.context.object.data.energy = 300\n"
        f"bpy.ops.wm.save_as_mainfile(filepath={str(path)!r})\n")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    return path


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """6 images in shards of 4 (so 2 shards), all builtin objects, rendered with workers=1."""
    out = tmp_path_factory.mktemp("tiny") / "ds"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=6", "frames_per_shard=4", "workers=1"))
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Trainer tests: one intra-op thread. On a small shared CPU, OpenMP spinning makes small convs
    many times slower. Does nothing for tests whose modules do not import torch."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
