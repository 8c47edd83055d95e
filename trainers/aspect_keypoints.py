"""Aspect-driven keypoint pose estimation (thesis chapter 4): network, losses, training and evaluation; the tables,
voting and PnP that turn its outputs into poses are in :mod:`trainers.aspect_inference`.

The method is described in docs/trainers.md. Usage::

    python -m synthgen.trainers.aspect_keypoints data=out/lm out=runs/ak epochs=100 aspect=true
    python -m synthgen.trainers.aspect_keypoints eval data=out/lm checkpoint=runs/ak/checkpoints/last.pt
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import cli
from .aspect_inference import KEYPOINT_SET, aspect_tensors, infer_instance, make_segmenter, object_tables, predict
from .common import heldout_split, write_summary
from .config import loader_workers
from .configs.aspect_keypoints import (CONFIG, PATHS, AspectKeypointsConfig, LossConfig, PnPConfig, VotingConfig,
                                       check_config, check_paths)
from .data import AugmentConfig, BopShards, config_shards, head_objects, make_loader, symmetric_keypoints_2d
from .evaluation import (error_groups, evaluate_crops, finite_median, fmt_number, instance_rows, runtime_note, runtime_per_image,
                         sync_device, warm_up, write_table)
from .inference import object_diameters, object_models
from .loop import EpochBatches, MethodBase, augment_epoch, cosine_lr, train_method
from .mobilenetv2 import MobileNetV2, load_torchvision_weights
from .nets import object_index_lookup, segmentation_loss
from .registry import TrainerUsageError, checkpoint_setup, restore

__all__ = [
    "CONFIG", "PATHS", "check_config", "check_paths", "AspectKeypointsConfig", "LossConfig", "VotingConfig", "PnPConfig", "AspectKeypointNet", "network",
    "vector_field_target", "vector_field_loss", "symmetric_vector_field_loss",
    "segmentation_loss", "forward_with_context", "aspect_classification_loss", "aspect_confidence_loss",
    "onehot_confidence_target",
    "view_confidence_target", "aspect_keypoint_losses", "make_estimator", "train_step", "train", "evaluate", "run_eval", "main"
]

METHOD = "aspect_keypoints"


def _cba(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.LeakyReLU(0.1, inplace=True))


class AspectKeypointNet(nn.Module):
    """MobileNetV2 (dilated, stride 8) + skip/upsampling decoder; heads: segmentation, vector field, aspects.

    ``head_stride=2`` puts the segmentation and vector-field heads on the stride-2 block and upsamples their output
    bilinearly to the input size: no full-resolution block (``decoder_channels[3]`` unused), about half the step time.

    Example: ``AspectKeypointNet(13, [16], width_mult=0.35)(torch.zeros(1, 3, 64, 64))["seg"].shape  # (1, 1, 64, 64)``.
    """

    def __init__(self, n_keypoints: int = 13, n_aspects=None, width_mult: float = 1.0,
                 decoder_channels=(128, 64, 32, 32), aspect_hidden: int = 256, seg_classes: int = 1,
                 output_stride: int = 8, head_stride: int = 1):
        super().__init__()
        if head_stride not in (1, 2):
            raise ValueError(f"head_stride must be 1 or 2, got {head_stride}")
        if seg_classes not in (1, 2):
            raise ValueError(f"seg_classes must be 1 or 2, got {seg_classes}")
        self.n_keypoints = int(n_keypoints)
        self.seg_classes = int(seg_classes)
        self.backbone = MobileNetV2(width_mult=width_mult, output_stride=output_stride)
        ch = self.backbone.out_channels
        c8, c4, c2, c1 = (int(c) for c in decoder_channels)
        self.block8 = nn.Sequential(_cba(ch["out"], c8, 1), _cba(c8, c8, 3))
        self.block4 = _cba(c8 + ch["s4"], c4)
        self.block2 = _cba(c4 + ch["s2"], c2)
        self.head_stride = int(head_stride)
        if self.head_stride == 1:
            self.block1 = _cba(c2 + 3, c1)
        self.head = nn.Conv2d(c1 if self.head_stride == 1 else c2, self.seg_classes + 2 * self.n_keypoints, 1)
        self.n_aspects = None if n_aspects is None else [int(n) for n in n_aspects]
        if self.n_aspects is not None:
            if not self.n_aspects or min(self.n_aspects) < 1:
                raise ValueError(f"n_aspects must list >= 1 aspects per object, got {n_aspects}")
            n_obj, w = len(self.n_aspects), max(self.n_aspects)
            self.max_aspects = w
            self.aspect_stream = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(c8, aspect_hidden),
                                               nn.ReLU(inplace=True), nn.Dropout(0.2))
            self.aspect_cls = nn.Linear(aspect_hidden, n_obj * w)
            self.aspect_conf = nn.Linear(aspect_hidden, n_obj * w)
            valid = torch.arange(w)[None, :] < torch.tensor(self.n_aspects)[:, None]
            self.register_buffer("aspect_valid_table", valid, persistent=False)

    @property
    def has_aspect(self) -> bool:
        """Whether the network has the aspect classifier. Example: ``net.has_aspect``."""
        return self.n_aspects is not None

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor | None = None) -> dict:
        f = self.backbone.forward_features(x)
        d8 = self.block8(f["out"])
        y = F.interpolate(d8, size=f["s4"].shape[-2:], mode="bilinear", align_corners=False)
        y = self.block4(torch.cat([y, f["s4"]], 1))
        y = F.interpolate(y, size=f["s2"].shape[-2:], mode="bilinear", align_corners=False)
        y = self.block2(torch.cat([y, f["s2"]], 1))
        if self.head_stride == 1:
            y = F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)
            y = self.head(self.block1(torch.cat([y, x], 1)))
        else:
            y = F.interpolate(self.head(y), size=x.shape[-2:], mode="bilinear", align_corners=False)
        out = {"seg": y[:, :self.seg_classes], "vec": y[:, self.seg_classes:]}
        if self.has_aspect:
            B = x.shape[0]
            if obj_index is None:
                obj_index = torch.zeros(B, dtype=torch.long, device=x.device)
            obj_index = obj_index.to(device=x.device, dtype=torch.long)
            h = self.aspect_stream(d8)
            n_obj, w = len(self.n_aspects), self.max_aspects
            rows = torch.arange(B, device=x.device)
            logits = self.aspect_cls(h).view(B, n_obj, w)[rows, obj_index]
            conf = self.aspect_conf(h).view(B, n_obj, w)[rows, obj_index]
            valid = self.aspect_valid_table[obj_index]
            out["aspect_logits"] = logits.masked_fill(~valid, -1e4)
            out["aspect_conf"] = conf
            out["aspect_valid"] = valid
        return out


def network(meta: dict) -> AspectKeypointNet:
    """The network described by a checkpoint's setup (see :func:`train`). Example: ``net = network(state["setup"])``."""
    return AspectKeypointNet(
        n_keypoints=meta["tables"]["n_keypoints"],
        n_aspects=meta["tables"]["n_aspects"] if meta["tables"]["aspect"] else None,
        width_mult=meta["width_mult"], decoder_channels=meta["decoder_channels"],
        aspect_hidden=meta["aspect_hidden"], seg_classes=2 if meta["segmentation"] == "ce" else 1,
        output_stride=meta["output_stride"], head_stride=meta.get("head_stride", 1))


