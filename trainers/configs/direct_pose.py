"""The keys of ``python -m synthgen.trainers.direct_pose`` (thesis chapter 3) and their value checks.

Example: ``cfg = cli.load_config(direct_pose, ["data=out/lm", "crop=bbox", "loss.seg_context=256"])``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

from synthgen.schema_help import documented

from ..config import TrainerConfig, choice_errors, minimum_errors

__all__ = ["REGULARIZERS", "ROTATIONS", "DirectPoseConfig", "ModelSection", "LossSection", "OptimSection", "CONFIG",
           "check_config"]

REGULARIZERS = ("none", "quadratic", "exponential")
ROTATIONS = ("auto", "allocentric", "egocentric")


REGULARIZERS = ("none", "quadratic", "exponential")
ROTATIONS = ("auto", "allocentric", "egocentric")
@dataclass
class ModelSection:
    """Network widths (§3.2)."""

    stem: List[int] = documented([32, 64, 128], "channels of the three 5x5 stride-2 convs")
    blocks: int = 3
    layers: int = documented(3, "densely connected 3x3 convs per block")
    growth: int = documented(32, "dense growth rate (channels per 3x3 conv)")
    bottleneck: int = documented(4, "1x1 bottleneck width = bottleneck * growth")
    fc: int = 1024
    dropout: float = 0.2
    per_object_head: bool = documented(True, "one 7-vector per object, picked by obj_id")
    t_scale: float = documented(1000.0, "mm per unit of the predicted translation")
    seg_head: bool = documented(True, "crop=bbox: segmentation head on the stem features (finds the crop at eval)")
    seg_channels: int = documented(32, "width of the segmentation head")


@dataclass
class LossSection:
    """J = alpha L_t + beta L_r + gamma L_p + lam reg(q) (Eq. 3.7, §3.4.2)."""

    alpha: float = 3.0
    beta: float = 10.0
    gamma: float = 20.0
    lam: float = 8.0
    regularizer: str = documented("exponential", "none | quadratic | exponential")
    n_points: int = documented(4, "random model points per sample for L_p")
    point_pool: int = documented(1000, "model points per object to draw them from")
    pixel_scale: float = documented(0.0, "L_p divisor in px (0: the input image width)")
    min_depth_mm: float = 10.0
    symmetric: bool = documented(True, "min of J over the object's discrete symmetries (models_info)")
    seg_weight: float = documented(1.0, "weight of the segmentation head's BCE on the crop's mask_visib (crop=bbox)")
    seg_context: int = documented(
        0, "crop=bbox: also train the segmentation head on the whole image letterboxed to this side in px, as "
           "the detection pass sees it (0: crops only; detecting at a larger detect.size sharpens the box)")


@dataclass
class OptimSection:
    """Adam, lr halved every 40 epochs (§3.4.1)."""

    lr: float = 5e-4
    lr_step: int = 40
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    grad_clip: float = documented(0.0, "max gradient norm (0: off)")


@dataclass
class DirectPoseConfig(TrainerConfig):
    """Direct pose regression (thesis ch. 3): python -m synthgen.trainers.direct_pose [train|eval] data=DIR [key=value ...]"""

    epochs: int = 170
    batch_size: int = 8
    crop: str = documented("full", "full (whole image, thesis) | bbox (crop-relative SITE translation)")
    rotation: str = documented("auto", "auto (allocentric for crop=bbox, else egocentric) | allocentric | egocentric")
    split: str = "train_pbr"
    val_every: int = documented(1, "held-out median errors every N epochs (0: never)")
    final_eval: bool = True
    iou: bool = documented(True, "silhouette IoU table (Table 3.5) in the final evaluation")
    model: ModelSection = field(default_factory=ModelSection)
    loss: LossSection = field(default_factory=LossSection)
    optim: OptimSection = field(default_factory=OptimSection)


CONFIG = DirectPoseConfig


def check_config(cfg) -> list[str]:
    """Mistakes in direct_pose's own keys, one line each. Example: ``check_config(cfg)  # []``."""
    errors = choice_errors(cfg, {"loss.regularizer": REGULARIZERS, "crop": ("full", "bbox"), "rotation": ROTATIONS})
    errors += minimum_errors(cfg, ("epochs", "batch_size", "holdout", "loss.n_points", "loss.point_pool"), 1)
    if cfg.model.t_scale <= 0:
        errors.append(f"model.t_scale must be > 0, got {cfg.model.t_scale}")
    return errors
