"""Trainer configs: one base of the keys every method shares, one Augment, Eval, Detect and PnP section each.

A method's config is a dataclass extending :class:`TrainerConfig`. It loads as recipes do (the same YAML
reader, ``extends:`` included, the same one-line errors): the schema's defaults, then ``config=PATH.yaml`` or
``config=NAME`` (a shipped config, :mod:`trainers.configs`), then dotted ``key=value`` overrides.

Example: ``cfg = load_train_config(DirectPoseConfig, ["optim.lr=0.001"])  # cfg.optim.lr == 0.001``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, List, Optional

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from synthgen.generate.config import RecipeError, read_yaml_chain
from synthgen.schema_help import config_error_message, config_keys, did_you_mean, documented, key_rows, key_table

from .configs import shipped_config, shipped_configs, shipped_dir
from .data import THESIS_OCCLUDER_FRAC, AugmentConfig
from .inference import CROPS, DetectConfig

__all__ = ["TrainerConfig", "AugmentSection", "EvalSection", "PnPSection", "DetectConfig", "load_train_config",
           "SplitEvalSection", "config_keys", "find_config", "loader_workers", "check_shared"]


@dataclass
class AugmentSection:
    """Online augmentation of the training images (:class:`trainers.data.AugmentConfig`), occluder sizes as
    fractions of ``image_size`` (thesis: 10-40 px at 224 px). A method changes a default by extending it.
    """

    enabled: bool = documented(True, "augment training images (thesis §3.4.3, §4.5.2)")
    background_prob: float = documented(0.0, "probability of re-pasting the object (rgba/) over a new background")
    backgrounds_dir: str = documented("", "photo folder for those backgrounds ('': procedural ones)")
    occlusion_prob: float = documented(0.2, "probability of one random occluder (thesis: 0.2)")
    occlusion_min_frac: float = documented(THESIS_OCCLUDER_FRAC[0], "occluder size range, fraction of image_size")
    occlusion_max_frac: float = THESIS_OCCLUDER_FRAC[1]
    occlusion_patch_prob: float = documented(0.5, "probability that an occluder is a background patch, not a colour")
    occlusion_around_keypoints: bool = documented(False, "centre occluders on keypoints, not random object pixels")
    occlusion_keypoint_scale: float = documented(1.0, "occluder size factor when centred on keypoints")
    hue: float = documented(0.05, "hue shift, uniform in [-hue, hue] of the hue circle")
    saturation: float = documented(0.3, "saturation factor, uniform in [1 - x, 1 + x]")
    exposure: float = documented(0.3, "value (brightness) factor, uniform in [1 - x, 1 + x]")
    box_shift: float = documented(0.0, "crops: move the crop box by up to this fraction of its size (detector-like)")
    box_scale: float = documented(0.0, "crops: scale the crop box by a factor uniform in [1 - x, 1 + x]")


@dataclass
class EvalSection:
    """What the final evaluation and ``eval`` read, and how they find the crops."""

    crops: str = documented(
        "detected", "detected (a segmentation head on the full image finds the crop) or gt_oracle (GT box: a "
                    "perfect detector)")
    shards: Optional[List[int]] = documented(None, "evaluate these shards instead of the held-out ones")


@dataclass
class SplitEvalSection(EvalSection):
    """:class:`EvalSection` plus any BOP split (no synthgen files needed) and a BOP targets file picking its instances."""

    split: str = documented(
        "", "eval mode: a BOP split of data to evaluate whole (e.g. test; no synthgen files needed); empty: the "
            "held-out shards")
    targets: str = documented("", "eval mode: BOP targets file (test_targets_bop19.json) picking the instances")


@dataclass
class PnPSection:
    """The pose from 2D-3D keypoints (:func:`trainers.geometry.solve_pose`, one set of defaults for every method)."""

    method: str = documented("epnp", "epnp, sqpnp, iterative or lambdatwist (needs poselib)")
    ransac: bool = True
    reprojection_error: float = documented(3.0, "RANSAC inlier threshold in crop pixels")
    iterations: int = 500


@dataclass
class TrainerConfig:
    """The keys every trainer has. A method's config extends it (``python -m synthgen.trainers.METHOD --help``)."""

    data: Any = documented(MISSING, "synthgen/BOP dataset folder (required)")
    out: str = documented("", "run folder (train: runs/METHOD; eval: the checkpoint's run folder)")
    mode: str = documented("train", "train | eval (or the first word on the command line)")
    checkpoint: str = documented("", "eval: checkpoint file (default OUT/checkpoints/last.pt)")
    image_size: int = documented(128, "network input side in px")
    bbox_pad: float = documented(1.3, "crop side = this times the larger side of the object's box")
    obj_ids: Optional[List[int]] = None
    min_visib_fract: float = 0.0
    holdout: int = documented(1, "last N shards held out for the final evaluation")
    steps_per_epoch: int = documented(0, "cap on steps per epoch (0: whole epoch)")
    min_steps_per_epoch: int = documented(
        0, "at least this many steps per epoch: a smaller training set is passed over again (fresh shuffle and "
           "augmentation), so a budget in epochs does not shrink with the data (0: one pass)")
    workers: int = documented(-1, "DataLoader workers (-1: min(2, cpus))")
    device: str = documented("auto", "auto (CUDA when available), cpu, cuda or cuda:N")
    threads: int = documented(0, "torch CPU threads (0: torch's default; 1 is fastest on small shared CPUs)")
    seed: int = 0
    resume: bool = documented(True, "continue from OUT/checkpoints when one exists")
    keep_checkpoints: int = documented(3, "epoch_XXXX.pt files kept (last.pt always)")
    progress: bool = True
    augment: AugmentSection = field(default_factory=AugmentSection)
    eval: EvalSection = field(default_factory=EvalSection)
    detect: DetectConfig = field(default_factory=DetectConfig)


