"""Hard samples for a keypoint regressor (thesis §5.3.2): occluders where the keypoints are or where the loss is most
sensitive to the input, keypoints left out of the loss, and pose groups whose members' estimates disagree.

Images are ImageNet-normalised (B, 3, H, W) tensors with keypoints in crop pixels (B, N, 2); an estimate record has
``R_est``, ``t_est``, ``R_gt``, ``t_gt`` (:func:`trainers.evaluation.dataset_estimates`).

Example: ``images, weight = hard_samples(forward, images, kp_px, target, ["mask", "saliency", "plain"], cfg.hard)``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from synthgen.pose.metrics import re as rot_error, te as trans_error

from .data import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["hard_samples", "mask_keypoint_patches", "random_keypoint_weights", "saliency_occlude",
           "group_disagreement", "select_inconsistent_groups"]


def _fill_colour(n: int, generator: torch.Generator | None, device, dtype) -> torch.Tensor:
    """``n`` random RGB colours, ImageNet-normalised: (n, 3, 1, 1)."""
    c = torch.rand(n, 3, generator=generator)
    c = (c - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    return c.to(device=device, dtype=dtype).view(n, 3, 1, 1)


def _kp_box_size(kp_px: torch.Tensor) -> torch.Tensor:
    """(B, 2) width / height of each sample's keypoint 2D bounding box."""
    return (kp_px.max(dim=1).values - kp_px.min(dim=1).values).clamp_min(1.0)


def _paint_rect(img: torch.Tensor, cx: float, cy: float, w: float, h: float, colour: torch.Tensor):
    """Fill the rectangle centred at ``(cx, cy)`` (pixels) of size ``w x h`` in ``img`` (3, H, W); returns the box."""
    H, W = img.shape[-2:]
    x0 = int(max(0, math.floor(cx - w / 2 + 0.5)))
    x1 = int(min(W, math.floor(cx + w / 2 + 0.5)))
    y0 = int(max(0, math.floor(cy - h / 2 + 0.5)))
    y1 = int(min(H, math.floor(cy + h / 2 + 0.5)))
    if x1 > x0 and y1 > y0:
        img[:, y0:y1, x0:x1] = colour.view(3, 1, 1)
    return (x0, y0, x1, y1)


def mask_keypoint_patches(images: torch.Tensor, kp_px: torch.Tensor, n_keypoints: int = 3,
                          size_frac: float = 0.15, generator: torch.Generator | None = None):
    """Cover ``n_keypoints`` random keypoints (inside the image when possible) of every sample with a square.

    Example: ``img, kps = mask_keypoint_patches(batch_images, batch_kp_px, 3, 0.15, torch.Generator().manual_seed(0))``.
    """
    out = images.clone()
    B, _, H, W = images.shape
    kp = kp_px.detach().float().cpu()
    sizes = _kp_box_size(kp).max(dim=1).values * float(size_frac)
    colours = _fill_colour(B * max(1, n_keypoints), generator, images.device, images.dtype)
    chosen = []
    for b in range(B):
        inside = ((kp[b, :, 0] >= 0) & (kp[b, :, 0] <= W - 1) & (kp[b, :, 1] >= 0) & (kp[b, :, 1] <= H - 1))
        pool = torch.nonzero(inside).flatten()
        if len(pool) == 0:
            pool = torch.arange(kp.shape[1])
        pick = pool[torch.randperm(len(pool), generator=generator)[: int(n_keypoints)]]
        side = max(2.0, float(sizes[b]))
        for j, k in enumerate(pick.tolist()):
            colour = colours[b * max(1, n_keypoints) + j]
            _paint_rect(out[b], float(kp[b, k, 0]), float(kp[b, k, 1]), side, side, colour)
        chosen.append(pick.tolist())
    return out, chosen


def random_keypoint_weights(batch: int, n: int, n_masked: int,
                            generator: torch.Generator | None = None) -> torch.Tensor:
    """(batch, n) loss weights: 1, with 0 at ``n_masked`` random keypoints per sample (``mask_mode=loss``).

    Example: ``w = random_keypoint_weights(4, 19, 3); (w == 0).sum(1)  # [3, 3, 3, 3]``.
    """
    w = torch.ones(batch, n)
    for b in range(batch):
        w[b, torch.randperm(n, generator=generator)[: min(int(n_masked), n - 1)]] = 0.0
    return w


