"""The keys of ``python -m synthgen.trainers.aspect_keypoints`` (thesis chapter 4) and their value and path checks.

Example: ``cfg = cli.load_config(aspect_keypoints, ["data=out/lm", "voting.min_confidence=0.9"])``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

from synthgen.dataset.bop_io import split_root
from synthgen.labels.keypoints import KEYPOINT_ORDERS
from synthgen.labels.prepare import dataset_labels_dir
from synthgen.pose.voting import CONFIDENCE_RULES
from synthgen.schema_help import documented

from ..common import split_shards
from ..config import AugmentSection as BaseAugment
from ..config import PnPSection, SplitEvalSection, TrainerConfig, choice_errors
from ..registry import TrainerUsageError

__all__ = ["AspectKeypointsConfig", "BackboneConfig", "DecoderConfig", "LossConfig", "VotingConfig", "PnPConfig",
           "AugmentSection", "EvalConfig", "CONFIG", "check_config", "PATHS", "check_paths"]


@dataclass
class BackboneConfig:
    width_mult: float = documented(1.0, "MobileNetV2 width multiplier")
    weights: str = documented("", "torchvision mobilenet_v2 state-dict file (never downloaded); empty: random init")
    output_stride: int = documented(8, "8 (thesis: dilated after H/8), 16 or 32")


@dataclass
class DecoderConfig:
    channels: List[int] = documented([128, 64, 32, 32], "channels of the decoder blocks at stride 8, 4, 2, 1 (the last "
                                                        "unused with head_stride=2)")
    aspect_hidden: int = documented(256, "hidden units of the aspect stream")
    head_stride: int = documented(1, "1: segmentation and vector field predicted at full resolution (thesis); 2: on the "
                                     "stride-2 block, upsampled bilinearly (no full-resolution block: about half the step)")


@dataclass
class LossConfig:
    segmentation: str = documented("bce", "bce (1 channel) or ce (2-class softmax)")
    vector_weight: float = 1.0
    seg_weight: float = 1.0
    cls_weight: float = 1.0
    conf_weight: float = 1.0
    smooth_l1_beta: float = 1.0
    conf_target: str = documented("onehot", "onehot, or view: graded by angle to each aspect's canonical view")
    conf_sigma_deg: float = documented(20.0, "angular width of conf_target=view")
    occluder_as_background: bool = documented(True, "pixels under an augmentation occluder are not object pixels")
    symmetric: bool = documented(True, "vector loss: min over the object's discrete symmetries (models_info)")
    seg_context: int = documented(
        0, "also train the segmentation head on the whole image letterboxed to this side in px, as the detection "
           "pass (detect.size) sees it (0: crops only)")
    seg_context_window: int = documented(
        0, "seg_context: a random window of this side out of that letterbox instead of all of it (0: all of it)")
    seg_context_samples: int = documented(0, "seg_context: whole images per batch (0: one per crop)")


@dataclass
class VotingConfig:
    n_hypotheses: int = 128
    inlier_cos: float = 0.99
    min_confidence: float = documented(0.95, "keypoints with C(p) below this are dropped (thesis 0.95)")
    confidence_rule: str = documented(
        "distinct", "C(p) = d1/(d1+d2) with d2 from pixels p1 does not explain (distinct) or from exclusive votes "
                    "pooled within merge_px (thesis; keeps no keypoint under a few degrees of noise)")
    max_pixels: int = documented(0, "vote with at most this many mask pixels (0: all)")
    merge_px: float = documented(2.0, "confidence_rule=thesis: hypotheses this close (px) are one point")
    weighted: bool = documented(False, "weight votes by the segmentation probability")
    mask_threshold: float = 0.5
    aspect_candidates: int = documented(1, "solve PnP with the keypoints of this many likeliest aspects and keep the "
                                           "pose with the most RANSAC inliers (1: the likeliest only, as the thesis)")


@dataclass
class PnPConfig(PnPSection):
    """:class:`trainers.config.PnPSection` plus what ch. 4 does when too few keypoints are confident."""

    fallback_top: bool = documented(True, "too few confident keypoints: use the most confident ones")
    coarse_fallback: bool = documented(True, "no PnP possible: write a coarse pose with score 0")


@dataclass
class AugmentSection(BaseAugment):
    """Thesis §4.5.2 defaults: random-colour occluders ("a random geometric-shape ... with random color")."""

    occlusion_patch_prob: float = 0.0


@dataclass
class EvalConfig(SplitEvalSection):
    """:class:`trainers.config.SplitEvalSection` plus the batch and ADD(-S)'s points."""

    batch_size: int = documented(1, "images per forward pass when evaluating (1: per-image latency)")
    model_points: int = documented(1000, "model points for ADD(-S)")


