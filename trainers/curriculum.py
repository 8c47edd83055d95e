"""Curriculum training of a direct keypoint regressor (thesis chapter 5: MobileNetV2, 19 keypoints, EPnP).

Network, loss, chapter sources and hard samples; the chapters' plan and batch composition are in
:mod:`trainers.curriculum_schedule`. The method is described in docs/trainers.md::

    python -m synthgen.trainers.curriculum data=DIR [data_ch2=DIR] [curriculum=chapters|mixed]
    python -m synthgen.trainers.curriculum eval data=DIR checkpoint=PATH detector=PATH
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf
from torch import nn
from torch.utils.data import ConcatDataset

from . import cli
from .cli import data_roots
from .common import heldout_split
from .config import loader_workers
from .configs.curriculum import CONFIG, MANY_ROOTS, PATHS, ChapterConfig, CurriculumConfig, check_config
from .curriculum_schedule import (BatchLayout, Chapter, ChapterBatchSampler, batch_layout, curriculum_plan,
                                  locate_epoch)
from .data import AugmentConfig, ShardSet, config_shards, make_loader, symmetric_keypoints_2d
from .evaluation import dataset_estimates, evaluate_crops, frames_of, validation_numbers
from .geometry import normalized_to_pixels, pixels_to_normalized, poses_from_keypoints
from .hard_samples import hard_samples, select_inconsistent_groups
from .inference import load_detector, object_models
from .loop import EpochBatches, MethodBase, Transcript, chapter_lr, train_method
from .mobilenetv2 import MobileNetV2, load_torchvision_weights
from .registry import TrainerUsageError, checkpoint_setup

__all__ = [
    "CONFIG", "PATHS", "MANY_ROOTS", "CurriculumConfig", "ChapterConfig", "KeypointRegressor", "keypoint_loss",
    "train_step", "check_config", "train", "network", "run_eval", "make_estimator", "main"
]

METHOD = "curriculum"


class KeypointRegressor(nn.Module):
    """MobileNetV2 + global average pooling + a linear head: (B, N, 2) normalised keypoint coordinates.

    Example::

        net = KeypointRegressor([1], n_keypoints=19, width_mult=0.35)
        net(torch.zeros(2, 3, 64, 64)).shape  # (2, 19, 2)
    """

    def __init__(self, obj_ids, n_keypoints: int = 19, width_mult: float = 1.0, dropout: float = 0.2):
        super().__init__()
        self.obj_ids = [int(o) for o in obj_ids]
        if not self.obj_ids:
            raise ValueError("KeypointRegressor: no obj_ids")
        self.n_keypoints = int(n_keypoints)
        self.width_mult = float(width_mult)
        self.backbone = MobileNetV2(width_mult=width_mult)
        self.dropout = nn.Dropout(p=float(dropout))
        self.head = nn.Linear(self.backbone.last_channel, len(self.obj_ids) * self.n_keypoints * 2)
        nn.init.normal_(self.head.weight, 0.0, 0.001)
        nn.init.zeros_(self.head.bias)
        self._slot = {o: i for i, o in enumerate(self.obj_ids)}

    def slots(self, obj_ids) -> torch.Tensor:
        """Head block index of each obj_id (KeyError for an unknown object). Example: ``net.slots(batch["obj_id"])``."""
        ids = torch.as_tensor(obj_ids).reshape(-1).tolist()
        try:
            return torch.tensor([self._slot[int(o)] for o in ids], dtype=torch.int64)
        except KeyError as exc:
            raise KeyError(f"KeypointRegressor: obj_id {exc.args[0]} has no head "
                           f"(model objects {self.obj_ids})") from None

    def forward(self, images: torch.Tensor, slots: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 2) normalised keypoints of each sample's object block. Example: ``net(x, net.slots(obj_ids))``."""
        f = self.backbone(images)
        f = F.adaptive_avg_pool2d(f, 1).flatten(1)
        out = self.head(self.dropout(f)).view(len(images), len(self.obj_ids), self.n_keypoints, 2)
        if slots is None:
            slots = torch.zeros(len(images), dtype=torch.int64)
        slots = slots.to(out.device)
        return out[torch.arange(len(images), device=out.device), slots]


