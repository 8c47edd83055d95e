"""The keys of ``python -m synthgen.trainers.curriculum`` (thesis chapter 5): chapters, hard samples, data roots.

Example: ``cfg = cli.load_config(curriculum, ["data=out/lm", "chapters.ch2.lr=0.003"])``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

from synthgen.schema_help import documented

from ..config import AugmentSection as BaseAugment
from ..config import PnPSection, SplitEvalSection, TrainerConfig, choice_errors
from ..curriculum_schedule import batch_layout, curriculum_plan

__all__ = ["CurriculumConfig", "ChapterConfig", "ChaptersConfig", "ModelConfig", "LossConfig", "ScheduleConfig",
           "AugmentSection", "HardConfig", "EvalSection", "CONFIG", "PATHS", "MANY_ROOTS", "check_config"]


@dataclass
class ChapterConfig:
    """One curriculum chapter.

    Example: ``ChapterConfig(epochs=60, lr=0.001, batch_size=16)``.
    """

    epochs: int = 60
    lr: float = 0.001
    batch_size: int = 16
    ch1_fraction: float = documented(1.0, "share of the non-group slots from chapter-1 data (rest: data_ch2)")
    mask_fraction: float = documented(0.0, "share of each batch with random keypoint masking")
    saliency_fraction: float = documented(0.0, "share with saliency-guided occlusion")
    group_fraction: float = documented(0.0, "share from inconsistent pose groups")
    occlusion_scale_start: float = documented(1.0, "keypoint-occluder size factor (chapter-1 data) at the first epoch")
    occlusion_scale_end: float = documented(1.0, "... at the last epoch (linear ramp)")


def _chapter(**kw):
    return field(default_factory=lambda: ChapterConfig(**kw))


@dataclass
class ChaptersConfig:
    """The three chapters (thesis §5.4.1). Example: ``cfg.chapters.ch2.lr  # 0.006``."""

    ch1: ChapterConfig = _chapter(occlusion_scale_start=0.5, occlusion_scale_end=1.5)
    ch2: ChapterConfig = _chapter(epochs=80, lr=0.006, batch_size=32, ch1_fraction=0.5, occlusion_scale_start=1.5,
                                  occlusion_scale_end=1.5)
    ch3: ChapterConfig = _chapter(batch_size=32, ch1_fraction=0.5, mask_fraction=1 / 3, saliency_fraction=1 / 3,
                                  group_fraction=1 / 3, occlusion_scale_start=1.5, occlusion_scale_end=1.5)


@dataclass
class ModelConfig:
    """Backbone width, optional local torchvision weights, head dropout. Example: ``model.width_mult=0.35``."""

    width_mult: float = 1.0
    pretrained: str = documented("", "local torchvision mobilenet_v2 state dict (never downloaded)")
    dropout: float = 0.2


@dataclass
class LossConfig:
    """Weights of the L1 and L2 terms of :func:`trainers.curriculum.keypoint_loss`. Example: ``loss.l2_weight=0``."""

    l1_weight: float = 1.0
    l2_weight: float = 1.0
    symmetric: bool = documented(True, "min of the loss over the object's discrete symmetries (models_info)")


@dataclass
class ScheduleConfig:
    """Per-chapter lr schedule of :func:`trainers.loop.chapter_lr`. Example: ``schedule.end_factor=0.5``."""

    warmup_epochs: float = 1.0
    warmup_start: float = documented(0.1, "warm-up starts at this fraction of the chapter lr")
    end_factor: float = documented(0.5, "lr at the chapter end relative to its lr (exponential decay)")


@dataclass
class AugmentSection(BaseAugment):
    """Online augmentation (:class:`trainers.config.AugmentSection`): the chapters centre occluders on keypoints and
    ramp their size (``chapters.chN.occlusion_scale_*``), so ``occlusion_around_keypoints`` and
    ``occlusion_keypoint_scale`` are theirs; plus the second source's occluders.

    Example: ``augment.backgrounds_dir=/data/VOC2012/JPEGImages augment.occlusion_prob=0.7``.
    """

    background_prob: float = 0.5
    occlusion_prob: float = 0.5
    occlusion_min_frac: float = documented(0.08, "occluder size range, fraction of image_size (x scale)")
    occlusion_max_frac: float = 0.25
    ch2_occlusion_prob: float = documented(0.2, "procedural occluders on data_ch2 (it has 3D occluders)")
    fallback_occlusion_prob: float = documented(0.9, "without data_ch2: occlusion prob of the stand-in half")
    fallback_occlusion_scale: float = documented(2.0, "without data_ch2: keypoint-occluder size factor")


