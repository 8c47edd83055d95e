"""Trainer configs: each method's keys (``METHOD.py``, a :class:`trainers.config.TrainerConfig` dataclass and
its checks) and the shipped presets (YAML files installed as package data of ``synthgen.trainers.configs``).

``config=NAME`` on a trainer's command line (``python -m synthgen.trainers.direct_pose config=direct_pose``)
merges ``NAME.yaml`` from here; ``config=PATH.yaml`` merges a file of your own.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path


def shipped_dir() -> Path:
    """The folder of the shipped trainer configs. Example: ``shipped_dir() / "direct_pose.yaml"``."""
    return Path(str(importlib.resources.files(__name__)))


def shipped_config(name: str) -> Path | None:
    """Path of the shipped trainer config ``name`` (``NAME.yaml`` in this package), or None.

    A value that names an existing file, or has a folder or a ``.yaml`` suffix, is not a shipped name.

    Example: ``shipped_config("direct_pose")  # .../synthgen/trainers/configs/direct_pose.yaml``.
    """
    if not name or Path(name).is_file() or Path(name).name != name or name.endswith((".yaml", ".yml")):
        return None
    path = shipped_dir() / f"{name}.yaml"
    return path if path.is_file() else None


def shipped_configs() -> list[str]:
    """Names of the shipped trainer configs, sorted.

    Example: ``shipped_configs()  # ['direct_pose']``.
    """
    return sorted(p.stem for p in shipped_dir().glob("*.yaml"))
