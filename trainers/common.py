"""Shared trainer plumbing: device choice, checkpoints, CSV logs, shard splits, seeding.

The trainer configs are :mod:`trainers.config`'s; a checkpoint's method is :mod:`trainers.registry`'s.

Example: ``train, held = split_shards("out/lm", holdout=1); seed_everything(0)``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import random
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tqdm.auto import tqdm

from synthgen.dataset import bop_io
from synthgen.dataset.bop_io import atomic_path, json_safe, shard_ids, split_root
from synthgen.dataset.bop_reader import read_shard
from synthgen.dataset.sidecar import pose_group

__all__ = ["select_device", "Checkpointer", "checkpoint_safe", "load_checkpoint", "CsvLog", "progress", "write_summary",
           "split_shards", "split_frames", "heldout_split", "list_shards", "seed_everything"]


def select_device(name: str = "auto") -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; other names (``"cpu"``, ``"cuda"``, ``"cuda:1"``) as given.

    Example: ``device = select_device(cfg.device); model.to(device)``.
    """
    name = str(name or "auto").strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"unknown device '{name}' (use auto, cpu, cuda or cuda:N)") from exc
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"device '{name}' requested but CUDA is not available (use device=auto or cpu)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise RuntimeError(f"device '{name}' requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    return device