def vector_field_target(keypoints_2d: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """GT unit vectors (B, 2K, H, W) from each mask pixel to each keypoint, channels ``(x0, y0, x1, y1, ...)``.

    Example: ``target = vector_field_target(batch["keypoints_2d"], batch["mask"])``.
    """
    B, H, W = mask.shape
    kp = keypoints_2d.to(torch.float32)
    ys = torch.arange(H, device=mask.device, dtype=torch.float32).view(1, 1, H, 1)
    xs = torch.arange(W, device=mask.device, dtype=torch.float32).view(1, 1, 1, W)
    dx = kp[..., 0].view(B, -1, 1, 1) - xs
    dy = kp[..., 1].view(B, -1, 1, 1) - ys
    n = torch.sqrt(dx * dx + dy * dy)
    ok = n > 1e-9
    n = torch.where(ok, n, torch.ones_like(n))
    m = (mask > 0.5).unsqueeze(1) & ok
    ux = torch.where(m, dx / n, torch.zeros_like(dx))
    uy = torch.where(m, dy / n, torch.zeros_like(dy))
    return torch.stack([ux, uy], 2).view(B, -1, H, W)


def vector_field_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Smooth-L1 (eq. 4.5) over object pixels only: sum over pixels in ``mask`` and channels / (pixels x channels).

    Example: ``l = vector_field_loss(out["vec"], vector_field_target(kp, m), m)``.
    """
    m = (mask > 0.5).unsqueeze(1).to(pred.dtype)
    return _vector_sums(pred, target, m, beta).sum() / (m.sum() * pred.shape[1]).clamp_min(1.0)


def _vector_sums(pred, target, m, beta) -> torch.Tensor:
    """Per-sample (B,) smooth-L1 sums of :func:`vector_field_loss` (``m`` (B, 1, H, W) object pixels)."""
    return F.smooth_l1_loss(pred * m, target * m, reduction="none", beta=float(beta)).sum((1, 2, 3))


def symmetric_vector_field_loss(pred: torch.Tensor, batch: dict, mask: torch.Tensor, symmetries: torch.Tensor,
                                beta: float = 1.0) -> torch.Tensor:
    """:func:`vector_field_loss` minimised, per sample, over the object's discrete symmetries.

    Example: ``l = symmetric_vector_field_loss(out["vec"], batch, batch["mask"], ds.symmetry_tensor(obj_ids))``.
    """
    m = (mask > 0.5).unsqueeze(1).to(pred.dtype)
    sym = symmetries.to(pred.device)[batch["obj_index"].long()]  # (B, S, 4, 4)
    uv = symmetric_keypoints_2d(batch["keypoints_3d"], batch["keypoints_2d"].to(pred.dtype), batch["K"], batch["R"],
                                batch["t"], sym)
    sums = torch.stack([_vector_sums(pred, vector_field_target(uv[:, s], mask), m, beta) for s in range(uv.shape[1])], 1)
    return sums.min(1).values.sum() / (m.sum() * pred.shape[1]).clamp_min(1.0)


def aspect_classification_loss(logits: torch.Tensor, aspect: torch.Tensor) -> torch.Tensor:
    """Softmax cross-entropy (eq. 4.3), mean over samples with a GT aspect (``aspect >= 0``); 0 when none.

    Example: ``aspect_classification_loss(out["aspect_logits"], batch["aspect"])``.
    """
    has = aspect >= 0
    if not bool(has.any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits[has], aspect[has])


def onehot_confidence_target(aspect: torch.Tensor, n_classes: int) -> torch.Tensor:
    """Confidence target (B, n_classes): 1 for the GT aspect, 0 for the rest (all 0 when ``aspect < 0``).

    Example: ``onehot_confidence_target(torch.tensor([2]), 4)  # [[0, 0, 1, 0]]``.
    """
    t = torch.zeros(aspect.shape[0], n_classes, device=aspect.device)
    has = aspect >= 0
    t[has, aspect[has]] = 1.0
    return t


def view_confidence_target(R: torch.Tensor, t: torch.Tensor, aspect: torch.Tensor, directions: torch.Tensor,
                           center: torch.Tensor, sigma_deg: float = 20.0) -> torch.Tensor:
    """Graded confidence target (B, omega): ``exp(-angle^2 / (2 sigma^2))`` between each sample's viewing
    direction and every aspect's canonical direction, 1 for the GT aspect.

    Example: ``view_confidence_target(R, t, aspect, dirs[obj_index], centers[obj_index])``.
    """
    cam = -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)  # camera centre in the model frame
    d = F.normalize(cam - center, dim=-1)
    cos = (directions @ d.unsqueeze(-1)).squeeze(-1).clamp(-1.0, 1.0)
    ang = torch.rad2deg(torch.acos(cos))
    target = torch.exp(-0.5 * (ang / float(sigma_deg)) ** 2)
    has = aspect >= 0
    target[has, aspect[has]] = 1.0
    return target


def aspect_confidence_loss(conf_logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None,
                           aspect: torch.Tensor | None = None) -> torch.Tensor:
    """L2 loss on sigmoid confidence scores (eq. 4.4): ``1/N sum_i ||C_hat_i - sigmoid(z_i)||^2`` over valid classes.

    Example: ``aspect_confidence_loss(out["aspect_conf"], onehot_confidence_target(a, 16))``.
    """
    err = (torch.sigmoid(conf_logits) - target) ** 2
    if valid is not None:
        err = err * valid.to(err.dtype)
    per_sample = err.sum(1)
    if aspect is not None:
        has = aspect >= 0
        if not bool(has.any()):
            return per_sample.sum() * 0.0
        per_sample = per_sample[has]
    return per_sample.mean()


def aspect_keypoint_losses(out: dict, batch: dict, loss_cfg=None, aspect_tables: dict | None = None,
                           symmetries: torch.Tensor | None = None) -> dict:
    """All loss terms of eq. 4.6 for a network output and a batch (tensors on the output's device).

    Example: ``parts = aspect_keypoint_losses(net(x, oi), batch, LossConfig()); parts["total"].backward()``.
    """
    lc = loss_cfg if loss_cfg is not None else LossConfig()
    mask = batch["mask"].float()
    if getattr(lc, "occluder_as_background", True) and "occluder_mask" in batch:
        mask = mask * (1.0 - batch["occluder_mask"].float())
    if symmetries is not None and getattr(lc, "symmetric", True) and symmetries.shape[1] > 1:
        vec = symmetric_vector_field_loss(out["vec"], batch, mask, symmetries, lc.smooth_l1_beta)
    else:
        vec = vector_field_loss(out["vec"], vector_field_target(batch["keypoints_2d"], mask), mask, lc.smooth_l1_beta)
    parts = {"vec": vec, "seg": segmentation_loss(out["seg"], mask, lc.segmentation)}
    zero = out["vec"].sum() * 0.0
    if "aspect_logits" in out:
        aspect = batch["aspect"].long()
        parts["cls"] = aspect_classification_loss(out["aspect_logits"], aspect)
        w = out["aspect_conf"].shape[1]
        if lc.conf_target == "view":
            if aspect_tables is None:
                raise ValueError("conf_target=view needs aspect_tables (canonical directions and centres)")
            oi = batch["obj_index"].long()
            tgt = view_confidence_target(batch["R"].float(), batch["t"].float(), aspect,
                                         aspect_tables["dirs"][oi], aspect_tables["centers"][oi], lc.conf_sigma_deg)
        else:
            tgt = onehot_confidence_target(aspect, w)
        parts["conf"] = aspect_confidence_loss(out["aspect_conf"], tgt, out["aspect_valid"], aspect)
    else:
        parts["cls"] = zero
        parts["conf"] = zero
    parts["total"] = (lc.vector_weight * parts["vec"] + lc.seg_weight * parts["seg"]
                      + lc.cls_weight * parts["cls"] + lc.conf_weight * parts["conf"])
    return parts


def forward_with_context(model, batch: dict, loss_cfg) -> tuple[dict, torch.Tensor | None]:
    """The network on the batch's crops, and the segmentation loss on its whole-image views (``context_image`` /
    ``context_mask``, the first ``loss.seg_context_samples`` of them; ``None`` without them), which teach the head
    the detection pass's scale and backgrounds. Views of the crops' size share the crops' forward pass, so batch
    norm sees the same mix in training as its running statistics hold at test time.

    Example: ``out, seg_context = forward_with_context(net, batch, cfg.loss)``.
    """
    x, oi = batch["image"], batch["obj_index"]
    if "context_image" not in batch:
        return model(x, oi), None
    n = int(loss_cfg.seg_context_samples) or len(batch["context_image"])
    views, B = batch["context_image"][:n], len(x)
    if views.shape[-2:] != x.shape[-2:]:
        out, context = model(x, oi), model(views, oi[:n])["seg"]
    else:
        joint = model(torch.cat([x, views]), torch.cat([oi, oi[:n]]))
        out, context = {k: v[:B] for k, v in joint.items()}, joint["seg"][B:]
    return out, segmentation_loss(context, batch["context_mask"][:n], loss_cfg.segmentation)


def _to_device(batch: dict, device, lut: torch.Tensor) -> dict:
    keys = ("image", "mask", "occluder_mask", "keypoints_2d", "keypoints_3d", "K", "aspect", "R", "t", "obj_id",
            "context_image", "context_mask")
    out = {k: batch[k].to(device, non_blocking=True) for k in keys if k in batch}
    oi = lut[batch["obj_id"].long().clamp(0, len(lut) - 1)]
    if bool((oi < 0).any()) or bool((batch["obj_id"] >= len(lut)).any()):
        raise ValueError(f"batch has obj_ids {sorted(set(batch['obj_id'].tolist()))} outside the network's objects")
    out["obj_index"] = oi.to(device)
    return out


def train_step(model, optimizer, batch: dict, loss_cfg=None, aspect_tables=None, symmetries=None) -> dict:
    """One optimisation step on a device batch (with ``obj_index``); returns float loss parts and stats.

    Example: ``parts = train_step(net, opt, batch, LossConfig())  # {"total": 1.9, "vec": ..., ...}``.
    """
    model.train()
    out, seg_context = forward_with_context(model, batch, loss_cfg)
    parts = aspect_keypoint_losses(out, batch, loss_cfg, aspect_tables, symmetries)
    if seg_context is not None:
        parts["seg_context"] = seg_context
        parts["total"] = parts["total"] + loss_cfg.seg_weight * seg_context
    optimizer.zero_grad(set_to_none=True)
    parts["total"].backward()
    optimizer.step()
    res = {k: float(v.detach()) for k, v in parts.items()}
    with torch.no_grad():
        seg = out["seg"].detach()
        pred = (seg[:, 0] > 0) if seg.shape[1] == 1 else (seg[:, 1] > seg[:, 0])
        gt = batch["mask"] > 0.5
        res["seg_inter"] = float((pred & gt).sum())
        res["seg_union"] = float((pred | gt).sum())
        if "aspect_logits" in out:
            has = batch["aspect"] >= 0
            res["aspect_correct"] = float((out["aspect_logits"].argmax(1) == batch["aspect"])[has].sum())
            res["aspect_n"] = float(has.sum())
    return res


def _batch_size_for(cfg, epoch: int) -> int:
    return int(cfg.batch_size) * 2 ** sum(1 for e in cfg.batch_double_at if epoch >= int(e))


def _meta_from_cfg(cfg, tables: dict) -> dict:
    return {"tables": tables, "width_mult": float(cfg.backbone.width_mult),
            "decoder_channels": [int(c) for c in cfg.decoder.channels], "aspect_hidden": int(cfg.decoder.aspect_hidden),
            "segmentation": str(cfg.loss.segmentation), "output_stride": int(cfg.backbone.output_stride),
            "head_stride": int(cfg.decoder.head_stride),
            "image_size": int(cfg.image_size), "bbox_pad": float(cfg.bbox_pad)}


def _architecture(meta: dict) -> dict:
    """What of a setup fixes the network: a checkpoint with other values is another network."""
    keys = ("width_mult", "decoder_channels", "aspect_hidden", "segmentation", "output_stride")
    tables = ("aspect", "obj_ids", "n_aspects", "n_keypoints")
    arch = {**{k: meta[k] for k in keys}, **{f"tables.{k}": meta["tables"][k] for k in tables},
            "head_stride": meta.get("head_stride", 1)}
    return {**arch, "tables.keypoint_order": meta["tables"].get("keypoint_order", "stored")}


class AspectKeypointsMethod(MethodBase):
    """The thesis ch. 4 network as a :class:`trainers.loop.TrainingMethod`: bbox crops, the losses of
    :func:`aspect_keypoint_losses`, Adam, the batch size doubled at ``batch_double_at``.

    Example: ``run_training(AspectKeypointsMethod(cfg, torch.device("cpu"), Path("runs/ak")), LoopSettings.from_config(cfg, 2))``.
    """

    METHOD = METHOD
    log_fields = ("batch_size", "lr", "loss", "loss_vec", "loss_seg", "loss_cls", "loss_conf", "train_aspect_acc",
                  "train_seg_iou")

    def __init__(self, cfg, device, out: Path, say=print):
        super().__init__(cfg, device, out, say)
        self.loader, self.loader_bs = None, None

    def build(self, state) -> None:
        """Training crops, object tables, network (restored from ``state`` when not None) and optimiser.

        Example: ``method.build(None); method.meta["tables"]["n_keypoints"]  # 13``.
        """
        cfg, device = self.cfg, self.device
        data = Path(cfg.data)
        train_shards, self.test_shards = heldout_split(data, int(cfg.holdout))
        aspect = bool(cfg.aspect)
        self.ds = ds = config_shards(cfg, data, train_shards, keypoint_set=KEYPOINT_SET[aspect],
                                    keypoint_order=str(cfg.keypoint_order),
                                    augment=AugmentConfig.from_section(cfg.augment, int(cfg.image_size)),
                                    context_size=int(cfg.loss.seg_context), context_window=int(cfg.loss.seg_context_window))
        obj_ids = head_objects(cfg.obj_ids, [ds])
        self.meta = meta = _meta_from_cfg(cfg, object_tables(data, obj_ids, aspect, str(cfg.keypoint_order)))
        meta["objects"] = object_models(ds, obj_ids, int(cfg.eval.model_points))  # eval needs no dataset files
        self.model = network(meta).to(device)
        if cfg.backbone.weights:
            missing, unexpected = load_torchvision_weights(self.model.backbone, cfg.backbone.weights)
            self.say(f"backbone: loaded {cfg.backbone.weights} ({len(missing)} missing, {len(unexpected)} unexpected keys)")
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=float(cfg.lr), weight_decay=float(cfg.weight_decay))
        if state is not None:
            self.resume(state, _architecture(checkpoint_setup(state)), _architecture(meta))
        self.lut = object_index_lookup(obj_ids)
        self.tabs = aspect_tensors(meta["tables"], device)
        self.syms = ds.symmetry_tensor(obj_ids).to(device)

    def epoch_batches(self, epoch: int, repeat: int = 0) -> EpochBatches:
        """The shuffled crops at this epoch's batch size (a new loader when it doubles); a ``repeat`` pass has its
        own augmentation (:func:`augment_epoch`).

        Example: ``method.epoch_batches(40).batches.batch_size  # 16``.
        """
        bs = _batch_size_for(self.cfg, epoch)
        if self.loader is None or bs != self.loader_bs:
            self.loader = make_loader(self.ds, bs, shuffle=True, num_workers=loader_workers(self.cfg),
                                      seed=int(self.cfg.seed) + 7919 * epoch)
            self.loader_bs = bs
        self.ds.set_epoch(augment_epoch(epoch, repeat))
        self.lr = cosine_lr(float(self.cfg.lr), int(self.cfg.epochs), epoch, float(self.cfg.lr_end_factor),
                            str(self.cfg.lr_schedule) == "cosine")
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        return EpochBatches(self.loader, len(self.loader), f"epoch {epoch}")

    def step(self, batch) -> dict:
        """:func:`train_step` on ``batch`` (its ``total`` as ``loss``). Example: ``method.step(batch)["loss"]``."""
        res = train_step(self.model, self.optimizer, _to_device(batch, self.device, self.lut), self.cfg.loss,
                         self.tabs, self.syms)
        res["loss"] = res.pop("total")
        return res

    def end_epoch(self, epoch: int, sums: dict, steps: int) -> dict:
        """Mean losses, training segmentation IoU and aspect accuracy. Example: ``method.end_epoch(0, sums, 2)``."""
        mean = {k: v / max(steps, 1) for k, v in sums.items()}
        row = {"batch_size": self.loader_bs, "lr": self.lr, "loss": mean.get("loss"),
               "loss_vec": mean.get("vec"), "loss_seg": mean.get("seg"), "loss_cls": mean.get("cls"),
               "loss_conf": mean.get("conf"),
               "train_seg_iou": sums.get("seg_inter", 0.0) / max(sums.get("seg_union", 0.0), 1.0)}
        if "aspect_n" in sums:
            row["train_aspect_acc"] = sums["aspect_correct"] / max(sums["aspect_n"], 1.0)
        return row

    def epoch_line(self, row: dict) -> str:
        """Example: ``'epoch 0: loss 7.0978 (vec 0.2940 seg 0.5354 cls 2.7122 conf 3.5562) 0.412 s/step'``."""
        return (f"epoch {row['epoch']}: loss {row['loss']:.4f} (vec {row['loss_vec']:.4f} seg {row['loss_seg']:.4f} "
                f"cls {row['loss_cls']:.4f} conf {row['loss_conf']:.4f}) "
                f"{row['seconds'] / max(row['steps'], 1):.3f} s/step")

    def state(self) -> dict:
        """Network, optimiser, meta (tables, object models, architecture) and config. Example: ``method.state()["setup"]``."""
        return self.checkpoint(setup=self.meta)

    def final_eval(self, checkpoint: Path, epoch: int | None) -> dict:
        """:func:`evaluate` on the held-out frames; ``{"epochs": n}`` with ``holdout=0``. Example: see :func:`train`."""
        self.loader = None
        if not self.test_shards:
            return {"epochs": int(self.cfg.epochs)}
        summary = evaluate(self.model, self.meta, self.cfg, self.device, self.out, data=Path(self.cfg.data),
                           frames=self.test_shards)
        self.say(summary["line"])
        return summary


def train(cfg) -> dict:
    """Train with config ``cfg`` (an :class:`AspectKeypointsConfig` DictConfig) in :func:`trainers.loop.run_training`,
    then evaluate on the held-out shards.

    Example: ``train(cli.load_config(sys.modules[__name__], ["data=out/lm", "epochs=2"]))``.
    """
    return train_method(AspectKeypointsMethod, cfg, int(cfg.epochs), METHOD)


def segmenter_from_state(state, device) -> tuple[Callable[[torch.Tensor, int], np.ndarray], int]:
    """``(segment, image_size)`` of an aspect_keypoints checkpoint's state (:func:`make_segmenter`), for
    :func:`trainers.inference.load_detector`, which picks the method of the checkpoint.

    Example: ``segment, size = segmenter_from_state(load_checkpoint(path), "cpu")``.
    """
    meta = checkpoint_setup(state)
    return make_segmenter(restore(state, device).eval(), meta["tables"], device), int(meta["image_size"])


def make_estimator(model: AspectKeypointNet, meta: dict, cfg, device):
    """``estimate(batch)`` for :mod:`trainers.evaluation`: the network on the crops, then voting and PnP with each
    crop's ``K`` (:func:`infer_instance`, seeded with the batch's ``seed``).

    Example: ``est = make_estimator(net.eval(), meta, cfg, "cpu")(one_crop_batch(crop, 1, 0))[0]``.
    """
    tab = meta["tables"]
    lut = object_index_lookup(tab["obj_ids"])
    diam = object_diameters(meta.get("objects"))

    def estimate(batch: dict) -> list[dict]:
        images = batch["image"].to(device)
        sync_device(device)
        t0 = time.perf_counter()
        pred = predict(model, images, lut[batch["obj_id"].long()].to(device))
        sync_device(device)
        net_ms = (time.perf_counter() - t0) * 1e3 / len(images)
        out = []
        for b in range(len(images)):
            obj_id = int(batch["obj_id"][b])
            est = infer_instance(pred["prob"][b], pred["field"][b], batch["K"][b].double().numpy(), tab, obj_id,
                                 aspect_prob=pred["aspect_prob"][b] if tab["aspect"] else None,
                                 aspect_conf=pred["aspect_conf"][b] if tab["aspect"] else None,
                                 voting=cfg.voting, pnp=cfg.pnp, seed=int(batch["seed"][b]), bbox_pad=meta["bbox_pad"],
                                 diameter=diam.get(obj_id, float(batch["diameter"][b]) if "diameter" in batch else None))
            out.append({"R": est["R"], "t": est["t"], "score": est["score"], "coarse": int(est["coarse"]),
                        "aspect_pred": -1 if est["aspect"] is None else est["aspect"],
                        "n_voted": int(np.count_nonzero(np.isfinite(est["keypoints_2d"][:, 0]))),
                        "n_used": len(est["used"]), "n_inliers": len(est["inliers"]), "network_ms": net_ms,
                        "voting_ms": est["voting_ms"], "pnp_ms": est["pnp_ms"]})
        return out

    return estimate


INSTANCE_FIELDS = ("crops", "scene_id", "im_id", "gt_id", "obj_id", "detected", "aspect_gt", "aspect_pred", "n_voted",
                   "n_used", "n_inliers", "coarse", "score", "add_s_mm", "proj_px", "re_deg", "te_mm", "network_ms",
                   "voting_ms", "pnp_ms")


def errors_by_aspect(rows: list[dict], diameters: dict) -> dict:
    """:func:`trainers.evaluation.error_groups` of ``rows`` (:data:`INSTANCE_FIELDS` dicts with an aspect label,
    found by the detector) split by whether the aspect head picked the true aspect (``right`` / ``wrong``): how much
    of the pose error follows the aspect head's mistakes (the thesis' Table 4.4 asks whether aspects help).

    Example: ``errors_by_aspect(rows, {3: 325.0})["wrong"]["median_re_deg"]``.
    """
    right = [r["aspect_pred"] == r["aspect_gt"] for r in rows]
    return error_groups(rows, diameters, {"right": right, "wrong": [not x for x in right]})


def evaluate(model, meta: dict, cfg, device, out_dir, *, data, split: str = "train_pbr", frames=None) -> dict:
    """Estimate every target of ``data``/``split``; write the BOP results CSV, ``eval_instances.csv``, ``summary.json``.

    Example: ``s = evaluate(net, state["setup"], cfg, dev, "runs/x", data="/data/lm", split="test")``.
    """
    tab, crops, S = meta["tables"], str(cfg.eval.crops), meta["image_size"]
    warm_up(model, S, device)
    if crops == "detected" and not meta.get("objects"):
        raise TrainerUsageError("this checkpoint has no object models (trained before detector-free eval); "
                                "use eval.crops=gt_oracle or retrain")
    ds = None if crops == "detected" else BopShards(data, split=split, shards=frames, obj_ids=tab["obj_ids"], image_size=S,
                                                    crop="bbox", bbox_pad=meta["bbox_pad"], keypoint_set=None)
    summary, ev, estimates, records, images = evaluate_crops(
        cfg, METHOD, out_dir, make_estimator(model, meta, cfg, device), ds, [(data, split, frames)], crop_size=S,
        bbox_pad=meta["bbox_pad"], obj_ids=tab["obj_ids"], batch_size=int(cfg.eval.batch_size), device=device,
        objects=meta.get("objects"), model_points=int(cfg.eval.model_points), segment=make_segmenter(model, tab, device))
    rows = instance_rows(records, ev["per_record"], crops, INSTANCE_FIELDS)
    write_table(Path(out_dir) / "eval_instances.csv", INSTANCE_FIELDS, rows)
    with_gt = [r for r in rows if r["aspect_gt"] >= 0 and r["detected"]]
    runtime = runtime_per_image(estimates, images)
    summary.update(
        aspect=bool(tab["aspect"]), keypoint_set=tab["keypoint_set"], pnp_method=str(cfg.pnp.method),
        min_confidence=float(cfg.voting.min_confidence), confidence_rule=str(cfg.voting.confidence_rule),
        median_add_s_mm=finite_median(r["add_s_mm"] for r in rows),
        median_proj_px=finite_median(r["proj_px"] for r in rows), n_coarse=int(sum(r["coarse"] for r in rows)),
        aspect_accuracy=(float(np.mean([r["aspect_pred"] == r["aspect_gt"] for r in with_gt]))
                         if tab["aspect"] and with_gt else None),
        by_aspect=errors_by_aspect(with_gt, object_diameters(meta.get("objects"))) if tab["aspect"] and with_gt else None,
        runtime_ms=runtime, device=str(device), eval_batch_size=int(cfg.eval.batch_size))
    summary["line"] += f", aspect acc {fmt_number(summary['aspect_accuracy'])}"
    for name, part in (summary["by_aspect"] or {}).items():
        summary["line"] += (f" (aspect {name}: {part['n']}, median re {fmt_number(part['median_re_deg'], '{:.1f}')} deg, "
                            f"te {fmt_number(part['median_te_mm'], '{:.1f}')} mm)")
    summary["line"] += f", {runtime_note(runtime, device)}; {summary['results_csv']}"
    write_summary(Path(out_dir) / "summary.json", summary)
    return summary


def run_eval(cfg, state: dict, path: Path, model: AspectKeypointNet, device, out: Path) -> dict:
    """The ``eval`` sub-mode: evaluate the network ``model`` of the checkpoint ``state`` (read from ``path``) on
    ``eval.shards`` (default: the held-out ones), writing to ``out``.

    Example: ``run_eval(cfg, state, path, restore(state, dev), dev, Path("runs/ak"))`` (``python -m ... eval``).
    """
    meta = checkpoint_setup(state)
    data = Path(cfg.data)
    split = str(cfg.eval.split) or "train_pbr"
    # A whole BOP split (e.g. test), or the held-out frames (eval.shards: those shards).
    frames = None if cfg.eval.split else heldout_split(data, max(1, int(cfg.holdout)), shards=cfg.eval.shards,
                                                       mode="eval")[1]
    summary = evaluate(model, meta, cfg, device, out, data=data, split=split, frames=frames)
    print(summary["line"])
    return summary


main = cli.entry(__name__)

if __name__ == "__main__":
    sys.exit(main())
