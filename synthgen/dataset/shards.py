"""The shard layout of a render, output folder ownership, and atomic shard completion (pure Python, no bpy).

This module is the one owner of where a render puts things:

* image ``index`` (0 .. num_images-1) is frame ``im_id = index % frames_per_shard`` of shard
  ``index // frames_per_shard`` (:func:`frame_position`, :func:`shard_indices`);
* a shard is rendered in ``DIR/.synthgen_tmp/<split>/<shard:06d>/`` (:func:`tmp_shard_dir`) — outside
  ``<split>/`` so BOP tools never see it — one frame at a time; each frame's JSON fragment
  (``frag/<im_id:06d>.json``, :func:`fragment_path`) is written last, so a frame is done exactly when
  its fragment exists (:func:`frame_done`). When every frame is done the scene_*.json files and the
  sidecar labels (:data:`LABELS_FILE`, :func:`sidecar_path`) are assembled and the folder is renamed
  into ``DIR/<split>/<shard:06d>`` (:func:`final_shard_dir`) in one ``os.rename``: a shard is whole or
  absent;
* worker logs go to ``DIR/.synthgen_tmp/logs/`` (:func:`logs_dir`).

One run writes a folder at a time: :func:`output_lock` holds an OS file lock (``flock``) on
``DIR/.synthgen_tmp/lock`` for the whole run, which the kernel drops when the process dies.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from synthgen import __version__

from synthgen.dataset import bop_io
from synthgen.generate.config import content_fingerprint, to_yaml
from synthgen.errors import SynthgenError

META_FILE = "synthgen_dataset.json"
RECIPE_FILE = "synthgen_recipe.yaml"
LABELS_FILE = "synthgen_labels.json"
TMP_DIR = ".synthgen_tmp"
LOCK_FILE = "lock"  # inside TMP_DIR, where BOP tools, validate and resume never look
LOGS_DIR = "logs"  # inside TMP_DIR
FRAGMENTS_DIR = "frag"  # inside a shard's temporary folder


class OutputError(SynthgenError, RuntimeError):
    """The output folder cannot be used as asked (foreign content, different recipe...)."""


class OutputLocked(OutputError):
    """Another process is rendering into the output folder (it holds the folder's lock)."""


@dataclass
class ShardPlan:
    """One shard: its id, the global image indices it holds, and which of them still need rendering."""

    shard: int
    indices: list
    pending: list

    @property
    def complete(self) -> bool:
        """True when the shard needs no rendering. Example: ``plan.complete``."""
        return not self.pending


def shard_count(num_images: int, frames_per_shard: int) -> int:
    """Number of shards for ``num_images``. Example: ``shard_count(2500, 1000) == 3``."""
    return -(-num_images // frames_per_shard)


def frame_position(index: int, frames_per_shard: int) -> tuple[int, int]:
    """``(shard, im_id)`` of global image ``index``. Example: ``frame_position(2503, 1000) == (2, 503)``."""
    return index // frames_per_shard, index % frames_per_shard


def shard_indices(shard: int, num_images: int, frames_per_shard: int) -> list[int]:
    """Global image indices of ``shard``, in im_id order. Example: ``shard_indices(2, 2500, 1000)[0] == 2000``."""
    return list(range(shard * frames_per_shard, min(num_images, (shard + 1) * frames_per_shard)))


def final_shard_dir(root: Path, split: str, shard: int) -> Path:
    """Where a finished shard lives. Example: ``final_shard_dir(Path("out"), "train_pbr", 0)``."""
    return bop_io.shard_dir(root, split, shard)


def tmp_shard_dir(root: Path, split: str, shard: int) -> Path:
    """Where a shard is built before it is moved into place. Example: ``tmp_shard_dir(root, "train_pbr", 0)``."""
    return Path(root) / TMP_DIR / split / f"{shard:06d}"


def logs_dir(root: Path) -> Path:
    """Where the render workers of the dataset at ``root`` log. Example: ``logs_dir(Path("out/lm"))``."""
    return Path(root) / TMP_DIR / LOGS_DIR


def sidecar_path(shard_dir: Path) -> Path:
    """The synthgen labels sidecar of a shard folder. Example: ``sidecar_path(final_shard_dir(root, "train_pbr", 0))``."""
    return Path(shard_dir) / LABELS_FILE


def fragment_path(tmp_dir: Path, im_id: int) -> Path:
    """The JSON fragment of frame ``im_id`` in a shard's temporary folder. Example: ``fragment_path(tmp, 3)``."""
    return Path(tmp_dir) / FRAGMENTS_DIR / f"{int(im_id):06d}.json"


def write_fragment(tmp_dir: Path, im_id: int, fragment: dict) -> None:
    """Store a frame's JSON fragment atomically; its presence marks the frame complete.

    Example: ``write_fragment(tmp_shard_dir(root, "train_pbr", 0), 3, frag)``.
    """
    with bop_io.atomic_path(fragment_path(tmp_dir, im_id)) as tmp:
        tmp.write_text(json.dumps(fragment))


def frame_done(tmp_dir: Path, im_id: int) -> bool:
    """True when frame ``im_id`` of a shard's temporary folder is complete (its fragment exists).

    Example: ``frame_done(chunk.shard_dir, frame["im_id"])``.
    """
    return fragment_path(tmp_dir, im_id).is_file()


def done_frames(tmp_dir: Path) -> set:
    """im_ids whose fragment exists in a shard's temporary folder. Example: ``done_frames(tmp)``."""
    folder = Path(tmp_dir) / FRAGMENTS_DIR
    return {int(p.stem) for p in folder.glob("[0-9]*.json")} if folder.is_dir() else set()


def plan_shards(root: Path, cfg) -> list[ShardPlan]:
    """Shard plans for the dataset at ``root``: complete shards have no pending frames.

    Example: ``[p.shard for p in plan_shards(Path(cfg.out), cfg) if not p.complete]``.
    """
    plans = []
    fps, split = cfg.frames_per_shard, cfg.output.split
    for shard in range(shard_count(cfg.num_images, fps)):
        indices = shard_indices(shard, cfg.num_images, fps)
        if final_shard_dir(root, split, shard).is_dir():
            plans.append(ShardPlan(shard, indices, []))
            continue
        done = done_frames(tmp_shard_dir(root, split, shard))
        plans.append(ShardPlan(shard, indices, [i for i in indices if frame_position(i, fps)[1] not in done]))
    return plans


def read_meta(root: Path) -> dict | None:
    """The dataset's ``synthgen_dataset.json``, or None. Example: ``read_meta(Path("out/linemod"))``."""
    path = Path(root) / META_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def declared_splits(root) -> list[str]:
    """The split folders a synthgen dataset declares in its meta file, else ``["train_pbr"]``.

    Example: ``declared_splits("out/cars")  # ['train_pbr', 'val', 'test']``.
    """
    try:
        meta = read_meta(Path(root))
    except (OSError, ValueError):
        meta = None
    return list((meta or {}).get("splits") or ["train_pbr"])


def lock_path(root: Path) -> Path:
    """The render lock file of the dataset folder ``root``. Example: ``lock_path(Path("out/lm"))``."""
    return Path(root) / TMP_DIR / LOCK_FILE


def _refuse_unusable(root: Path, meta: dict | None) -> None:
    """Raise OutputError for a path that is a file, or a non-empty folder that holds no synthgen dataset."""
    if root.exists() and not root.is_dir():
        raise OutputError(f"out={root}: exists and is not a folder")
    if meta is None and root.is_dir() and any(p.name != TMP_DIR for p in root.iterdir()):
        raise OutputError(f"out={root}: folder is not empty and holds no synthgen dataset; choose another out=")


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


@contextmanager
def output_lock(root: Path) -> Iterator[None]:
    """Hold the exclusive render lock of the dataset folder ``root`` for the ``with`` block.

    The lock is ``flock`` on :func:`lock_path`; the kernel releases it when the process dies, so a
    ``kill -9`` leaves no stale lock (a left-over lock file is simply locked again). Raises
    :class:`OutputError` for a folder no run may use (a file, foreign content) before creating
    anything, and :class:`OutputLocked` naming the folder and the holder's pid when another run holds
    the lock; nothing is written then. On exit the lock file (and an empty ``.synthgen_tmp``) is removed.

    Example::

        with output_lock(Path(cfg.out)):
            prepare_output(Path(cfg.out), cfg)
    """
    root = Path(root)
    _refuse_unusable(root, read_meta(root) if root.is_dir() else None)
    path = lock_path(root)
    while True:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            pid = holder if holder.isdigit() else "unknown"
            raise OutputLocked(f"out={root}: another synthgen render (pid {pid}) is writing this folder; "
                               "wait for it to finish or choose another out=") from None
        if _same_file(fd, path):
            break
        os.close(fd)  # the holder removed this file as it let go: lock the one that stands there now
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield
    finally:
        if _same_file(fd, path):
            path.unlink()
            try:
                path.parent.rmdir()
            except OSError:  # it still holds an interrupted run's frames
                pass
        os.close(fd)


def _remove_keeping_lock(path: Path, lock: Path) -> None:
    """Delete ``path`` (a file or a whole tree) except ``lock`` and the folders that lead to it."""
    if path == lock:
        return
    if path in lock.parents:
        for child in path.iterdir():
            _remove_keeping_lock(child, lock)
    elif path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def prepare_output(root: Path, cfg) -> str:
    """Claim ``root`` for ``cfg``; returns "new" or "resume". Call it holding :func:`output_lock`.

    Refuses a non-empty folder that is not a synthgen dataset, and a dataset of a different recipe
    unless ``overwrite=true`` (which deletes only synthgen datasets, never foreign folders). A new dataset's
    ``synthgen_dataset.json`` also records its ``views.source`` (``views_source``: split, path, sha256).

    Example: ``prepare_output(Path(cfg.out), cfg)``.
    """
    root = Path(root)
    fingerprint = content_fingerprint(cfg)
    meta = read_meta(root)
    _refuse_unusable(root, meta)
    if meta is not None and meta.get("fingerprint") == fingerprint and meta.get("synthgen_version") != __version__:
        if not cfg.overwrite:
            raise OutputError(
                f"out={root}: was rendered by synthgen {meta.get('synthgen_version')} (this is {__version__}); "
                "resuming would mix frames of two renderer versions; choose another out= or pass overwrite=true")
        _remove_keeping_lock(root, lock_path(root))
        meta = None
    if meta is not None and meta.get("fingerprint") != fingerprint:
        if not cfg.overwrite:
            raise OutputError(
                f"out={root}: holds a dataset of a different recipe ('{meta.get('recipe')}', seed "
                f"{meta.get('seed')}); choose another out= or pass overwrite=true to replace it")
        _remove_keeping_lock(root, lock_path(root))
        meta = None
    if meta is not None:
        return "resume"
    root.mkdir(parents=True, exist_ok=True)
    (root / RECIPE_FILE).write_text(to_yaml(cfg))
    info = {"synthgen_version": __version__, "recipe": cfg.name, "seed": cfg.seed,
            "num_images": cfg.num_images, "frames_per_shard": cfg.frames_per_shard,
            "split": cfg.output.split, "splits": list(cfg.splits) or [cfg.output.split],
            "fingerprint": fingerprint}
    from synthgen.generate.view_source import recipe_view_sources  # it reads datasets through this module

    sources = recipe_view_sources(cfg)
    if sources:  # the real poses the views follow: path and sha256 of their GT files, per split
        info["views_source"] = sources
    with bop_io.atomic_path(root / META_FILE) as tmp:
        tmp.write_text(json.dumps(info, indent=2, sort_keys=True))
    return "new"


def write_camera_json(root: Path, cfg) -> None:
    """Write BOP ``camera.json`` from the recipe's camera. Example: ``write_camera_json(root, cfg)``."""
    c = cfg.camera
    bop_io.save_json(Path(root) / "camera.json", {
        "cx": float(c.cx), "cy": float(c.cy), "depth_scale": float(cfg.output.depth_scale),
        "fx": float(c.fx), "fy": float(c.fy), "height": int(c.height), "width": int(c.width)})


def finalize_shard(root: Path, split: str, shard: int, im_ids: list) -> Path:
    """Assemble scene_*.json and the labels sidecar from fragments and move the shard into place.

    Example: ``finalize_shard(root, "train_pbr", 0, list(range(1000)))``.
    """
    tmp = tmp_shard_dir(root, split, shard)
    # A worker killed mid-write leaves an atomic temporary; its frame was rendered again on resume,
    # so the temporary is garbage that must not be published with the shard.
    bop_io.remove_atomic_temporaries(tmp, recursive=True)
    frags = {i: json.loads(fragment_path(tmp, i).read_text()) for i in im_ids}
    for name in ("scene_camera", "scene_gt", "scene_gt_info"):
        bop_io.save_json(tmp / f"{name}.json", {str(i): frags[i][name] for i in im_ids})
    bop_io.save_json(sidecar_path(tmp), {str(i): frags[i]["labels"] for i in im_ids})
    shutil.rmtree(tmp / FRAGMENTS_DIR)
    final = final_shard_dir(root, split, shard)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp.rename(final)
    return final


def cleanup_tmp(root: Path) -> None:
    """Remove the temporary tree once every shard is complete (the render lock goes when it is released).

    Example: ``cleanup_tmp(root)``.
    """
    tmp = Path(root) / TMP_DIR
    if tmp.is_dir():
        _remove_keeping_lock(tmp, lock_path(root))
        if not any(tmp.iterdir()):
            tmp.rmdir()
