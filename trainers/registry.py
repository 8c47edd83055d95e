"""The trainer methods by name, and the method a checkpoint belongs to.

The core imports no method: it asks this registry. A checkpoint stores its method's name (``"method"``) and
what its network needs at test time under ``"setup"``; an older one is known by its metadata key (``setup``:
direct_pose, ``meta``: aspect_keypoints, ``model_meta``: curriculum), read by :func:`checkpoint_setup` alike.

Example: ``module = method_module(checkpoint_method(read_checkpoint("runs/dp/checkpoints/last.pt")))``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

from synthgen.errors import SynthgenError

from .common import load_checkpoint

__all__ = ["METHODS", "TrainerUsageError", "method_module", "checkpoint_method", "checkpoint_setup", "read_checkpoint",
           "restore"]

METHODS = ("direct_pose", "aspect_keypoints", "curriculum")
LEGACY_KEYS = {"setup": "direct_pose", "meta": "aspect_keypoints", "model_meta": "curriculum"}


class TrainerUsageError(SynthgenError, ValueError):
    """A bad key, value, path or checkpoint given to a trainer: one line, exit 2, nothing written."""


def method_module(name: str) -> ModuleType:
    """The module of method ``name`` (``synthgen.trainers.NAME``). Example: ``method_module("direct_pose").main``."""
    if name not in METHODS:
        raise TrainerUsageError(f"unknown method '{name}' (known: {', '.join(METHODS)})")
    return importlib.import_module(f"{__package__}.{name}")


def checkpoint_method(state) -> str | None:
    """The method name of a checkpoint's state, or None when it is no trainer's.

    Example: ``checkpoint_method({"method": "curriculum", "model": {}})  # 'curriculum'``.
    """
    if not isinstance(state, dict) or "model" not in state:
        return None
    if state.get("method") in METHODS:
        return state["method"]
    return next((name for key, name in LEGACY_KEYS.items() if isinstance(state.get(key), dict)), None)


def checkpoint_setup(state) -> dict | None:
    """A checkpoint's ``setup`` (what its network needs at test time), under whichever key it was written.

    Example: ``checkpoint_setup({"method": "aspect_keypoints", "meta": {"image_size": 64}, "model": {}})["image_size"]``.
    """
    if not isinstance(state, dict):
        return None
    return next((state[k] for k in LEGACY_KEYS if isinstance(state.get(k), dict)), None)


def read_checkpoint(path, key: str = "checkpoint", method: str | None = None) -> dict:
    """The state of the trainer checkpoint ``path`` (``method``: it must be that method's), read on the CPU.

    Example: ``state = read_checkpoint("runs/ak/checkpoints/last.pt", method="aspect_keypoints")``.
    """
    path = Path(path)
    if not path.is_file():
        raise TrainerUsageError(f"{key} not found: {path}")
    try:
        state = load_checkpoint(path)
    except Exception:  # noqa: BLE001 - any unreadable file is the same user mistake
        raise TrainerUsageError(f"{key} {path} is not a trainer checkpoint (torch.load cannot read it)") from None
    found = checkpoint_method(state)
    if found is None:
        raise TrainerUsageError(f"{key} {path} is not a trainer checkpoint (no network and method in it)")
    if method is not None and found != method:
        raise TrainerUsageError(f"{key} {path} is a {found} checkpoint, not a {method} one")
    return state


def restore(state: dict, device):
    """The network of a trainer checkpoint's state on ``device``: its method's ``network(setup)``, weights loaded.

    Example: ``net = restore(read_checkpoint("runs/dp/checkpoints/last.pt"), "cpu")``.
    """
    net = method_module(checkpoint_method(state)).network(checkpoint_setup(state))
    net.load_state_dict(state["model"])
    return net.to(device)