@dataclass
class HardConfig:
    """Hard samples of chapter 3: keypoint masking, saliency occlusion, pose-group mining.

    Example: ``hard.mask_mode=loss hard.group_max_te_mm=40 hard.group_max_re_deg=4``.
    """

    mask_mode: str = documented("patch", "patch (cover keypoints in the image) or loss (zero their loss)")
    mask_keypoints: int = 3
    mask_size_frac: float = 0.15
    saliency_keypoints: int = documented(4, "random keypoints whose loss gives the saliency (0: all)")
    saliency_size_frac: float = 0.3
    saliency_blur_px: int = 5
    group_max_re_deg: float = 4.0
    group_max_te_mm: float = 40.0
    group_reduce: str = "mean"
    group_criterion: str = documented("consistency", "consistency (members disagree) or error (vs GT)")
    mine_groups: int = 64
    mine_every: int = 1


@dataclass
class EvalSection(SplitEvalSection):
    """Crops of the evaluation and the BOP split it reads. Example: ``eval.crops=gt_oracle eval.split=test``."""

    batch_size: int = documented(32, "crops per forward pass when evaluating, validating and mining")


@dataclass
class CurriculumConfig(TrainerConfig):
    """Curriculum training of a MobileNetV2 keypoint regressor (thesis ch. 5); 'eval' evaluates a checkpoint."""

    data: Any = documented(MISSING, "chapter-1 dataset root(s): uniform / photo backgrounds")
    data_ch2: Any = documented(None, "chapter-2 root(s): junkshop renders with 3D occluders")
    curriculum: str = documented("chapters", "chapters or mixed (Table 5.4 ablation)")
    crop: str = "bbox"
    keypoint_set: str = "random18"
    val_every: int = documented(1, "held-out validation every N epochs (0: never)")
    val_max_items: int = documented(64, "held-out items per validation")
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    augment: AugmentSection = field(default_factory=AugmentSection)
    chapters: ChaptersConfig = field(default_factory=ChaptersConfig)
    mixed: ChapterConfig = _chapter(epochs=0, batch_size=32, ch1_fraction=0.5, mask_fraction=0.25, saliency_fraction=0.25,
                                    group_fraction=0.25)
    hard: HardConfig = field(default_factory=HardConfig)
    pnp: PnPSection = field(default_factory=PnPSection)
    detector: str = documented("", "eval.crops=detected: a checkpoint whose segmentation head finds the object "
                                   "(aspect_keypoints, or direct_pose trained with one)")
    eval: EvalSection = field(default_factory=EvalSection)


CONFIG = CurriculumConfig


PATHS = {"data_ch2": "folder", "detector": "file"}
MANY_ROOTS = True  # data and data_ch2 may each list several dataset folders


def check_config(cfg) -> list[str]:
    """Impossible settings of curriculum's own keys (values only; nothing is read), one line each.

    Example: ``check_config(cli.load_config(curriculum, ["data=out/lm"]))  # []``.
    """
    errors = choice_errors(cfg, {"curriculum": ("chapters", "mixed"), "crop": ("bbox", "full"),
                                 "hard.mask_mode": ("patch", "loss"), "hard.group_reduce": ("mean", "max"),
                                 "hard.group_criterion": ("consistency", "error")})
    if int(cfg.image_size) < 32:
        errors.append(f"image_size must be >= 32, got {cfg.image_size}")
    if cfg.eval.crops == "detected" and not cfg.detector:
        errors.append("eval.crops=detected needs detector=PATH (an aspect_keypoints or direct_pose checkpoint "
                      "whose segmentation finds the object without GT), or name the oracle: eval.crops=gt_oracle")
    if cfg.mode == "eval" and cfg.eval.split and cfg.eval.crops != "detected":
        errors.append("eval.split reads BOP splits without synthgen labels: it needs eval.crops=detected")
    for key in ("occlusion_around_keypoints", "occlusion_keypoint_scale"):
        if cfg.augment[key] != BaseAugment.__dataclass_fields__[key].default:
            errors.append(f"augment.{key} is set by the chapters (chapters.chN.occlusion_scale_start / _end)")
    try:
        for ch in curriculum_plan(cfg):
            c = ch.cfg
            batch_layout(int(c.batch_size), float(c.ch1_fraction), float(c.mask_fraction),
                         float(c.saliency_fraction), float(c.group_fraction))
            if float(c.lr) <= 0:
                errors.append(f"{ch.name}: lr must be > 0, got {c.lr}")
    except ValueError as exc:
        errors.append(str(exc))
    return errors