def keypoint_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None,
                  l1_weight: float = 1.0, l2_weight: float = 1.0) -> torch.Tensor:
    """Combined L1 + L2 loss on (B, N, 2) keypoint coordinates, optionally weighted per keypoint (B, N).

    Example: ``keypoint_loss(torch.tensor([[[1., 0.]]]), torch.zeros(1, 1, 2))  # (1 + 1) / 2 = 1.0``.
    """
    if target.dim() == pred.dim():
        target = target[:, None]
    d = pred[:, None] - target  # (B, S, N, 2)
    per = l1_weight * d.abs() + l2_weight * d * d
    w = torch.ones(pred.shape[:2], dtype=per.dtype, device=per.device) if weight is None else weight.to(per.dtype)
    per_sample = (per * w[:, None, :, None]).sum((2, 3)).min(1).values  # closest candidate of each sample
    return per_sample.sum() / (w.sum() * per.shape[-1]).clamp_min(1e-12)


def _make_source(cfg, roots, which: str, augment, seed: int) -> tuple[ShardSet | None, dict]:
    """``which``: ``train`` or ``heldout`` shards, or ``chosen`` (those of ``eval.shards`` that each root has);
    returns (source, {root: shards}).
    """
    dss, used = [], {}
    for root in roots:
        tr, ho = heldout_split(root, int(cfg.holdout), shards=cfg.eval.shards if which == "chosen" else None)
        shards = tr if which == "train" else ho
        if not shards:
            continue
        used[str(root)] = sorted(int(s) for s in shards)
        dss.append(config_shards(cfg, root, shards, keypoint_set=str(cfg.keypoint_set), augment=augment, seed=seed))
    return (ShardSet(dss) if dss else None), used


def _augment_for(cfg, scale: float, around_keypoints: bool = True, prob: float | None = None) -> AugmentConfig | None:
    """The augmentation of a source: the ``augment`` section with the chapter's keypoint occluders (None: off)."""
    d = {**OmegaConf.to_container(cfg.augment, resolve=True), "occlusion_around_keypoints": bool(around_keypoints),
         "occlusion_keypoint_scale": float(scale)}
    if prob is not None:
        d["occlusion_prob"] = float(prob)
    return AugmentConfig.from_section(d, int(cfg.image_size))


def _ramp(ch: Chapter, chapter_epoch: int) -> float:
    c = ch.cfg
    s0, s1 = float(c.occlusion_scale_start), float(c.occlusion_scale_end)
    return s0 + (s1 - s0) * chapter_epoch / max(1, ch.epochs - 1)


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if k in ("image", "keypoints_2d") else v) for k, v in batch.items()}


