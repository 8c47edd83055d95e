"""Network parts every trainer shares: the segmentation head and its loss, object indices, parameter counts.

The backbone is :class:`trainers.mobilenetv2.MobileNetV2`. A segmentation head here is the one that finds the
object crop at test time (:mod:`trainers.inference`): one logit channel for BCE, or two for 2-class CE.

Example:
    >>> head = seg_head(128, 32)
    >>> head(torch.zeros(1, 128, 8, 8)).shape
    torch.Size([1, 1, 8, 8])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["seg_head", "segmentation_loss", "seg_probability", "count_parameters", "object_index_lookup"]


def seg_head(in_ch: int, ch: int) -> nn.Sequential:
    """A light segmentation decoder: 1x1 conv to ``ch``, BN-ReLU, 3x3 conv, BN-ReLU, 1x1 conv to one logit."""
    return nn.Sequential(nn.Conv2d(in_ch, ch, 1, bias=False), nn.BatchNorm2d(ch), nn.ReLU(inplace=True),
                         nn.Conv2d(ch, ch, 3, padding=1, bias=False), nn.BatchNorm2d(ch), nn.ReLU(inplace=True),
                         nn.Conv2d(ch, 1, 1))


def segmentation_loss(logits: torch.Tensor, mask: torch.Tensor, kind: str = "bce") -> torch.Tensor:
    """Mean per-pixel segmentation loss: BCE on a (B, 1, H, W) logit or 2-class CE on (B, 2, H, W).

    Example: ``segmentation_loss(out["seg"], batch["mask"], "bce")``.
    """
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits[:, 0], mask.to(logits.dtype))
    if kind == "ce":
        return F.cross_entropy(logits, (mask > 0.5).long())
    raise ValueError(f"segmentation loss must be bce or ce, got {kind!r}")


def seg_probability(logits: torch.Tensor) -> torch.Tensor:
    """Object probability (B, H, W) of segmentation logits (B, 1, H, W) (sigmoid) or (B, 2, H, W) (softmax).

    Example: ``prob = seg_probability(out["seg"])  # > 0.5 is the object``.
    """
    return torch.sigmoid(logits[:, 0]) if logits.shape[1] == 1 else torch.softmax(logits, 1)[:, 1]


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters. Example: ``count_parameters(DirectPoseNet())  # 2378151``."""
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


def object_index_lookup(obj_ids) -> torch.Tensor:
    """A table ``lut[obj_id]`` = the object's index in ``obj_ids`` (-1 for ids not in it).

    Example: ``object_index_lookup([1, 5])[torch.tensor([5, 1])]  # tensor([1, 0])``.
    """
    lut = torch.full((max(obj_ids) + 1,), -1, dtype=torch.long)
    for i, o in enumerate(obj_ids):
        lut[o] = i
    return lut