def saliency_occlude(forward: Callable[[torch.Tensor], torch.Tensor], images: torch.Tensor, target: torch.Tensor,
                     kp_px: torch.Tensor, n_keypoints: int = 4, size_frac: float = 0.3, blur_px: int = 5,
                     l1_weight: float = 1.0, l2_weight: float = 1.0, generator: torch.Generator | None = None):
    """Occlude each image where the loss is most sensitive to the input (saliency-guided hard samples).

    Example: ``img, centres, boxes = saliency_occlude(lambda x: net(x, slots), images, target, kp_px)``.
    """
    B, _, H, W = images.shape
    x = images.detach().clone().requires_grad_(True)
    N = target.shape[1]
    weight = torch.ones(B, N, device=images.device)
    if n_keypoints and n_keypoints < N:
        weight = torch.zeros(B, N, device=images.device)
        for b in range(B):
            weight[b, torch.randperm(N, generator=generator)[: int(n_keypoints)].to(images.device)] = 1.0
    with torch.enable_grad():
        pred = forward(x)
        d = pred - target.detach()
        per = (l1_weight * d.abs() + l2_weight * d * d).sum(-1)  # (B, N)
        loss = (per * weight).sum()
        (grad,) = torch.autograd.grad(loss, x)
    sal = grad.abs().sum(1, keepdim=True)
    k = max(1, int(blur_px))
    if k > 1:
        k += 1 - k % 2  # odd kernel keeps the map centred
        sal = F.avg_pool2d(sal, k, stride=1, padding=k // 2, count_include_pad=False)
    flat = sal.view(B, -1).argmax(dim=1).cpu()
    centres = torch.stack([flat % W, flat // W], dim=1).float()
    sizes = _kp_box_size(kp_px.detach().float().cpu()) * float(size_frac)
    colours = _fill_colour(B, generator, images.device, images.dtype)
    out = images.detach().clone()
    boxes = []
    for b in range(B):
        boxes.append(_paint_rect(out[b], float(centres[b, 0]), float(centres[b, 1]), max(1.0, float(sizes[b, 0])),
                                 max(1.0, float(sizes[b, 1])), colours[b]))
    return out, centres, boxes


def hard_samples(forward: Callable, images: torch.Tensor, kp_px: torch.Tensor, target: torch.Tensor, roles, hard,
                 l1_weight: float = 1.0, l2_weight: float = 1.0, generator: torch.Generator | None = None):
    """The hard samples of a batch whose positions have ``roles``: ``mask`` ones get ``hard.mask_keypoints`` keypoints
    covered (``hard.mask_mode=patch``) or left out of the loss (``loss``), ``saliency`` ones an occluder where the
    loss of ``forward(images, positions)`` is most sensitive (:func:`saliency_occlude`); the others stay as they are.
    Returns ``(images, per-keypoint loss weights (B, N))``.

    Example: ``images, weight = hard_samples(lambda x, p: net(x, slots[p]), images, kp_px, target, roles, cfg.hard)``.
    """
    weight = torch.ones(target.shape[:2], device=images.device)
    sel_mask = [i for i, r in enumerate(roles) if r == "mask"]
    sel_sal = [i for i, r in enumerate(roles) if r == "saliency"]
    if sel_mask or sel_sal:
        images = images.clone()
    if sel_mask:
        if str(hard.mask_mode) == "loss":
            weight[sel_mask] = random_keypoint_weights(len(sel_mask), target.shape[1], int(hard.mask_keypoints),
                                                       generator).to(images.device)
        elif str(hard.mask_mode) == "patch":
            images[sel_mask], _ = mask_keypoint_patches(images[sel_mask], kp_px[sel_mask], int(hard.mask_keypoints),
                                                        float(hard.mask_size_frac), generator)
        else:
            raise ValueError(f"hard.mask_mode must be 'patch' or 'loss', got {hard.mask_mode!r}")
    if sel_sal:
        images[sel_sal], _, _ = saliency_occlude(
            lambda x: forward(x, sel_sal), images[sel_sal], target[sel_sal], kp_px[sel_sal],
            int(hard.saliency_keypoints), float(hard.saliency_size_frac), int(hard.saliency_blur_px),
            float(l1_weight), float(l2_weight), generator)
    return images, weight


def _relative_into_reference(R_est, t_est, R_gt, t_gt, R_ref, t_ref):
    """Move an estimate of a member into the reference member's frame via the GT relation:
    ``T_est @ inv(T_gt) @ T_ref`` (equals ``T_ref`` when the estimate is exact).
    """
    R_est, R_gt, R_ref = (np.asarray(m, float).reshape(3, 3) for m in (R_est, R_gt, R_ref))
    t_est, t_gt, t_ref = (np.asarray(v, float).reshape(3) for v in (t_est, t_gt, t_ref))
    M = R_est @ R_gt.T
    return M @ R_ref, M @ (t_ref - t_gt) + t_est


def group_disagreement(members, reduce: str = "mean", criterion: str = "consistency") -> tuple[float, float]:
    """``(rotation deg, translation mm)`` disagreement of one pose group's estimates.

    Example: ``group_disagreement([{"R_est": R, "t_est": t, "R_gt": R, "t_gt": t}] * 3)  # (0.0, 0.0)``.
    """
    if reduce not in ("mean", "max"):
        raise ValueError(f"reduce must be 'mean' or 'max', got {reduce!r}")
    if any(m.get("R_est") is None or m.get("t_est") is None for m in members):
        return math.inf, math.inf
    red = np.mean if reduce == "mean" else np.max
    if criterion == "error":
        rs = [rot_error(m["R_est"], m["R_gt"]) for m in members]
        ts = [trans_error(m["t_est"], m["t_gt"]) for m in members]
        return float(red(rs)), float(red(ts))
    if criterion != "consistency":
        raise ValueError(f"criterion must be 'consistency' or 'error', got {criterion!r}")
    if len(members) < 2:
        return 0.0, 0.0
    ref = members[0]
    poses = [_relative_into_reference(m["R_est"], m["t_est"], m["R_gt"], m["t_gt"], ref["R_gt"], ref["t_gt"])
             for m in members]
    rs, ts = [], []
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            rs.append(rot_error(poses[i][0], poses[j][0]))
            ts.append(trans_error(poses[i][1], poses[j][1]))
    return float(red(rs)), float(red(ts))


def select_inconsistent_groups(groups: dict, max_re_deg: float = 4.0, max_te_mm: float = 40.0,
                               reduce: str = "mean", criterion: str = "consistency"):
    """Pose groups whose disagreement exceeds ``max_re_deg`` degrees or ``max_te_mm`` mm (strictly).

    Example: ``selected, d = select_inconsistent_groups({0: members0, 1: members1})  # ([1], {...})``.
    """
    dis = {g: group_disagreement(m, reduce, criterion) for g, m in groups.items()}
    return sorted(g for g, (r, t) in dis.items() if r > max_re_deg or t > max_te_mm), dis