def train_step(model: KeypointRegressor, optimizer, batch: dict, roles, cfg, device, generator=None,
               symmetries: torch.Tensor | None = None) -> float:
    """One optimisation step on a collated batch whose positions have the given ``roles``.

    Example: ``loss = train_step(net, opt, next(iter(loader)), ["plain"] * 16, cfg, torch.device("cpu"))``.
    """
    batch = _to(batch, device)
    images = batch["image"]
    B, _, H, W = images.shape
    kp_px = batch["keypoints_2d"]
    target = pixels_to_normalized(kp_px, H, W)
    slots = model.slots(batch["obj_id"]).to(device)
    roles = list(roles)[:B] + ["plain"] * max(0, B - len(roles))
    lc = cfg.loss

    def frozen(x, positions):  # the saliency's forward pass: batch norm's running statistics, no dropout
        was = model.training
        model.eval()
        pred = model(x, slots[torch.tensor(positions, device=device)])
        model.train(was)
        return pred

    images, weight = hard_samples(frozen, images, kp_px, target, roles, cfg.hard, float(lc.l1_weight),
                                  float(lc.l2_weight), generator)
    pred = model(images, slots)
    if symmetries is not None and symmetries.shape[1] > 1 and bool(lc.symmetric):
        uv = symmetric_keypoints_2d(batch["keypoints_3d"], kp_px, batch["K"], batch["R"], batch["t"],
                                    symmetries.to(device)[slots])
        target = pixels_to_normalized(uv, H, W)
    loss = keypoint_loss(pred, target, weight, float(lc.l1_weight), float(lc.l2_weight))
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def make_estimator(model: KeypointRegressor, pnp, keypoints: dict | None = None, device=None):
    """``estimate(batch)`` for :mod:`trainers.evaluation`: regress the keypoints, then PnP with each input's ``K``
    against the batch's ``keypoints_3d`` (or ``keypoints[obj_id]``, a checkpoint's table). An object without a head
    is a miss (``known`` False).

    Example: ``ests = make_estimator(net, cfg.pnp, device="cpu")(batch)  # [{"R", "t", "score", "pred_px", "known"}]``.
    """
    @torch.no_grad()
    def estimate(batch: dict) -> list[dict]:
        model.eval()
        img = batch["image"].to(device)
        obj_ids = [int(o) for o in batch["obj_id"]]
        slots = torch.tensor([model._slot.get(o, 0) for o in obj_ids], dtype=torch.int64, device=device)
        px = normalized_to_pixels(model(img, slots).float().cpu(), img.shape[-2], img.shape[-1])
        kp3d = (batch["keypoints_3d"] if "keypoints_3d" in batch else
                torch.as_tensor(np.stack([np.asarray(keypoints[o], np.float64) for o in obj_ids])))
        out = []
        for b, o in enumerate(obj_ids):
            known = o in model._slot
            pose = poses_from_keypoints(px[b:b + 1], kp3d[b:b + 1], batch["K"][b:b + 1], pnp,
                                        int(batch["seed"][b]))[0] if known else None
            out.append({"R": None if pose is None else pose[0], "t": None if pose is None else pose[1],
                        "score": 0.0 if pose is None else 1.0, "pred_px": px[b].numpy(), "known": known})
        return out

    return estimate


def _mine(model, pred_data, group_lists: list, cfg, device, rng: np.random.Generator):
    """Evaluate up to ``hard.mine_groups`` random groups; returns (selected lists, evaluated lists)."""
    hard = cfg.hard
    n = min(len(group_lists), max(1, int(hard.mine_groups)))
    pick = sorted(rng.choice(len(group_lists), n, replace=False).tolist())
    chosen = [group_lists[i] for i in pick]
    flat = [i for g in chosen for i in g]
    preds = {p["index"]: p for p in dataset_estimates(pred_data, make_estimator(model, cfg.pnp, device=device),
                                                      int(cfg.eval.batch_size), 0, indices=flat, device=device, seed=0)}
    groups = {gi: [preds[i] for i in g] for gi, g in enumerate(chosen)}
    sel, _ = select_inconsistent_groups(groups, float(hard.group_max_re_deg), float(hard.group_max_te_mm),
                                        str(hard.group_reduce), str(hard.group_criterion))
    return [chosen[i] for i in sel], chosen


def _validate(model, source: ShardSet | None, cfg, device, models_cache: dict) -> dict:
    if source is None or int(cfg.val_max_items) <= 0:
        return {}
    idx = np.unique(np.linspace(0, len(source) - 1, min(len(source), int(cfg.val_max_items))).round().astype(int))
    return validation_numbers(source, make_estimator(model, cfg.pnp, device=device), int(cfg.eval.batch_size),
                              indices=idx.tolist(), device=device, seed=0, models=models_cache,
                              keys=("median_re_deg", "median_te_mm", "add_s_0.10"))


def _model_meta(model: KeypointRegressor, cfg) -> dict:
    return {"obj_ids": model.obj_ids, "n_keypoints": model.n_keypoints, "width_mult": model.width_mult,
            "dropout": float(cfg.model.dropout), "image_size": int(cfg.image_size), "crop": str(cfg.crop),
            "bbox_pad": float(cfg.bbox_pad), "keypoint_set": str(cfg.keypoint_set)}