def checkpoint_safe(obj):
    """``obj`` with everything but tensors, numbers, strings, bools and None turned into lists / dicts of them.

    Example: ``torch.save(checkpoint_safe({"meta": {"K": np.eye(3)}, "config": cfg}), path)``.
    """
    if obj is None or isinstance(obj, (bool, int, float, str, torch.Tensor)):
        return obj
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if OmegaConf.is_config(obj):
        return checkpoint_safe(OmegaConf.to_container(obj, resolve=True))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return checkpoint_safe(dataclasses.asdict(obj))
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {checkpoint_safe(k): checkpoint_safe(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(checkpoint_safe(v) for v in obj)
    if isinstance(obj, list):
        return [checkpoint_safe(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted(checkpoint_safe(v) for v in obj)
    raise TypeError(f"checkpoint_safe: cannot store a {type(obj).__name__} in a weights_only checkpoint")


def load_checkpoint(path) -> dict:
    """Read a checkpoint on the CPU with ``torch.load(..., weights_only=True)`` (no arbitrary unpickling).

    Example: ``state = load_checkpoint("runs/ak/checkpoints/last.pt"); net.load_state_dict(state["model"])``.
    """
    return torch.load(path, map_location="cpu", weights_only=True)


class Checkpointer:
    """Atomic training checkpoints in ``folder``: ``epoch_XXXX.pt`` per save plus ``last.pt`` for resuming.

    Example::

        ckpt = Checkpointer("runs/direct/checkpoints")
        state = ckpt.load_latest()
        start = 0 if state is None else state["epoch"] + 1
        ...
        ckpt.save({"model": model.state_dict(), "optim": opt.state_dict()}, epoch)
    """

    def __init__(self, folder, keep: int | None = None):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if keep is not None and int(keep) < 1:
            raise ValueError(f"keep must be >= 1 or None, got {keep}")
        self.keep = None if keep is None else int(keep)

    @property
    def last_path(self) -> Path:
        """``folder/last.pt``. Example: ``ckpt.last_path.exists()``."""
        return self.folder / "last.pt"

    def epoch_path(self, epoch: int) -> Path:
        """``folder/epoch_XXXX.pt``. Example: ``ckpt.epoch_path(3)  # .../epoch_0003.pt``."""
        return self.folder / f"epoch_{int(epoch):04d}.pt"

    def epochs(self) -> list[int]:
        """Epochs with an ``epoch_XXXX.pt`` file, ascending. Example: ``ckpt.epochs()  # [0, 1, 2]``."""
        out = []
        for p in self.folder.glob("epoch_*.pt"):
            tail = p.stem[len("epoch_"):]
            if tail.isdigit():
                out.append(int(tail))
        return sorted(out)

    def save(self, state: dict, epoch: int) -> Path:
        """Write ``state`` (plus ``"epoch": epoch``) as ``epoch_XXXX.pt`` and ``last.pt``; returns the epoch file.

        Example: ``ckpt.save({"model": net.state_dict()}, epoch=4)``.
        """
        state = checkpoint_safe(dict(state))
        state["epoch"] = int(epoch)
        path = self.epoch_path(epoch)
        for target in (path, self.last_path):
            with atomic_path(target) as tmp:
                torch.save(state, tmp)
        if self.keep is not None:
            for old in self.epochs()[:-self.keep]:
                try:
                    self.epoch_path(old).unlink()
                except FileNotFoundError:
                    pass
        return path

    def load(self, epoch: int) -> dict:
        """State saved for ``epoch`` (``FileNotFoundError`` when absent). Example: ``ckpt.load(3)["model"]``."""
        path = self.epoch_path(epoch)
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint for epoch {epoch}: {path}")
        return load_checkpoint(path)

    def load_latest(self) -> dict | None:
        """The newest state (``last.pt``, else the newest readable epoch file), on CPU; ``None`` when there is none.

        Example: ``state = ckpt.load_latest(); net.load_state_dict(state["model"]) if state else None``.
        """
        candidates = []
        if self.last_path.is_file():
            candidates.append(self.last_path)
        candidates += [self.epoch_path(e) for e in reversed(self.epochs())]
        for path in candidates:
            try:
                return load_checkpoint(path)
            except Exception as exc:  # noqa: BLE001 - a damaged file: try the next one
                print(f"warning: cannot read checkpoint {path} ({exc}); trying an older one", file=sys.stderr)
        return None


class CsvLog:
    """Append-only CSV with a fixed header: one row per epoch, flushed at once, resumable.

    Example::

        log = CsvLog("runs/direct/log.csv", ["epoch", "loss", "val_add"])
        log.log({"epoch": 0, "loss": 0.42, "val_add": 0.1})
    """

    def __init__(self, path, fields):
        self.path = Path(path)
        self.fields = [str(f) for f in fields]
        if not self.fields:
            raise ValueError("CsvLog needs at least one field")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), [])
            if header != self.fields:
                raise ValueError(f"{self.path}: existing header {header} differs from fields {self.fields}; "
                                 "use another path or the same fields")
        else:
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.fields)

    def log(self, row: dict | None = None, **values) -> None:
        """Append one row (a dict and/or keyword values). Example: ``log.log(epoch=3, loss=0.1)``."""
        row = {**(row or {}), **values}
        unknown = [k for k in row if k not in self.fields]
        if unknown:
            raise ValueError(f"{self.path}: unknown column(s) {unknown}; fields are {self.fields}")
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields).writerow({k: _csv_value(v) for k, v in row.items()})
            f.flush()

    append = log

    def rows(self) -> list[dict]:
        """All rows as dicts of strings. Example: ``[r["loss"] for r in log.rows()]``."""
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))

    def drop_after(self, epoch: int, key: str = "epoch") -> int:
        """Remove rows whose ``key`` column is an integer > ``epoch``; returns how many were removed.

        Example: ``log.drop_after(state["epoch"])`` right after resuming.
        """
        rows = self.rows()
        keep = [r for r in rows if not (str(r.get(key, "")).lstrip("-").isdigit() and int(r[key]) > epoch)]
        if len(keep) != len(rows):
            with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, self.fields)
                w.writeheader()
                w.writerows(keep)
        return len(rows) - len(keep)


def _csv_value(v):
    if isinstance(v, torch.Tensor):
        v = v.item() if v.numel() == 1 else v.tolist()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def progress(iterable, desc: str, total: int | None = None, **kwargs):
    """A tqdm progress bar over ``iterable`` (``total`` taken from ``len`` when omitted).

    Example: ``for batch in progress(loader, f"epoch {e}"): ...``.
    """
    return tqdm(iterable, desc=desc, total=total, dynamic_ncols=True, **kwargs)