def loader_workers(cfg) -> int | None:
    """DataLoader workers of ``cfg.workers`` (-1 → None: :func:`trainers.data.make_loader`'s ``min(2, cpus)``).

    Example: ``make_loader(ds, 8, num_workers=loader_workers(cfg))``.
    """
    return None if cfg.workers is None or int(cfg.workers) < 0 else int(cfg.workers)


def check_shared(cfg) -> list[str]:
    """Mistakes in the shared keys and sections (values only; nothing is read), each a line naming its key.

    Example: ``check_shared(cfg)  # ["eval.crops must be one of ['detected', 'gt_oracle'], got 'gt'"]``.
    """
    from synthgen.pose.pnp import PNP_METHODS

    errors = choice_errors(cfg, {"mode": ("train", "eval"), "eval.crops": CROPS,
                                 **({"pnp.method": sorted(PNP_METHODS)} if "pnp" in cfg else {})})
    if cfg.detect.size < -1 or not 0.0 < cfg.detect.threshold < 1.0:
        errors.append(f"detect.size must be >= -1 and detect.threshold in (0, 1), got {cfg.detect.size}, "
                      f"{cfg.detect.threshold}")
    if cfg.detect.merge_gap < 0:
        errors.append(f"detect.merge_gap must be >= 0, got {cfg.detect.merge_gap}")
    errors += minimum_errors(cfg, ("image_size", "keep_checkpoints"), 1)
    errors += minimum_errors(cfg, ("holdout", "steps_per_epoch", "min_steps_per_epoch"), 0)
    if "pnp" in cfg and cfg.pnp.method == "lambdatwist" and not _has_module("poselib"):
        errors.append("pnp.method=lambdatwist needs the optional poselib package (pip install poselib)")
    try:  # AugmentConfig checks its own bounds
        AugmentConfig.from_section(cfg.augment, int(cfg.image_size))
    except ValueError as exc:
        errors.append(str(exc))
    return errors


def _has_module(name: str) -> bool:
    try:
        __import__(name)
    except ImportError:
        return False
    return True


def choice_errors(cfg, choices: dict) -> list[str]:
    """One line for each key of ``choices`` (``{dotted key: allowed values}``) whose value is not allowed.

    Example: ``choice_errors(cfg, {"crop": ("bbox", "full")})  # ["crop must be one of ['bbox', 'full'], got 'box'"]``.
    """
    return [f"{key} must be one of {list(allowed)}, got {OmegaConf.select(cfg, key)!r}"
            for key, allowed in choices.items() if OmegaConf.select(cfg, key) not in allowed]


def minimum_errors(cfg, keys, least: float) -> list[str]:
    """One line for each of the dotted ``keys`` whose value is below ``least``.

    Example: ``minimum_errors(cfg, ("epochs", "batch_size"), 1)  # ["epochs must be >= 1, got 0"]``.
    """
    return [f"{key} must be >= {least}, got {OmegaConf.select(cfg, key)}" for key in keys
            if OmegaConf.select(cfg, key) < least]


class _ConfigError(Exception):
    pass


