"""Direct 6-DoF pose regression from the whole image or an object crop (thesis chapter 3).

Network, loss J, targets and decoding; the method is described in docs/trainers.md. Usage::

    python -m synthgen.trainers.direct_pose data=out/linemod out=runs/direct epochs=170
    python -m synthgen.trainers.direct_pose eval data=out/linemod checkpoint=runs/direct/checkpoints/last.pt
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from omegaconf import OmegaConf
from torch import nn
from torch.nn import functional as F

from . import cli
from .common import heldout_split
from .config import loader_workers
from .configs.direct_pose import CONFIG, REGULARIZERS, ROTATIONS, DirectPoseConfig, check_config
from .data import AugmentConfig, config_shards, head_objects, make_loader
from .evaluation import evaluate_crops, frames_of, validation_numbers, with_silhouettes
from .geometry import PoseCoding, matrix_to_quaternion, project_points_torch, quaternion_to_matrix
from .inference import crops_note
from .loop import EpochBatches, MethodBase, augment_epoch, train_method
from .nets import count_parameters, seg_head, segmentation_loss
from .registry import TrainerUsageError, restore

__all__ = [
    "CONFIG", "check_config", "REGULARIZERS", "ROTATIONS", "DirectPoseConfig", "DirectPoseNet", "quaternion_regularizer",
    "direct_pose_loss", "symmetric_targets", "build_model",
    "PointPool", "train_step", "make_estimator", "train", "network", "run_eval", "main"
]

METHOD = "direct_pose"


def quaternion_regularizer(q: torch.Tensor, kind: str = "exponential") -> torch.Tensor:
    """Unit-hypersphere regulariser of raw quaternion predictions (thesis Eq. 3.5/3.6), per sample (...,).

    Example:
        >>> quaternion_regularizer(torch.tensor([1.0, 1.0, 0.0, 0.0]), "exponential")   # x = 1 → e
        tensor(2.7183)
    """
    x = (q * q).sum(-1) - 1.0
    if kind == "none":
        return x * 0.0  # zero, but still part of the graph (zero gradient)
    if kind == "quadratic":
        return x * x
    if kind == "exponential":
        return torch.exp(x * x)
    raise ValueError(f"quaternion_regularizer: kind must be one of {REGULARIZERS}, got {kind!r}")


class _DenseLayer(nn.Module):
    """DenseNet-BC layer: BN-ReLU-1x1 conv (bottleneck) then BN-ReLU-3x3 conv; returns the new features."""

    def __init__(self, in_ch: int, growth: int, bottleneck: int):
        super().__init__()
        mid = bottleneck * growth
        self.norm1 = nn.BatchNorm2d(in_ch)
        self.conv1 = nn.Conv2d(in_ch, mid, 1, bias=False)
        self.norm2 = nn.BatchNorm2d(mid)
        self.conv2 = nn.Conv2d(mid, growth, 3, padding=1, bias=False)

    def forward(self, x):
        x = self.conv1(F.relu(self.norm1(x)))
        return self.conv2(F.relu(self.norm2(x)))


class _DenseBlock(nn.Module):
    """``layers`` densely connected layers (each sees the concatenation of the input and all earlier
    outputs), then 2x2 stride-2 average pooling and BatchNorm (the thesis' block, Fig. 3.2).
    """

    def __init__(self, in_ch: int, layers: int, growth: int, bottleneck: int):
        super().__init__()
        self.layers = nn.ModuleList(_DenseLayer(in_ch + i * growth, growth, bottleneck) for i in range(layers))
        self.out_channels = in_ch + layers * growth
        self.pool = nn.AvgPool2d(2, stride=2, ceil_mode=True)
        self.norm = nn.BatchNorm2d(self.out_channels)

    def forward(self, x):
        feats = [x]
        for layer in self.layers:
            feats.append(layer(torch.cat(feats, 1)))
        return self.norm(self.pool(torch.cat(feats, 1)))


class DirectPoseNet(nn.Module):
    """The thesis' direct pose regressor (§3.2, Fig. 3.2); output (B, 7) = ``t / t_scale`` (3) + raw ``q`` (4).

    Example:
        >>> net = DirectPoseNet(num_objects=3)
        >>> net(torch.zeros(4, 3, 128, 128), obj_index=torch.tensor([0, 2, 1, 0])).shape
        torch.Size([4, 7])
    """

    def __init__(self, stem=(32, 64, 128), blocks: int = 3, layers: int = 3, growth: int = 32, bottleneck: int = 4,
                 fc: int = 1024, dropout: float = 0.2, num_objects: int = 1, seg_channels: int = 0):
        super().__init__()
        stem = [int(c) for c in stem]
        if len(stem) != 3:
            raise ValueError(f"DirectPoseNet: stem needs 3 channel counts (three 5x5 convs), got {stem}")
        mods, c = [], 3
        for s in stem:
            mods += [nn.Conv2d(c, s, 5, stride=2, padding=2, bias=False), nn.BatchNorm2d(s), nn.ReLU(inplace=True)]
            c = s
        self.stem = nn.Sequential(*mods)
        dense = []
        for _ in range(int(blocks)):
            block = _DenseBlock(c, int(layers), int(growth), int(bottleneck))
            dense.append(block)
            c = block.out_channels
        self.blocks = nn.Sequential(*dense)
        self.feature_channels = c
        self.num_objects = max(1, int(num_objects))
        self.fc = nn.Sequential(
            nn.Linear(c, fc), nn.ReLU(inplace=True), nn.Dropout(float(dropout)),
            nn.Linear(fc, fc), nn.ReLU(inplace=True), nn.Dropout(float(dropout)),
        )
        self.head = nn.Linear(fc, 7 * self.num_objects)
        self.seg_head = seg_head(stem[-1], int(seg_channels)) if int(seg_channels) > 0 else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)

    def init_output_bias(self, t_mean, q_mean=(1.0, 0.0, 0.0, 0.0), q_scale: float = 0.0) -> None:
        """Start every object's translation output at ``t_mean`` (normalised, (3,) or (num_objects, 3)) and q at
        ``q_scale * q_mean``. Example: ``net.init_output_bias(mean_t_mm / 1000)``.
        """
        with torch.no_grad():
            b = self.head.bias.view(self.num_objects, 7)
            b[:, :3] = torch.as_tensor(np.asarray(t_mean, np.float32)).reshape(-1, 3).expand(self.num_objects, 3)
            b[:, 3:] = q_scale * torch.as_tensor(q_mean, dtype=torch.float32)

    def _seg_logits(self, feats: torch.Tensor, hw) -> torch.Tensor:
        if self.seg_head is None:
            raise ValueError("DirectPoseNet: built without a segmentation head (seg_channels=0)")
        return F.interpolate(self.seg_head(feats), size=tuple(hw), mode="bilinear", align_corners=False)

    def segment(self, x: torch.Tensor) -> torch.Tensor:
        """Segmentation logits (B, 1, H, W) of images (B, 3, H, W) of any size (stem and seg head only).

        Example: ``prob = torch.sigmoid(DirectPoseNet(seg_channels=16).eval().segment(torch.zeros(1, 3, 320, 320)))``.
        """
        return self._seg_logits(self.stem(x), x.shape[-2:])

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor | None = None, seg: bool = False):
        feats = self.stem(x)
        h = F.relu(self.blocks(feats))
        out = self.head(self.fc(torch.flatten(F.adaptive_avg_pool2d(h, 1), 1)))
        if self.num_objects > 1:
            out = out.view(len(out), self.num_objects, 7)
            if obj_index is None:
                raise ValueError("DirectPoseNet: num_objects > 1 needs obj_index")
            out = out[torch.arange(len(out), device=out.device), obj_index.to(out.device).long()]
        return (out, self._seg_logits(feats, x.shape[-2:])) if seg else out


def direct_pose_loss(t_pred, q_pred, t_gt, q_gt, R_gt, K, points, *, t_scale: float = 1000.0,
                     pixel_scale: float = 128.0, alpha: float = 3.0, beta: float = 10.0, gamma: float = 20.0,
                     lam: float = 8.0, regularizer: str = "exponential", min_depth_mm: float = 10.0,
                     coding: PoseCoding | None = None, zoom: torch.Tensor | None = None,
                     size: int = 0) -> dict:
    """The thesis loss J (Eq. 3.7) and its terms, each a scalar averaged over the batch.

    Example: ``terms = direct_pose_loss(out[:, :3], out[:, 3:], t, q, R, K, pts); terms["loss"].backward()``.
    """
    if q_gt.dim() == 2:  # one GT pose per sample
        t_gt, q_gt, R_gt = t_gt[:, None], q_gt[:, None], R_gt[:, None]
    B, S = q_gt.shape[:2]
    coding = coding if coding is not None else PoseCoding(t_scale=t_scale)
    t_tg, q_tg = coding.targets(t_gt, q_gt, K, zoom, size)
    L_t = torch.linalg.norm(t_pred[:, None] - t_tg, dim=-1)  # (B, S)
    L_r = torch.minimum(torch.linalg.norm(q_pred[:, None] - q_tg, dim=-1),
                        torch.linalg.norm(q_pred[:, None] + q_tg, dim=-1))
    n = points.shape[1]
    uv_gt = project_points_torch(points.repeat_interleave(S, 0), K.repeat_interleave(S, 0), R_gt.reshape(B * S, 3, 3),
                                 t_gt.reshape(B * S, 3), min_depth_mm).view(B, S, n, 2)
    q_est, t_est = coding.decode(torch.cat([t_pred, q_pred], 1), K, zoom, size)
    uv_est = project_points_torch(points, K, quaternion_to_matrix(q_est), t_est, min_depth_mm)
    L_p = torch.linalg.norm(uv_est[:, None] - uv_gt, dim=-1).mean(-1) / pixel_scale  # (B, S)
    best = (alpha * L_t + beta * L_r + gamma * L_p).argmin(1, keepdim=True)
    L_t, L_r, L_p = (x.gather(1, best).mean() for x in (L_t, L_r, L_p))
    L_q = quaternion_regularizer(q_pred, regularizer).mean()
    J = alpha * L_t + beta * L_r + gamma * L_p + lam * L_q
    return {"loss": J, "t": L_t, "r": L_r, "p": L_p, "q": L_q}


def symmetric_targets(R: torch.Tensor, t: torch.Tensor, symmetries: torch.Tensor) -> dict:
    """The GT pose composed with each discrete symmetry: ``{"R": (B, S, 3, 3), "t": (B, S, 3), "q": (B, S, 4)}``.

    Example: ``tg = symmetric_targets(batch["R"], batch["t"], sym[obj_index]); direct_pose_loss(..., tg["t"], tg["q"], tg["R"], K, pts)``.
    """
    R_s = R[:, None].to(symmetries.dtype) @ symmetries[..., :3, :3]
    t_s = (R[:, None].to(symmetries.dtype) @ symmetries[..., :3, 3:4])[..., 0] + t[:, None].to(symmetries.dtype)
    q = torch.from_numpy(matrix_to_quaternion(R_s.detach().cpu().numpy())).to(R_s)
    return {"R": R_s, "t": t_s, "q": q}


class PointPool:
    """Per-object model points (mm) from which the reprojection loss draws ``n`` random points per sample.

    Example: ``pool = PointPool(ds, [1, 5], 1000); pts = pool.sample(obj_index, 4, gen)  # (B, 4, 3)``.
    """

    def __init__(self, dataset, obj_ids, n: int = 1000):
        self.points = torch.stack([torch.from_numpy(dataset.model_points(o, n)) for o in obj_ids])  # (O, P, 3)

    def to(self, device) -> "PointPool":
        """Move the points to ``device``. Example: ``pool = PointPool(ds, objs).to("cuda")``."""
        self.points = self.points.to(device)
        return self

    def sample(self, obj_index: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, n, 3) points drawn uniformly (with replacement) from each sample's object (index into the list).

        Example: ``pts = pool.sample(torch.tensor([0, 0, 1]), 4)``.
        """
        P = self.points.shape[1]
        idx = torch.randint(P, (len(obj_index), n), generator=generator).to(self.points.device)
        return self.points[obj_index.to(self.points.device).long()[:, None], idx]


def _targets(batch: dict, lut: dict, device) -> dict:
    """Move a BopShards batch to ``device`` and add the GT quaternion, object index and crop zoom (``A[0, 0]``)."""
    R = batch["R"]
    q = torch.from_numpy(matrix_to_quaternion(R.numpy()).astype(np.float32))
    obj_index = torch.tensor([lut[int(o)] for o in batch["obj_id"]], dtype=torch.int64)
    nb = device.type == "cuda"
    moved = {k: batch[k].to(device, non_blocking=nb) for k in ("image", "K", "R", "t", "mask")}
    return {**moved, "q": q.to(device, non_blocking=nb), "obj_index": obj_index.to(device),
            "zoom": batch["A"][:, 0, 0].to(device, non_blocking=nb)}


def _loss_kwargs(cfg, image_size: int) -> dict:
    L = cfg.loss
    return dict(t_scale=float(cfg.model.t_scale), pixel_scale=float(L.pixel_scale or image_size), alpha=float(L.alpha),
                beta=float(L.beta), gamma=float(L.gamma), lam=float(L.lam), regularizer=str(L.regularizer),
                min_depth_mm=float(L.min_depth_mm))


def train_step(model, batch: dict, pool: PointPool, optimizer, cfg, lut: dict, device, generator=None,
               symmetries: torch.Tensor | None = None, coding: PoseCoding | None = None) -> dict:
    """One optimisation step on a BopShards batch; returns the loss terms as floats, plus ``q_norm`` and
    ``q_dev``: the batch mean of ``|q|`` and of ``||q| - 1|`` of the raw predicted quaternions (Fig. 3.11).

    Example: ``terms = train_step(net, next(iter(loader)), pool, opt, cfg, lut, torch.device("cpu"))``.
    """
    model.train()
    tg = _targets(batch, lut, device)
    with_seg = getattr(model, "seg_head", None) is not None
    out = model(tg["image"], tg["obj_index"], seg=with_seg)
    out, seg_logits = out if with_seg else (out, None)
    pts = pool.sample(tg["obj_index"], int(cfg.loss.n_points), generator)
    t_gt, q_gt, R_gt = tg["t"], tg["q"], tg["R"]
    if symmetries is not None and symmetries.shape[1] > 1 and bool(cfg.loss.symmetric):
        sym = symmetric_targets(R_gt, t_gt, symmetries.to(device)[tg["obj_index"]])
        t_gt, q_gt, R_gt = sym["t"], sym["q"], sym["R"]
    size = int(tg["image"].shape[-1])
    terms = direct_pose_loss(out[:, :3], out[:, 3:], t_gt, q_gt, R_gt, tg["K"], pts, **_loss_kwargs(cfg, size),
                             coding=coding, zoom=tg["zoom"], size=size)
    if with_seg:
        terms["seg"] = segmentation_loss(seg_logits, tg["mask"], "bce")
        if "context_image" in batch:
            context_logits = model.segment(batch["context_image"].to(device))
            terms["seg"] = terms["seg"] + segmentation_loss(context_logits, batch["context_mask"].to(device), "bce")
        terms["loss"] = terms["loss"] + float(cfg.loss.seg_weight) * terms["seg"]
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    if cfg.optim.grad_clip and cfg.optim.grad_clip > 0:
        nn.utils.clip_grad_norm_(model.parameters(), float(cfg.optim.grad_clip))
    optimizer.step()
    norms = out[:, 3:].detach().norm(dim=1)
    terms.update(q_norm=norms.mean(), q_dev=(norms - 1.0).abs().mean())
    return {k: float(v.detach()) for k, v in terms.items()}


def make_estimator(model: DirectPoseNet, coding: PoseCoding, lut: dict, device):
    """``estimate(batch)`` for :mod:`trainers.evaluation`: the poses decoded from the network in each input's frame.

    Example: ``ests = make_estimator(net, PoseCoding.of_config("bbox"), {1: 0}, "cpu")(batch)  # [{"R", "t"}, ...]``.
    """
    @torch.no_grad()
    def estimate(batch: dict) -> list[dict]:
        model.eval()
        x = batch["image"].to(device)
        obj_index = torch.tensor([lut[int(o)] for o in batch["obj_id"]], dtype=torch.int64, device=device)
        K, zoom = batch["K"].to(device, torch.float32), batch["A"][:, 0, 0].to(device, torch.float32)
        q, t = coding.decode(model(x, obj_index), K, zoom, x.shape[-1])
        R, t = quaternion_to_matrix(q).double().cpu().numpy(), t.double().cpu().numpy()
        return [{"R": R[i], "t": t[i]} for i in range(len(x))]

    return estimate


def _datasets(cfg, image_size: int, crop: str, bbox_pad: float, obj_ids, train: bool):
    """(train dataset or None, held-out dataset, train shards, held-out shards)."""
    common = dict(obj_ids=obj_ids, image_size=image_size, crop=crop, bbox_pad=bbox_pad, keypoint_set=None)
    train_shards, held = heldout_split(cfg.data, max(1, int(cfg.holdout)), cfg.split, cfg.eval.shards,
                                       "train" if train else "eval")
    if train and not train_shards:
        raise ValueError(f"{cfg.data}: no training shards left (eval.shards={list(held)})")
    train_ds = None if not train else config_shards(
        cfg, cfg.data, train_shards, augment=AugmentConfig.from_section(cfg.augment, image_size),
        context_size=int(cfg.loss.seg_context) if crop == "bbox" else 0, **common)
    return train_ds, config_shards(cfg, cfg.data, held, **common), list(train_shards), list(held)


def build_model(model_cfg: dict, num_objects: int, seg_head: bool = False) -> DirectPoseNet:
    """A DirectPoseNet from a ``model`` config section (dict or DictConfig); ``seg_head`` adds the segmentation
    head (``model.seg_channels`` wide).

    Example: ``net = build_model({"growth": 32}, num_objects=1)``.
    """
    m = dict(OmegaConf.to_container(model_cfg, resolve=True) if OmegaConf.is_config(model_cfg) else model_cfg)
    n = num_objects if m.get("per_object_head", True) else 1
    kw = {k: m[k] for k in ("stem", "blocks", "layers", "growth", "bottleneck", "fc", "dropout") if k in m}
    return DirectPoseNet(num_objects=n, seg_channels=int(m.get("seg_channels", 32)) if seg_head else 0, **kw)


def _segmenter(model: DirectPoseNet, device):
    """``segment(x, obj_id)`` for :func:`trainers.inference.infer_images`: the seg head's probability (s, s)."""
    model.eval()

    @torch.no_grad()
    def segment(x: torch.Tensor, obj_id: int) -> np.ndarray:
        return torch.sigmoid(model.segment(x.to(device)))[0, 0].float().cpu().numpy()

    return segment


def segmenter_from_state(state, device) -> tuple[Callable[[torch.Tensor, int], np.ndarray], int]:
    """``(segment, detect size)`` of a direct_pose checkpoint's state (its segmentation head on any image, for
    every object: the head has one channel), for :func:`trainers.inference.load_detector` (e.g. as curriculum's
    ``detector=``), which picks the method of the checkpoint.

    Example: ``segment, size = segmenter_from_state(load_checkpoint(path), "cpu")``.
    """
    setup = state["setup"]
    if not setup.get("seg_head", False):
        raise ValueError("this direct_pose checkpoint has no segmentation head (train it with crop=bbox)")
    return _segmenter(restore(state, device), device), default_detect_size(_seg_context(state), int(setup["image_size"]))


def default_detect_size(seg_context: int, image_size: int) -> int:
    """``detect.size=0`` of a direct_pose head: twice ``loss.seg_context`` when the head was also trained on whole
    images letterboxed to that side, else the crop size. On 200 held-out 640x480 LINEMOD-style images of three
    objects (134-302 mm) the boxes fit (IoU > 0.7) for 70-95 % of them at 512 px with ``seg_context=256``, for
    50.5-92.5 % at the images' own 640 px, and for 1.5-23 % at the 96 px crop size, where a 134 mm object is about
    11 px (docs/trainers.md, "Crops at test time").

    Example: ``default_detect_size(256, 96)  # 512``.
    """
    return 2 * int(seg_context) if int(seg_context) > 0 else int(image_size)


def _seg_context(state: dict) -> int:
    """``loss.seg_context`` a checkpoint's head was trained with (its setup's, else its config's; 0 without either)."""
    setup = state.get("setup", {})
    if "seg_context" in setup:
        return int(setup["seg_context"])
    stored = ((state.get("config") or {}).get("loss") or {}).get("seg_context", 0) or 0
    return trained_seg_context(bool(setup.get("seg_head", False)), str(setup.get("crop", "bbox")), int(stored))


def trained_seg_context(seg_head: bool, crop: str, seg_context: int) -> int:
    """The whole-image side a direct_pose head is trained at: ``loss.seg_context`` with a head on bbox crops, else 0.

    Example: ``trained_seg_context(True, "full", 256)  # 0``.
    """
    return int(seg_context) if seg_head and crop == "bbox" else 0


def network(setup: dict) -> DirectPoseNet:
    """The network a direct_pose checkpoint's setup describes. Example: ``net = network(state["setup"])``."""
    return build_model(setup["model"], len(setup["obj_ids"]), bool(setup.get("seg_head", False)))


def _final(cfg, model, held_ds, setup: dict, device, out: Path, run: dict, say=print) -> dict:
    """Estimate on the held-out set with the network of ``setup`` (a checkpoint's), write the BOP results CSV and
    summary.json (``run``'s checkpoint, epoch and shards, then the setup's input and outputs), say the one-line summary.
    """
    coding, lut = PoseCoding.of_setup(setup), {o: i for i, o in enumerate(setup["obj_ids"])}
    extra = {"checkpoint": run["checkpoint"], "epoch": run["epoch"], "params": count_parameters(model),
             "shards": run["shards"], "image_size": int(setup["image_size"]), "crop": str(setup["crop"]),
             "bbox_pad": float(setup["bbox_pad"]), "translation": coding.translation, "rotation": coding.rotation,
             "seg_head": bool(setup.get("seg_head", False)), "seg_context": int(setup.get("seg_context", 0))}
    crops = str(cfg.eval.crops) if extra["crop"] == "bbox" else "full"
    if crops == "detected" and model.seg_head is None:
        raise TrainerUsageError("this direct_pose network has no segmentation head: use eval.crops=gt_oracle")

    def models(recs):
        if crops == "detected":  # the held-out item of each matched GT instance (its source image, for the IoU)
            index = {(r["scene_id"], r["im_id"], r["gt_id"]): i for i, r in enumerate(held_ds.records)}
            recs = [{**r, "index": index[k]} for r in recs if (k := (r["scene_id"], r["im_id"], r["gt_id"])) in index]
        return with_silhouettes(recs, held_ds, cfg.data, iou=bool(cfg.iou))

    summary, *_ = evaluate_crops(
        cfg, METHOD, out, make_estimator(model, coding, lut, device), held_ds,
        [(cfg.data, cfg.split, frames_of(held_ds.records))], crop_size=extra["image_size"], bbox_pad=extra["bbox_pad"],
        obj_ids=sorted(lut), batch_size=int(cfg.batch_size), models=models, crops=crops, extra=extra, device=device,
        segment=_segmenter(model, device) if crops == "detected" else None,
        detect_size=default_detect_size(extra.get("seg_context", 0), extra["image_size"]),
        min_visib_fract=float(cfg.min_visib_fract))
    say(summary["line"])
    return summary


class DirectPoseMethod(MethodBase):
    """The thesis ch. 3 regressor as a :class:`trainers.loop.TrainingMethod`: datasets, network, loss J, Adam.

    Example: ``run_training(DirectPoseMethod(cfg, torch.device("cpu"), Path("runs/dp")), LoopSettings.from_config(cfg, cfg.epochs))``.
    """

    METHOD = METHOD
    log_fields = ("loss", "loss_t", "loss_r", "loss_p", "loss_q", "loss_seg", "q_norm", "q_dev", "val_median_te_mm",
                  "val_median_re_deg", "lr")

    def _geometry(self, state) -> tuple[int, str, float, dict]:
        """(image_size, crop, bbox_pad, model section): the config's, or the checkpoint's on resume."""
        cfg = self.cfg
        current = {"image_size": int(cfg.image_size), "crop": str(cfg.crop), "bbox_pad": float(cfg.bbox_pad),
                   "model": OmegaConf.to_container(cfg.model, resolve=True)}
        saved = {} if state is None else state.get("setup", {})
        for key in ("image_size", "crop", "model"):
            if key in saved and saved[key] != current[key]:
                print(f"note: resuming with the checkpoint's {key} = {saved[key]} (config has {current[key]})",
                      file=sys.stderr)
        merged = {**current, **{k: saved[k] for k in current if k in saved}}
        return int(merged["image_size"]), str(merged["crop"]), float(merged["bbox_pad"]), merged["model"]

    def build(self, state) -> None:
        """Datasets, network (restored from ``state`` when not None), optimiser, schedule, point pool.

        Example: ``method.build(None); method.model``.
        """
        cfg, device = self.cfg, self.device
        image_size, crop, bbox_pad, model_cfg = self._geometry(state)
        self.train_ds, self.held_ds, train_shards, self.held_shards = _datasets(cfg, image_size, crop, bbox_pad,
                                                                                cfg.obj_ids, train=True)
        obj_list = (state["setup"]["obj_ids"] if state is not None else
                    head_objects(cfg.obj_ids, [self.train_ds, self.held_ds]))
        self.lut = {o: i for i, o in enumerate(obj_list)}
        self.t_scale = float(model_cfg["t_scale"])
        if state is not None:
            self.coding, seg = PoseCoding.of_setup(state["setup"]), bool(state["setup"].get("seg_head", False))
        else:
            self.coding = PoseCoding.of_config(crop, str(cfg.rotation), self.t_scale)
            seg = crop == "bbox" and bool(model_cfg.get("seg_head", False))
        self.model = model = build_model(model_cfg, len(obj_list), seg)
        self.n_params = count_parameters(model)
        self.say(f"params: {self.n_params / 1e6:.2f}M ({self.n_params:,}; {len(obj_list)} object(s), head "
                 f"{model.num_objects}x7{', seg head' if seg else ''}); translation {self.coding.translation}, "
                 f"rotation {self.coding.rotation}")
        self.say(f"data: {len(self.train_ds)} training instances (shards {train_shards}), {len(self.held_ds)} held "
                 f"out (shards {self.held_shards}); image {image_size}px crop={crop}; device {device}")
        if state is None:
            model.init_output_bias(self._mean_translations(obj_list))
        model.to(device)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=float(cfg.optim.lr),
                                          weight_decay=float(cfg.optim.weight_decay))
        self.sched = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=int(cfg.optim.lr_step),
                                                     gamma=float(cfg.optim.lr_gamma))
        if state is not None:  # the checkpoint's geometry and network (see _geometry)
            self.resume(state)
        self.pool = PointPool(self.train_ds, obj_list, int(cfg.loss.point_pool)).to(device)
        self.syms = self.train_ds.symmetry_tensor(obj_list).to(device)
        self.train_loader = make_loader(self.train_ds, int(cfg.batch_size), num_workers=loader_workers(cfg),
                                        seed=int(cfg.seed), pin_memory=device.type == "cuda",
                                        drop_last=len(self.train_ds) > int(cfg.batch_size))  # a lone sample breaks BN
        self.setup = {"image_size": image_size, "crop": crop, "bbox_pad": bbox_pad, "model": model_cfg, "seg_head": seg,
                      "seg_context": _seg_context(state) if state is not None else
                      trained_seg_context(seg, crop, int(cfg.loss.seg_context)),
                      "translation": self.coding.translation, "rotation": self.coding.rotation, "obj_ids": obj_list,
                      "t_scale": self.t_scale, "n_params": self.n_params, "holdout": int(cfg.holdout),
                      "train_shards": train_shards, "heldout_shards": self.held_shards}
        self.gen, self.metric_models = torch.Generator(), {}

    def _mean_translations(self, obj_list) -> np.ndarray:
        """(head objects, 3) mean training translation target (``t / t_scale``, or its SITE) of each object (the
        overall mean for a shared head).
        """
        ds = self.train_ds
        records = ds.records
        t_all = torch.from_numpy(np.stack([r["t"] for r in records]))
        K = zoom = None
        if self.coding.translation == "site":
            A = torch.from_numpy(np.stack([ds.crop_transform(i) for i in range(len(records))]))
            K, zoom = A @ torch.from_numpy(np.stack([r["K"] for r in records])), A[:, 0, 0]
        t_all = self.coding.translation_targets(t_all, K, zoom, int(ds.image_size[1])).numpy()
        means = np.tile(t_all.mean(0), (self.model.num_objects, 1))
        if self.model.num_objects > 1:
            ids = np.array([r["obj_id"] for r in records])
            for o, i in self.lut.items():
                if (ids == o).any():
                    means[i] = t_all[ids == o].mean(0)
        return means

    def epoch_batches(self, epoch: int, repeat: int = 0) -> EpochBatches:
        """The shuffled training loader, seeded for ``epoch`` (the same order after a resume); a ``repeat`` pass
        continues the epoch's generators with its own augmentation (:func:`augment_epoch`).

        Example: ``method.epoch_batches(0).steps  # len(train_loader)``.
        """
        seed = int(self.cfg.seed)
        self.train_ds.set_epoch(augment_epoch(epoch, repeat))
        if repeat == 0:
            self.train_loader.generator.manual_seed(seed * 1_000_003 + epoch)
            self.gen.manual_seed(seed * 7_919 + epoch)
        self.lr = self.optimizer.param_groups[0]["lr"]
        return EpochBatches(self.train_loader, len(self.train_loader), f"epoch {epoch + 1}/{self.cfg.epochs}")

    def step(self, batch) -> dict:
        """:func:`train_step` on ``batch``. Example: ``method.step(batch)["loss"]``."""
        return train_step(self.model, batch, self.pool, self.optimizer, self.cfg, self.lut, self.device, self.gen,
                          self.syms, self.coding)

    def end_epoch(self, epoch: int, sums: dict, steps: int) -> dict:
        """Mean loss terms and the epoch's lr; steps the lr schedule. Example: ``method.end_epoch(0, sums, 10)``."""
        self.sched.step()
        n = max(steps, 1)
        row = {f"loss_{k}": sums.get(k, 0.0) / n for k in ("t", "r", "p", "q", "seg")}
        return {"loss": sums.get("loss", 0.0) / n, **row, "q_norm": sums.get("q_norm", 0.0) / n,
                "q_dev": sums.get("q_dev", 0.0) / n, "lr": self.lr}

    def validate(self) -> dict:
        """Held-out median translation / rotation errors (crop=bbox: on GT-oracle crops).

        Example: ``method.validate()["val_median_re_deg"]``.
        """
        return validation_numbers(self.held_ds, make_estimator(self.model, self.coding, self.lut, self.device),
                                  int(self.cfg.batch_size), loader_workers(self.cfg), device=self.device,
                                  keys=("median_te_mm", "median_re_deg"), models=self.metric_models)

    def epoch_line(self, row: dict) -> str:
        """Example: ``'epoch 0: loss 37.1 (t 0.04 r 0.99 p 0.27 q 2.72) val te 60.3 mm re 134.7 deg lr 5.00e-04 1.2s'``."""
        note = f" ({crops_note('gt_oracle')})" if self.setup["crop"] == "bbox" else ""
        val = (f" val{note} te {row['val_median_te_mm']:.1f} mm re {row['val_median_re_deg']:.1f} deg"
               if "val_median_te_mm" in row else "")
        seg = f" seg {row['loss_seg']:.4f}" if self.setup["seg_head"] else ""
        return (f"epoch {row['epoch']}: loss {row['loss']:.4f} (t {row['loss_t']:.4f} r {row['loss_r']:.4f} "
                f"p {row['loss_p']:.4f} q {row['loss_q']:.4f}{seg}){val} lr {row['lr']:.2e} {row['seconds']:.1f}s")

    def state(self) -> dict:
        """Network, optimiser, schedule, setup and config. Example: ``method.state()["setup"]["obj_ids"]``."""
        return self.checkpoint(setup=self.setup)

    def final_eval(self, checkpoint: Path, epoch: int | None) -> dict:
        """The held-out evaluation (:func:`trainers.evaluation.write_evaluation`); ``{}`` with ``final_eval=false``. Example: see :func:`train`."""
        if not self.cfg.final_eval:
            return {}
        return _final(self.cfg, self.model, self.held_ds, self.setup, self.device, self.out,
                      {"checkpoint": str(checkpoint), "epoch": epoch, "shards": self.held_shards}, self.say)


