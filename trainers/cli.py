"""The one command line of every trainer: ``python -m synthgen.trainers.METHOD [train|eval] key=value ...``.

A method module calls :func:`main` with itself (its ``main = entry(__name__)``). It supplies ``METHOD`` (its
name), ``CONFIG`` (its :class:`trainers.config.TrainerConfig` dataclass), ``check_config(cfg) -> list[str]`` (its
value mistakes), ``train(cfg)``, ``network(setup)`` (the network a checkpoint's setup describes), ``run_eval(cfg,
state, path, model, device, out)`` (``eval``: that network, seeded, written to ``out``) and, optionally,
``MANY_ROOTS`` (``data`` may list several folders), ``PATHS`` (``{dotted key: "file" or "folder"}``, paths that
must exist when set) and ``check_paths(cfg)`` (other file checks, raising
:class:`trainers.registry.TrainerUsageError`). Every mistake is one line on stderr and exit code 2: a bad
key or value (before anything is read), a data folder that does not exist, a checkpoint that is missing, not
a checkpoint or another method's; a run folder that a refused run created is removed again.

Example: ``main(sys.modules[__name__], ["eval", "data=out/lm", "checkpoint=runs/x/checkpoints/last.pt"])``.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from types import ModuleType

from omegaconf import DictConfig, OmegaConf

from synthgen.errors import SynthgenError

from .common import select_device
from .config import check_shared, load_train_config
from .loop import eval_folder, prepare_run
from .registry import TrainerUsageError, read_checkpoint, restore

__all__ = ["main", "entry", "load_config", "value_errors", "data_roots", "checkpoint_path", "run_folder"]


def _parse(method: ModuleType, argv) -> DictConfig:
    """The config of ``[train|eval] key=value ...`` (a bad key exits 2, ``--help`` 0: the config engine's)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("train", "eval"):
        argv = argv[1:] + [f"mode={argv[0]}"]
    return load_train_config(method.CONFIG, argv, prog=f"python -m synthgen.trainers.{method.METHOD} [train|eval]")


def value_errors(method: ModuleType, cfg) -> list[str]:
    """The mistakes in ``cfg``'s values, shared keys first, one line each (nothing is read).

    Example: ``value_errors(direct_pose, cfg)  # ["crop must be full or bbox, got 'box'"]``.
    """
    data = OmegaConf.to_container(cfg.data) if OmegaConf.is_config(cfg.data) else cfg.data
    one_root = [] if getattr(method, "MANY_ROOTS", False) or isinstance(data, str) else [
        f"data must be one dataset folder, got {data}"]
    return check_shared(cfg) + one_root + list(method.check_config(cfg))


def load_config(method: ModuleType, argv=None) -> DictConfig:
    """``method``'s config from ``[train|eval] key=value ...``; a bad key or value prints one line and exits 2.

    Example: ``cfg = load_config(direct_pose, ["eval", "data=out/lm"])  # cfg.mode == "eval"``.
    """
    cfg = _parse(method, argv)
    errors = value_errors(method, cfg)
    if errors:
        print(f"error: {errors[0]}", file=sys.stderr)
        raise SystemExit(2)
    return cfg


def data_roots(value) -> list[str]:
    """The dataset folders of a ``data`` value: one path, or a list of them. Example: ``data_roots("out/lm")``."""
    if value is None or value == "":
        return []
    return [str(value)] if isinstance(value, (str, Path)) else [str(v) for v in value]


def checkpoint_path(cfg) -> Path:
    """``eval``'s checkpoint: ``checkpoint``, else ``out/checkpoints/last.pt``. Example: ``checkpoint_path(cfg)``."""
    if cfg.checkpoint:
        return Path(cfg.checkpoint)
    if cfg.out:
        return Path(cfg.out) / "checkpoints" / "last.pt"
    raise TrainerUsageError("eval needs checkpoint=PATH (or out=RUN with RUN/checkpoints/last.pt)")


def run_folder(cfg, method: str) -> Path:
    """Where a run writes: ``out`` (train default ``runs/METHOD``; eval: the checkpoint's run folder).

    Example: ``run_folder(cfg, "direct_pose")  # PosixPath('runs/direct_pose')``.
    """
    if cfg.mode == "eval":
        return eval_folder(cfg.out, checkpoint_path(cfg))
    return Path(cfg.out or f"runs/{method}")


def _check_paths(method: ModuleType, cfg) -> dict | None:
    """The data folders and the device exist; ``eval``: the checkpoint's state (of this method)."""
    paths = {"data": "folder", **({"eval.targets": "file"} if "targets" in cfg.eval else {}),
             **getattr(method, "PATHS", {})}
    for key, kind in paths.items():
        for value in data_roots(OmegaConf.select(cfg, key)):
            if not (Path(value).is_dir() if kind == "folder" else Path(value).is_file()):
                raise TrainerUsageError(f"{key}{' folder' if kind == 'folder' else ''} not found: {value}")
    try:
        select_device(cfg.device)
    except (RuntimeError, ValueError) as exc:
        raise TrainerUsageError(str(exc)) from None
    if hasattr(method, "check_paths"):
        method.check_paths(cfg)
    if cfg.mode != "eval":
        return None
    return read_checkpoint(checkpoint_path(cfg), method=method.METHOD)


def _evaluate(method: ModuleType, cfg, state: dict) -> dict:
    """``eval``: the checkpoint's network restored on the seeded run's device, evaluated by the method."""
    device = prepare_run(cfg)
    model = restore(state, device)
    return method.run_eval(cfg, state, checkpoint_path(cfg), model, device, run_folder(cfg, method.METHOD))


def _remove_if_new(out: Path, existed: bool) -> None:
    """Remove ``out`` when this run created it and it holds no checkpoint (nothing of value is lost)."""
    if not existed and out.is_dir() and not any(out.glob("checkpoints/*.pt")):
        shutil.rmtree(out, ignore_errors=True)


def main(method: ModuleType, argv=None) -> int:
    """Run ``method`` (a module, see above) on a command line; returns the exit code (0, or 2 for a mistake;
    an unknown key or ``--help`` exits from the config engine, 2 or 0).

    Example: ``main(direct_pose, ["data=out/lm", "out=runs/dp", "epochs=1"])``.
    """
    cfg = _parse(method, argv)
    out, existed = None, True
    try:
        errors = value_errors(method, cfg)
        if errors:
            raise TrainerUsageError(errors[0])
        state = _check_paths(method, cfg)
        out = run_folder(cfg, method.METHOD)
        existed = out.exists()
        if cfg.mode == "eval":
            _evaluate(method, cfg, state)
        else:
            method.train(cfg)
    except (SynthgenError, ValueError, FileNotFoundError, KeyError) as exc:
        print(f"error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        if out is not None:
            _remove_if_new(out, existed)
        return 2
    return 0


def entry(module_name: str):
    """The ``main(argv=None) -> int`` of the method module named ``module_name``: :func:`main` with that module.

    Example: ``main = entry(__name__)`` in a method module, then ``main(["data=out/lm", "out=runs/x", "epochs=1"])``.
    """
    def method_main(argv=None) -> int:
        return main(sys.modules[module_name], argv)

    method_main.__doc__ = (f"Command line ``python -m synthgen.trainers.{module_name.rsplit('.', 1)[-1]} [train|eval] "
                           "key=value ...`` (see ``--help``); returns the exit code, 2 for a mistake.")
    return method_main