def find_config(name: str, key: str = "config", near: Path | None = None) -> Path:
    """Path of a trainer config: a YAML file (beside ``near`` first), else a shipped one by name.

    Example: ``find_config("direct_pose")  # .../synthgen/trainers/configs/direct_pose.yaml``.
    """
    as_path = Path(name)
    if as_path.suffix in (".yaml", ".yml") or as_path.is_file():
        for candidate in ([near / as_path] if near is not None and not as_path.is_absolute() else []) + [as_path]:
            if candidate.is_file():
                return candidate
        raise RecipeError(f"{key}: file '{name}' not found")
    found = shipped_config(name)
    if found is None:
        known = shipped_configs()
        raise RecipeError(f"{key}: unknown config '{name}'{did_you_mean(name, known)}; known: {', '.join(known)}")
    return found


def _usage(schema, base, prog: str) -> str:
    doc = (getattr(schema, "__doc__", "") or "").strip().splitlines()
    lines = [f"usage: {prog} [config=PATH.yaml|NAME] [key=value ...] [-h|--help]"]
    if doc and not doc[0].startswith(getattr(schema, "__name__", "?") + "("):
        lines += ["", doc[0]]
    lines += ["", "keys (default):"]
    lines += key_table(key_rows(schema, base, config_keys(base, leaves_only=True)))
    lines += ["", f"config=PATH.yaml merges a YAML file over the defaults (config=NAME a shipped one: "
              f"{', '.join(shipped_configs())}; 'extends: NAME' in a file merges its parent first); key=value "
              "overrides (dotted keys, YAML values, e.g. data.shards=[0,1]) are applied last."]
    return "\n".join(lines)


def _merge(cfg, other, known, where):
    try:
        return OmegaConf.merge(cfg, other)
    except OmegaConfBaseException as exc:
        raise _ConfigError(config_error_message(exc, known) + (f" in {where}" if where else "")) from None


def _check_key(key: str, leaves: set, sections: set, base) -> None:
    if key in sections:
        first = next(k for k in config_keys(base, leaves_only=True) if k.startswith(key + "."))
        raise _ConfigError(f"'{key}' is a section; set one of its keys, e.g. '{first}'")
    if key not in leaves and not any(key.startswith(leaf + ".") or key.startswith(leaf + "[") for leaf in leaves):
        raise _ConfigError(f"unknown key '{key}'{did_you_mean(key, config_keys(base))}")


def load_train_config(schema_dataclass, argv: Iterable[str] | None, prog: str | None = None) -> DictConfig:
    """Typed trainer config: schema defaults, then ``config=PATH|NAME`` (its ``extends:`` chain), then ``key=value``.

    Example: ``cfg = load_train_config(Train, ["lr=0.001"])   # cfg.lr == 0.001``.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = prog or Path(sys.argv[0] or "train").name
    try:
        base = OmegaConf.structured(schema_dataclass)
    except OmegaConfBaseException as exc:
        raise TypeError(f"load_train_config: bad schema {schema_dataclass!r}: {exc}") from None
    if any(a in ("-h", "--help") for a in argv):
        print(_usage(schema_dataclass, base, prog))
        raise SystemExit(0)
    known = config_keys(base)
    leaves = set(config_keys(base, leaves_only=True))
    try:
        cfg = base
        overrides = []
        for item in argv:
            item = item[2:] if item.startswith("--") else item
            if "=" not in item or item.startswith("="):
                raise _ConfigError(f"argument '{item}': expected key=value (or --help)")
            key, value = item.split("=", 1)
            if key == "config" and "config" not in leaves:
                chain = read_yaml_chain(find_config(value), find_config, shipped_dir(), "config")
                for path, data in chain:
                    cfg = _merge(cfg, OmegaConf.create(data), known, str(path))
                continue
            _check_key(key, leaves, set(known) - leaves, base)
            overrides.append(f"{key}={value}")
        try:
            dot = OmegaConf.from_dotlist(overrides)
        except OmegaConfBaseException as exc:
            raise _ConfigError(f"override: {str(exc).splitlines()[0]}") from None
        cfg = _merge(cfg, dot, known, "")
        missing = sorted(k for k in leaves if OmegaConf.is_missing(cfg, k))
        if missing:
            raise _ConfigError(f"missing required value for '{missing[0]}' (set {missing[0]}=...)")
    except (_ConfigError, RecipeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    OmegaConf.set_struct(cfg, True)
    return cfg