class CurriculumMethod(MethodBase):
    """The thesis ch. 5 curriculum as a :class:`trainers.loop.TrainingMethod`: one loop epoch is one epoch of
    :func:`curriculum_plan`, whose chapter sets the batch layout, the sources, the occluder ramp and the
    per-step lr (:func:`trainers.loop.chapter_lr`); pose groups are mined at the start of chapter-3 epochs.

    Example: ``run_training(CurriculumMethod(cfg, torch.device("cpu"), Path("runs/c")), LoopSettings.from_config(cfg, 3))``.
    """

    METHOD = METHOD
    log_fields = ("chapter", "chapter_epoch", "lr", "lr_end", "loss", "val_median_re_deg", "val_median_te_mm",
                  "val_add_s_0.10", "n_mined")

    def __init__(self, cfg, device, out: Path, say=print):
        super().__init__(cfg, device, out, say)
        self.plan = curriculum_plan(cfg)
        self.models_cache: dict = {}
        self.said: set = set()
        self.pool_cache = None

    def build(self, state) -> None:
        """Sources of both chapters' data and the held-out shards, the regressor (restored from ``state``) and Adam.

        Example: ``method.build(None); len(method.src1)``.
        """
        cfg, device = self.cfg, self.device
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        OmegaConf.save(cfg, self.out / "config.yaml")
        self._build_sources()
        srcs = [s for s in (self.src1, self.src2, self.val_source) if s is not None]
        obj_ids = sorted(int(o) for o in cfg.obj_ids) if cfg.obj_ids is not None else sorted(
            set().union(*(s.obj_ids() for s in srcs)))
        n_kp = int(self.src1[0]["keypoints_2d"].shape[0])
        self.model = model = KeypointRegressor(obj_ids, n_kp, float(cfg.model.width_mult), float(cfg.model.dropout))
        # What evaluation on any BOP split needs, stored in every checkpoint: object models and keypoints.
        self.objects = {o: object_models(self.src1._first_with(o), [o])[o] for o in obj_ids}
        self.keypoints = {o: torch.from_numpy(self.src1._first_with(o).keypoints_3d(o)) for o in obj_ids}
        self.syms = self.src1.symmetry_tensor(obj_ids).to(device)
        if cfg.model.pretrained:
            missing, _ = load_torchvision_weights(model.backbone, cfg.model.pretrained)
            self.say(f"loaded backbone weights {cfg.model.pretrained} ({len(missing)} missing keys)")
        model.to(device)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=float(self.plan[0].cfg.lr))
        if state is not None:
            self._restore(state)

    def _build_sources(self) -> None:
        """Training and held-out sources of ``data`` and ``data_ch2``; says what each chapter reads."""
        cfg, plan = self.cfg, self.plan
        roots1, roots2 = data_roots(cfg.data), data_roots(cfg.data_ch2)
        if not roots1:
            raise ValueError("data: no chapter-1 dataset root given")
        self.src1, used1 = _make_source(cfg, roots1, "train", _augment_for(cfg, 1.0), int(cfg.seed))
        if self.src1 is None:
            raise ValueError(f"no training shards in {roots1}")
        self.src2, used2 = _make_source(cfg, roots2, "train", _augment_for(cfg, 1.0, False, cfg.augment.ch2_occlusion_prob),
                                        int(cfg.seed) + 1)
        self.val_source, self.heldout_shards = _make_source(cfg, roots1 + roots2, "heldout", None, 0)
        self.say(f"curriculum={cfg.curriculum}: " + ", ".join(
            f"{c.name} epochs {c.start}-{c.end - 1} (lr {c.cfg.lr}, batch {c.cfg.batch_size})" for c in plan)
            + f"; device {self.device}")
        self.say(f"chapter-1 data: {used1} ({len(self.src1)} annotations); chapter-2 data: {used2 or 'none'}"
                 f"{f' ({len(self.src2)} annotations)' if self.src2 else ''}; held out: {self.heldout_shards or 'none'}")
        self.pred1 = self.src1.without_augment()
        self.pred2 = self.src2.without_augment() if self.src2 is not None else None

    def _restore(self, state: dict) -> None:
        """Load ``state`` after checking it is this model and curriculum; say where training continues."""
        self.resume(state, {**checkpoint_setup(state), "curriculum": state.get("curriculum")},
                    {**_model_meta(self.model, self.cfg), "curriculum": str(self.cfg.curriculum)})
        done = f"resuming after epoch {state['epoch']} ({state.get('chapter')} epoch {state.get('chapter_epoch')})"
        start = int(state["epoch"]) + 1
        if start < self.plan[-1].end:
            ch, ce = locate_epoch(self.plan, start)
            self.say(f"{done}: continuing with {ch.name} epoch {ce} of {ch.epochs}")
        else:
            self.say(f"{done}: training already complete")

    def _say_once(self, key: str, msg: str) -> None:
        if key not in self.said:
            self.said.add(key)
            self.say(msg)

    def _chapter_sources(self, ch: Chapter, ce: int, layout: BatchLayout):
        """(chapter-1 source with this epoch's occluder ramp, second source or None, both un-augmented in one set)."""
        cfg, src1 = self.cfg, self.src1
        s1 = src1.with_augment(_augment_for(cfg, _ramp(ch, ce)), int(cfg.seed))
        s2, p2 = self.src2, self.pred2
        if (layout.n_ch2 or layout.n_group) and self.src2 is None:
            a = cfg.augment
            s2 = src1.with_augment(_augment_for(cfg, float(a.fallback_occlusion_scale), True,
                                                float(a.fallback_occlusion_prob)), int(cfg.seed) + 1)
            p2 = None
            if layout.n_ch2:
                self._say_once(ch.name, f"{ch.name}: data_ch2 not given - the chapter-2 share of each batch "
                               f"({layout.n_ch2}/{layout.batch_size}) is chapter-1 data with stronger keypoint "
                               f"occlusion (prob {a.fallback_occlusion_prob}, size x{a.fallback_occlusion_scale}) "
                               "instead of junkshop renders with 3D occluders")
        pred_parts = [self.pred1]
        if s2 is not None:
            pred_parts.append(p2 if p2 is not None else s2.without_augment())
        return s1, s2, ShardSet([d for part in pred_parts for d in part.datasets])

    def _group_pool(self, ch: Chapter, ce: int, epoch: int, layout: BatchLayout, s1, s2, pred_concat):
        """(layout, pool of mined pose groups, "selected/evaluated" or ""): mining at chapter-3 epoch starts."""
        cfg = self.cfg
        group_lists = list(self.src1.group_indices().values())
        if s2 is not None and self.src2 is not None:
            group_lists += [[len(s1) + i for i in g] for g in self.src2.group_indices().values()]
        if not group_lists:
            self._say_once("nogroups", f"{ch.name}: the data has no pose groups (render with pose_groups.size>1): "
                           "the group share of each batch is filled with ordinary samples")
            return layout.without_groups(float(ch.cfg.ch1_fraction)), [], ""
        n_mined = ""
        if ce % max(1, int(cfg.hard.mine_every)) == 0 or self.pool_cache is None:
            rng = np.random.default_rng([int(cfg.seed), epoch, 7])
            sel, evaluated = _mine(self.model, pred_concat, group_lists, cfg, self.device, rng)
            self.pool_cache = sel if sel else evaluated
            n_mined = f"{len(sel)}/{len(evaluated)}"
            self.say(f"{ch.name} epoch {ce}: {len(sel)} of {len(evaluated)} evaluated pose groups disagree by > "
                     f"{cfg.hard.group_max_te_mm} mm or {cfg.hard.group_max_re_deg} deg"
                     + ("" if sel else " (none: group slots take random groups)"))
        return layout, self.pool_cache, n_mined

    def _lr(self, position: float) -> float:
        """The lr at ``position`` (chapter epochs, fractional) of the current chapter (:func:`trainers.loop.chapter_lr`)."""
        sc = self.cfg.schedule
        return chapter_lr(float(self.chapter.cfg.lr), self.chapter.epochs, position, float(sc.warmup_epochs),
                          float(sc.warmup_start), float(sc.end_factor))

    def epoch_batches(self, epoch: int, repeat: int = 0) -> EpochBatches:
        """This epoch's chapter: batch layout, sources, mined groups, and a :class:`ChapterBatchSampler` loader. Its
        streams cycle, so it makes ``min_steps_per_epoch`` batches itself and the loop asks for no ``repeat`` (an
        image drawn twice in one epoch is augmented alike).

        Example: ``method.epoch_batches(0).label  # 'ch1 1/60'``.
        """
        cfg = self.cfg
        ch, ce = locate_epoch(self.plan, epoch)
        c = ch.cfg
        layout = batch_layout(int(c.batch_size), float(c.ch1_fraction), float(c.mask_fraction),
                              float(c.saliency_fraction), float(c.group_fraction))
        s1, s2, pred_concat = self._chapter_sources(ch, ce, layout)
        sources = [s1] + ([s2] if s2 is not None else [])
        pool, self.n_mined = [], ""
        if layout.n_group:
            layout, pool, self.n_mined = self._group_pool(ch, ce, epoch, layout, s1, s2, pred_concat)
        if layout.n_ch2 == 0 and len(sources) > 1 and not layout.n_group:
            sources = sources[:1]
        for src in sources:
            src.set_epoch(epoch)
        sizes = (len(s1), len(s2) if (s2 is not None and len(sources) > 1) else 0)
        sampler = ChapterBatchSampler(layout, sizes, int(cfg.steps_per_epoch), int(cfg.seed), epoch, pool,
                                      min_batches=int(cfg.min_steps_per_epoch))
        loader = make_loader(ConcatDataset(sources), batch_size=layout.batch_size, batch_sampler=sampler,
                             num_workers=loader_workers(cfg), seed=int(cfg.seed) + epoch, persistent_workers=False)
        self.gen = torch.Generator().manual_seed(int(cfg.seed) * 1000003 + epoch)
        self.model.train()
        self.chapter, self.chapter_epoch, self.roles = ch, ce, layout.roles
        self.n_steps, self.step_index = len(sampler), 0
        self.lr_start = self.lr_now = self._lr(ce)
        return EpochBatches(loader, len(sampler), f"{ch.name} {ce + 1}/{ch.epochs}")

    def step(self, batch) -> dict:
        """:func:`train_step` at the step's lr (:func:`trainers.loop.chapter_lr`). Example: ``method.step(batch)["loss"]``."""
        self.lr_now = self._lr(self.chapter_epoch + self.step_index / self.n_steps)
        self.step_index += 1
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_now
        return {"loss": train_step(self.model, self.optimizer, batch, self.roles, self.cfg, self.device, self.gen,
                                   self.syms)}

    def end_epoch(self, epoch: int, sums: dict, steps: int) -> dict:
        """Chapter, lr at the epoch's start and end, mean loss, mined groups. Example: ``method.end_epoch(0, sums, 4)``."""
        return {"chapter": self.chapter.name, "chapter_epoch": self.chapter_epoch, "lr": self.lr_start,
                "lr_end": self.lr_now, "loss": sums["loss"] / steps if steps else float("nan"),
                "n_mined": self.n_mined}

    def validate(self) -> dict:
        """Held-out median errors and ADD(-S)@0.1d on ``val_max_items`` items. Example: ``method.validate()``."""
        return _validate(self.model, self.val_source, self.cfg, self.device, self.models_cache)

    def epoch_line(self, row: dict) -> str:
        """Example: ``'epoch 2 (ch3 0): loss 0.23351 lr 1.00e-04->1.00e-04 val median re 140.73 deg te 5247.5 mm (0.7 s)'``."""
        val = (f" val median re {row['val_median_re_deg']:.2f} deg te {row['val_median_te_mm']:.1f} mm"
               if "val_median_re_deg" in row else "")
        return (f"epoch {row['epoch']} ({row['chapter']} {row['chapter_epoch']}): loss {row['loss']:.5f} "
                f"lr {row['lr']:.2e}->{row['lr_end']:.2e}{val} ({row['seconds']:.1f} s)")

    def state(self) -> dict:
        """Network, optimiser, chapter position, model meta, object models and keypoints, config.

        Example: ``method.state()["chapter"]  # 'ch2'``.
        """
        return self.checkpoint(chapter=self.chapter.name, chapter_epoch=self.chapter_epoch,
                               curriculum=str(self.cfg.curriculum), setup=_model_meta(self.model, self.cfg),
                               plan=[(p.name, p.start, p.epochs) for p in self.plan], objects=self.objects,
                               keypoints=self.keypoints)

    def final_eval(self, checkpoint: Path, epoch: int | None) -> dict:
        """:func:`_evaluate_model` on the held-out shards of every root; ``{}`` without any. Example: see :func:`train`."""
        if self.val_source is None:
            self.say("no held-out shards (holdout=0): skipping the final evaluation")
            return {}
        info = {"checkpoint": str(checkpoint), "epoch": self.plan[-1].end - 1, "curriculum": str(self.cfg.curriculum),
                "heldout_shards": self.heldout_shards}
        return _evaluate_model(self.model, self.cfg, self.device, self.out, self.val_source, info, self.say,
                               {"objects": self.objects, "keypoints": self.keypoints})