def train(cfg) -> dict:
    """Train (resuming from ``out/checkpoints`` when ``resume``) in :func:`trainers.loop.run_training`, then
    evaluate on the held-out shards.
    """
    return train_method(DirectPoseMethod, cfg, int(cfg.epochs), METHOD)


def run_eval(cfg, state: dict, path: Path, model: DirectPoseNet, device, out: Path) -> dict:
    """Evaluate the network ``model`` of the checkpoint ``state`` (read from ``path``) on the held-out shards.

    Example: ``run_eval(cfg, state, path, restore(state, dev), dev, Path("runs/dp"))`` (``python -m ... eval``).
    """
    setup = {**state["setup"], "seg_context": _seg_context(state)}
    obj_list = [int(o) for o in setup["obj_ids"]]
    obj_ids = obj_list if cfg.obj_ids is None else sorted(set(obj_list) & {int(o) for o in cfg.obj_ids})
    if cfg.eval.shards is None and "holdout" in setup:  # the split the checkpoint was trained with
        cfg.holdout = int(setup["holdout"])
    _, held_ds, _, held_shards = _datasets(cfg, int(setup["image_size"]), str(setup["crop"]), float(setup["bbox_pad"]),
                                           obj_ids, train=False)
    print(f"params: {count_parameters(model) / 1e6:.2f}M; checkpoint {path} (epoch {state.get('epoch')}); "
          f"{len(held_ds)} instances in shards {held_shards}", flush=True)
    return _final(cfg, model, held_ds, {**setup, "obj_ids": obj_list}, device, out,
                  {"checkpoint": str(path), "epoch": state.get("epoch"), "shards": held_shards})


main = cli.entry(__name__)

if __name__ == "__main__":
    raise SystemExit(main())
