"""Render worker process: ``python -m synthgen.blender.worker``, driven by JSON lines on stdin.

Protocol (one JSON object per line; the setup message is built by :func:`synthgen.generate.render.render_split`):

* in  ``{"type": "setup", "camera": {...}, "render": {...}, "lights": {...}, "materials": {...},
  "backgrounds": {...}, "scene": {...}, "output": {...}, "seed": N, "models_dir": PATH, "threads": N,
  "labels_dir": PATH or null, "builder_setup": {...}}`` -> out ``{"event": "ready"}``: a
  :class:`synthgen.generate.worker_setup.WorkerSetup` (:meth:`~synthgen.generate.worker_setup.WorkerSetup.to_message`), the
  recipe sections the worker reads (of one split, typed by the schema again here) and its own inputs.
  ``models_dir``: the dataset's BOP ``models/``; ``threads``: Cycles render threads; ``labels_dir``: the
  dataset's ``labels/`` whose aspects and keypoints go into each frame's sidecar labels (null:
  ``labels.enabled=false``); ``builder_setup``: what the scene kind's Blender builder needs (the planner's
  ``blender_setup()``, e.g. the junk shop's layouts, built once in the parent;
  :mod:`synthgen.blender.scene_builders`). ``render.recycle_after`` is read by the parent only
  (:class:`synthgen.generate.executor.WorkerProcess` restarts the worker after that many frames, 0: never).
* in  ``{"type": "render", "shard_dir": PATH, "frames": [FrameSpec dicts]}``
  -> out ``{"event": "frame", "index": I, "rss_mb": MiB}`` per frame (rendered here, turned into its files
  and JSON fragment under ``shard_dir`` by :mod:`synthgen.generate.frame_pipeline` on a thread while the next
  frame renders, and sent once they are all written; ``rss_mb``: this process's resident memory after it),
  then ``{"event": "done"}``
* in  ``{"type": "exit"}``
* on failure: out ``{"event": "error", "message": "..."}`` and exit code 1. A crash (a signal) sends nothing;
  the Python stack of each thread at that moment is in the log (:mod:`faulthandler`), and the parent restarts
  the worker (``render.worker_retries``, :func:`synthgen.generate.executor.render_with_restarts`).

Blender prints to the process's stdout from C; the protocol therefore uses a duplicate of the
original stdout, and fd 1 is pointed at the log file named by ``SYNTHGEN_WORKER_LOG``.
"""

from __future__ import annotations

import faulthandler
import json
import os
import sys
import traceback
from pathlib import Path


def _open_protocol_channel():
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    log = os.environ.get("SYNTHGEN_WORKER_LOG") or os.devnull
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.close(fd)
    sys.stdout = os.fdopen(1, "w", buffering=1)
    return proto


def current_rss_mb() -> float:
    """Resident set size of this process in MiB (Linux /proc; 0 where unavailable).

    Example: ``current_rss_mb()``.
    """
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def serve(proto, stdin) -> int:
    """Answer protocol messages until ``exit`` or end of input. Example: ``serve(proto, sys.stdin)``."""
    from synthgen.generate.backgrounds import PhotoBackgrounds
    from synthgen.generate.frame_pipeline import FrameSettings, FrameWriter, RenderedPasses
    from synthgen.labels.prepare import load_labels
    from synthgen.models import load_models
    from synthgen.generate.sampling import FrameSpec
    from synthgen.generate.worker_setup import WorkerSetup
    from synthgen.blender.scene import BlenderScene
    from synthgen.blender.scene_builders import scene_builder

    def send(**event):
        proto.write(json.dumps(event) + "\n")
        proto.flush()

    scene = models = settings = photos = object_labels = None
    for line in stdin:
        msg = json.loads(line)
        if msg["type"] == "setup":
            setup = WorkerSetup.from_message(msg)
            settings = FrameSettings.from_recipe(setup)
            models = {m.obj_id: m for m in load_models(setup.models_dir)}
            scene = BlenderScene(setup, list(models.values()), threads=setup.threads,
                                 builder=scene_builder(setup, setup.builder_setup))
            if setup.labels_dir:
                object_labels = load_labels(Path(setup.labels_dir), list(models))
            if setup.backgrounds.kind == "photos" and setup.backgrounds.dir:
                photos = PhotoBackgrounds(setup.backgrounds.dir)
            send(event="ready")
        elif msg["type"] == "render":
            shard_dir = Path(msg["shard_dir"])
            # Frame i's files are written while frame i + 1 renders; its event follows its last file.
            with FrameWriter(settings, models, photos, object_labels,
                             done=lambda index: send(event="frame", index=index, rss_mb=current_rss_mb())) as writer:
                for frame in msg["frames"]:
                    spec = FrameSpec.from_dict(frame)
                    writer.submit(shard_dir, spec, RenderedPasses(*scene.render(spec)))
                writer.drain()
            send(event="done")
        elif msg["type"] == "exit":
            break
    if scene is not None:
        scene.close()
    return 0


def main() -> int:
    """Entry point of the worker process. Example: ``python -m synthgen.blender.worker``."""
    proto = _open_protocol_channel()
    faulthandler.enable(all_threads=True)  # a crash inside Blender leaves every thread's Python stack in the log
    try:
        return serve(proto, sys.stdin)
    except Exception as exc:  # report any failure to the parent in one line, full trace in the log
        traceback.print_exc(file=sys.stdout)
        message = f"{type(exc).__name__}: {exc}".splitlines()[0]
        proto.write(json.dumps({"event": "error", "message": message}) + "\n")
        proto.flush()
        return 1


if __name__ == "__main__":
    sys.exit(main())