def train(cfg) -> dict:
    """Run the curriculum of ``cfg`` (a :class:`CurriculumConfig` DictConfig) in :func:`trainers.loop.run_training`,
    resuming from ``out``.

    Example: ``train(cli.load_config(sys.modules[__name__], ["data=out/lm", "chapters.ch1.epochs=2"]))``.
    """
    return train_method(CurriculumMethod, cfg, curriculum_plan(cfg)[-1].end, METHOD)


def _evaluate_model(model, cfg, device, out: Path, source, info: dict, log, stored: dict, image_sets=None) -> dict:
    """Final / eval-mode evaluation with ``cfg.eval.crops``: GT-box crops of ``source`` (``gt_oracle``) or crops found
    by ``cfg.detector`` in the images of ``image_sets`` ``[(root, split, frames or None), ...]`` (default: ``source``'s
    frames), with the object models and keypoints that a checkpoint ``stored``.
    """
    objects, keypoints = stored.get("objects"), stored.get("keypoints")
    image_sets = image_sets or [(d.root, d.split, frames_of(d.records)) for d in source.datasets]
    crops, segment, det_size = str(cfg.eval.crops), None, None
    if crops == "detected":
        if not objects or not keypoints:
            raise TrainerUsageError("this checkpoint stores no object models / keypoints (trained before "
                                    "detector-free eval): use eval.crops=gt_oracle or retrain")
        segment, det_size = load_detector(cfg.detector, device)  # det_size: detect.size=0, the detector method's side
    summary, _, _, recs, _ = evaluate_crops(
        cfg, METHOD, out, make_estimator(model, cfg.pnp, keypoints, device), source, image_sets,
        crop_size=cfg.image_size, bbox_pad=cfg.bbox_pad, obj_ids=model.obj_ids, batch_size=int(cfg.eval.batch_size),
        objects=objects, segment=segment, detect_size=det_size, extra=info, seed=0, device=device)
    unknown = 0 if crops == "detected" else sum(1 for p in recs if not p["known"])
    if unknown:
        log(f"warning: {unknown} held-out instance(s) of objects without a model head count as misses")
    log(summary["line"])
    return summary