def write_summary(path, summary: dict) -> Path:
    """Write an evaluation summary as indented JSON (numpy values converted, NaN as ``null``: :func:`synthgen.dataset.bop_io.json_safe`).

    Example: ``write_summary(Path("runs/dp/summary.json"), {"n": 8, "median_re_deg": np.float32(12.5)})``.
    """
    path = Path(path)
    path.write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    return path


def list_shards(root, split: str = "train_pbr") -> list[int]:
    """Shard (scene) ids of ``root/split``: its 6-digit numeric sub-folders, ascending.

    Example: ``list_shards("out/lm")  # [0, 1, 2]``.
    """
    root, split = split_root(root, split)  # a split folder (out/curriculum/train_photos) works as a root
    folder = Path(root) / split
    if not folder.is_dir():
        raise FileNotFoundError(f"no {split} folder in {root}")
    return shard_ids(folder)


def split_shards(root, holdout: int = 1, split: str = "train_pbr") -> tuple[list[int], list[int]]:
    """``(train_shards, heldout_shards)``: the last ``holdout`` shard ids of ``root/split`` are held out.

    Example: ``train, test = split_shards("out/lm", holdout=1)  # ([0, 1, 2], [3])``.
    """
    shards = list_shards(root, split)
    root, split = split_root(root, split)
    holdout = int(holdout)
    if len(shards) < 2:
        raise ValueError(f"{Path(root) / split}: {len(shards)} shard(s); need at least 2 to hold one out "
                         "(render with a smaller frames_per_shard)")
    if not 1 <= holdout < len(shards):
        raise ValueError(f"holdout must be between 1 and {len(shards) - 1} for {len(shards)} shards, got {holdout}")
    return shards[:-holdout], shards[-holdout:]


def split_frames(root, holdout: int = 1, split: str = "train_pbr") -> tuple[dict[int, list[int]], dict[int, list[int]]]:
    """``(train, heldout)`` frames ``{shard_id: [im_id, ...]}``: :func:`split_shards`, with whole pose groups held out.

    Example: ``train, test = split_frames("out/voc", 1)  # ({0: [0, 1, 2, 3], 1: [0]}, {1: [1, 2, 3], 2: [...]})``.
    """
    train_ids, held_ids = split_shards(root, holdout, split)
    root, split = split_root(root, split)
    frames, groups = {}, {}
    for sid in train_ids + held_ids:
        shard = read_shard(bop_io.shard_dir(root, split, sid))
        frames[sid] = [f.im_id for f in shard]
        groups[sid] = {f.im_id: group["id"] for f in shard if (group := pose_group(f.labels)) is not None}
    held_groups = {g for sid in held_ids for g in groups[sid].values()}
    train, held = {}, {}
    for sid in train_ids + held_ids:
        for im in frames[sid]:
            out = held if sid in held_ids or groups[sid].get(im, -1) in held_groups else train
            out.setdefault(sid, []).append(im)
    return train, held


def heldout_split(root, holdout: int = 1, split: str = "train_pbr", shards=None, mode: str = "train"):
    """``(train, held)`` of one dataset root, the one held-out split of every trainer.

    Example: ``train, held = heldout_split("out/lm", 1)  # ({0: [...]}, {1: [...]})``.
    """
    if shards is not None:
        named = {int(s) for s in shards}
        every = list_shards(root, split)
        return [s for s in every if s not in named], [s for s in every if s in named]
    if int(holdout) <= 0:
        return list_shards(root, split), []
    try:
        return split_frames(root, int(holdout), split)
    except ValueError:
        if mode != "eval":
            raise
        return [], list_shards(root, split)  # one shard: evaluate all of it


def seed_everything(seed: int, deterministic: bool = False) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (CPU and every CUDA device).

    Example: ``seed_everything(cfg.seed)``.
    """
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
    if deterministic:
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