@dataclass
class AspectKeypointsConfig(TrainerConfig):
    """Train (default) or `eval` the aspect-keypoint pose network of thesis ch. 4: `[eval] data=DIR [checkpoint=PATH] key=value ...`."""

    aspect: bool = documented(True, "false: no aspect head, fixed fps8 keypoints (Table 4.4 ablation)")
    keypoint_order: str = documented(
        "stored", "aspect=true: stored (each aspect's keypoints as its labels list them), matched (reordered so that "
        "each vector-field channel is near the same 3D point in every aspect) or silhouette (the centre and the six "
        "silhouette-ray points only, no SIFT points)")
    epochs: int = 100
    batch_size: int = 8
    batch_double_at: List[int] = documented([40, 80], "epochs at which the batch size doubles")
    lr: float = 1e-3
    lr_schedule: str = documented("constant", "constant, or cosine: lr decays to lr_end_factor x lr at the last epoch")
    lr_end_factor: float = documented(0.05, "lr_schedule=cosine: the last epoch's lr relative to lr")
    weight_decay: float = 0.0
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    voting: VotingConfig = field(default_factory=VotingConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    augment: AugmentSection = field(default_factory=AugmentSection)
    eval: EvalConfig = field(default_factory=EvalConfig)


CONFIG = AspectKeypointsConfig


def check_config(cfg) -> list[str]:
    """Mistakes in aspect_keypoints' own keys (values only), one line each. Example: ``check_config(cfg)  # []``."""
    checks = [
        (0.0 < cfg.voting.inlier_cos < 1.0, f"voting.inlier_cos must be in (0, 1), got {cfg.voting.inlier_cos}"),
        (0.0 <= cfg.voting.min_confidence <= 1.0,
         f"voting.min_confidence must be in [0, 1], got {cfg.voting.min_confidence}"),
        (cfg.voting.aspect_candidates >= 1, f"voting.aspect_candidates must be >= 1, got {cfg.voting.aspect_candidates}"),
        (cfg.eval.batch_size >= 1, f"eval.batch_size must be >= 1, got {cfg.eval.batch_size}"),
        (cfg.epochs >= 0 and cfg.batch_size >= 1 and cfg.lr > 0, "epochs must be >= 0, batch_size >= 1, lr > 0"),
        (cfg.image_size >= 8, f"image_size must be >= 8, got {cfg.image_size}"),
        (len(cfg.decoder.channels) == 4 and min(cfg.decoder.channels) >= 1,
         f"decoder.channels needs 4 positive values (stride 8, 4, 2, 1), got {list(cfg.decoder.channels)}"),
        (min(cfg.loss.seg_context, cfg.loss.seg_context_window, cfg.loss.seg_context_samples) >= 0,
         "loss.seg_context, loss.seg_context_window and loss.seg_context_samples must be >= 0"),
        (0.0 < cfg.lr_end_factor <= 1.0, f"lr_end_factor must be in (0, 1], got {cfg.lr_end_factor}"),
    ]
    return choice_errors(cfg, {"loss.segmentation": ("bce", "ce"), "loss.conf_target": ("onehot", "view"),
                               "lr_schedule": ("constant", "cosine"), "keypoint_order": KEYPOINT_ORDERS,
                               "voting.confidence_rule": CONFIDENCE_RULES, "backbone.output_stride": (8, 16, 32),
                               "decoder.head_stride": (1, 2)}
                         ) + [msg for ok, msg in checks if not ok]


PATHS = {"backbone.weights": "file"}


def check_paths(cfg) -> None:
    """The files a run reads besides :data:`PATHS`: the eval split, or the shards and labels."""
    def need(ok, msg):
        if not ok:
            raise TrainerUsageError(msg)

    if cfg.mode == "eval":
        if cfg.eval.split:
            root, split = split_root(cfg.data, cfg.eval.split)
            need((root / split).is_dir(), f"no split folder '{cfg.eval.split}' in {cfg.data}")
        return
    if cfg.holdout > 0:
        try:
            split_shards(cfg.data, int(cfg.holdout))
        except (ValueError, FileNotFoundError) as exc:
            raise TrainerUsageError(f"{exc} (or holdout=0 to train on every shard without a final evaluation)") from None
    labels = dataset_labels_dir(split_root(cfg.data)[0])
    need(labels.is_dir(), f"{labels} missing: render with labels.enabled=true")