def network(meta: dict) -> KeypointRegressor:
    """The network a curriculum checkpoint's setup describes. Example: ``net = network(state["setup"])``."""
    return KeypointRegressor(meta["obj_ids"], meta["n_keypoints"], meta["width_mult"], meta.get("dropout", 0.0))


def run_eval(cfg, state: dict, path: Path, model: KeypointRegressor, device, out: Path) -> dict:
    """``eval`` sub-mode: evaluate the network ``model`` of the checkpoint ``state`` (read from ``path``) on the
    held-out shards of ``data`` / ``data_ch2``, writing to ``out``.

    Example: ``run_eval(cfg, state, path, restore(state, dev), dev, Path("runs/c"))`` (``python -m ... eval``).
    """
    for key in ("image_size", "crop", "bbox_pad", "keypoint_set"):
        cfg[key] = checkpoint_setup(state)[key]
    info = {"checkpoint": str(path), "epoch": state.get("epoch"), "chapter": state.get("chapter"),
            "curriculum": state.get("curriculum")}
    roots, source, image_sets = data_roots(cfg.data) + data_roots(cfg.data_ch2), None, None
    if cfg.eval.split:  # a whole BOP split (e.g. test): no synthgen file is read in detected mode
        info["split"], image_sets = str(cfg.eval.split), [(root, str(cfg.eval.split), None) for root in roots]
    else:
        source, info["shards"] = _make_source(cfg, roots, "heldout" if cfg.eval.shards is None else "chosen", None, 0)
        if source is None:
            raise TrainerUsageError("no shards to evaluate (holdout=0? name them: eval.shards=[0,1])")
    out.mkdir(parents=True, exist_ok=True)
    return _evaluate_model(model, cfg, device, out, source, info, Transcript(out / "eval.log"), state, image_sets)


main = cli.entry(__name__)

if __name__ == "__main__":
    sys.exit(main())
