"""The training loop of every trainer: run folder, resume, epochs, steps, CSV log, checkpoints, evaluation.

A method supplies a :class:`TrainingMethod` (its network, loss and batches); :func:`run_training` builds it
(restored from ``out/checkpoints`` with ``resume``), runs each epoch's steps, validates every ``val_every``
epochs, saves a checkpoint and a ``log.csv`` row per epoch, then returns :meth:`TrainingMethod.final_eval`.
The run folder is described in docs/trainers.md.

Example: ``summary = train_method(DirectPoseMethod, cfg, int(cfg.epochs), "direct_pose")``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Protocol

import torch
from omegaconf import OmegaConf

from .common import Checkpointer, CsvLog, progress, seed_everything, select_device
from .registry import TrainerUsageError

__all__ = ["EpochBatches", "LoopSettings", "MethodBase", "TrainingMethod", "Transcript", "prepare_run", "eval_folder", "run_epoch",
           "run_training", "cosine_lr", "chapter_lr", "augment_epoch", "epoch_steps"]

# Pass ``repeat`` of an epoch draws its augmentation as epoch ``epoch + repeat * REPEAT_EPOCH_STRIDE``: a fresh draw
# that no real epoch of a run (< 65,536 epochs) shares; pass 0 is the epoch itself.
REPEAT_EPOCH_STRIDE = 1 << 16


def augment_epoch(epoch: int, repeat: int = 0) -> int:
    """The augmentation epoch of pass ``repeat`` over the training set within ``epoch`` (see ``min_steps_per_epoch``).

    Example: ``augment_epoch(3)  # 3``; ``augment_epoch(3, 1)  # 65539``.
    """
    return int(epoch) + int(repeat) * REPEAT_EPOCH_STRIDE


def epoch_steps(pass_steps: int, min_steps: int = 0, cap: int = 0) -> int:
    """Steps of one epoch whose pass over the training set makes ``pass_steps``: at least ``min_steps`` (passing over
    the set again when it is smaller), at most ``cap`` (0: no cap).

    Example: ``epoch_steps(38, min_steps=62)  # 62``; ``epoch_steps(62, cap=40)  # 40``.
    """
    n = max(int(pass_steps), int(min_steps))
    return n if cap <= 0 else min(n, int(cap))


def cosine_lr(lr: float, epochs: int, epoch: int, end_factor: float, cosine: bool = True) -> float:
    """The learning rate of ``epoch`` of ``epochs``: a half cosine from ``lr`` at epoch 0 to ``end_factor x lr`` at
    the last one (``lr`` itself when not ``cosine``). A function of the epoch, so a resumed run gets the same.

    Example: ``cosine_lr(1e-3, 11, 10, 0.1)  # 1e-4``.
    """
    if not cosine or epochs <= 1:
        return float(lr)
    frac = min(max(epoch / (epochs - 1), 0.0), 1.0)
    return float(lr) * (end_factor + (1.0 - end_factor) * 0.5 * (1.0 + math.cos(math.pi * frac)))


def chapter_lr(base_lr: float, epochs: float, position: float, warmup_epochs: float = 1.0,
               warmup_start: float = 0.1, end_factor: float = 0.5) -> float:
    """Learning rate at ``position`` (epochs since the chapter start, fractional) of a chapter of ``epochs``.

    Example: ``chapter_lr(0.001, 60, 0.0)  # 1e-4``; ``chapter_lr(0.001, 60, 60)  # 5e-4``.
    """
    position = max(0.0, float(position))
    if warmup_epochs > 0 and position < warmup_epochs:
        return base_lr * (warmup_start + (1.0 - warmup_start) * position / warmup_epochs)
    span = float(epochs) - float(warmup_epochs)
    if span <= 0:
        return base_lr
    frac = min(1.0, (position - warmup_epochs) / span)
    return base_lr * end_factor ** frac


@dataclass
class EpochBatches:
    """One epoch of a method: its ``batches`` (an iterable, e.g. a DataLoader), how many ``steps`` it
    makes at most, and the progress bar's ``label``.

    Example: ``EpochBatches(loader, len(loader), f"epoch {epoch + 1}/{epochs}")``.
    """

    batches: Iterable
    steps: int
    label: str


@dataclass
class LoopSettings:
    """What :func:`run_training` needs besides the method: the run folder and the loop's config keys.

    Example: ``LoopSettings(out=Path("runs/dp"), epochs=2, progress=False)``.
    """

    out: Path
    epochs: int
    resume: bool = True
    keep_checkpoints: int = 3
    progress: bool = True
    steps_per_epoch: int = 0
    min_steps_per_epoch: int = 0
    val_every: int = 0

    @classmethod
    def from_config(cls, cfg, epochs: int, default_out: str = "runs/train") -> "LoopSettings":
        """The loop's keys of a trainer config (``val_every`` 0 when the config has none); ``out`` empty:
        ``default_out``.

        Example: ``LoopSettings.from_config(cfg, epochs=int(cfg.epochs), default_out="runs/aspect_keypoints")``.
        """
        return cls(out=Path(cfg.out or default_out), epochs=int(epochs), resume=bool(cfg.resume),
                   keep_checkpoints=int(cfg.keep_checkpoints), progress=bool(cfg.progress),
                   steps_per_epoch=int(cfg.steps_per_epoch), min_steps_per_epoch=int(cfg.min_steps_per_epoch),
                   val_every=int(cfg.get("val_every", 0)))


class TrainingMethod(Protocol):
    """What a method supplies to :func:`run_training` (the loop calls these in this order).

    Example: ``class DirectPose: log_fields = ("loss", "lr"); def build(self, state): ...`` (see
    :class:`trainers.direct_pose.DirectPoseMethod`).
    """

    log_fields: tuple

    def build(self, state: dict | None) -> None:
        """Make datasets, network and optimiser; restore ``state`` (a checkpoint) when not None, or raise
        when it belongs to another network. Example: ``method.build(None)``.
        """

    def epoch_batches(self, epoch: int, repeat: int = 0) -> EpochBatches:
        """Seed the data for ``epoch`` and return its batches; ``repeat`` > 0: another pass within the epoch (when
        ``min_steps_per_epoch`` exceeds one pass), augmented as :func:`augment_epoch` says and shuffled anew, the
        epoch's schedule unchanged. Example: ``method.epoch_batches(0).steps``.
        """

    def step(self, batch) -> dict:
        """One optimisation step; float values to sum over the epoch, ``"loss"`` among them.
        Example: ``method.step(batch)["loss"]``.
        """

    def end_epoch(self, epoch: int, sums: dict, steps: int) -> dict:
        """The method's ``log.csv`` columns from the epoch's summed step values (lr schedules step here).
        Example: ``method.end_epoch(0, {"loss": 4.2}, 2)  # {"loss": 2.1, ...}``.
        """

    def validate(self) -> dict:
        """Held-out numbers for the log row (``{}`` when the method has none). Example: ``method.validate()``."""

    def epoch_line(self, row: dict) -> str:
        """The line printed after an epoch. Example: ``method.epoch_line(row)  # 'epoch 0: loss 2.1000 ...'``."""

    def state(self) -> dict:
        """What a checkpoint stores (tensors, numbers, strings and lists / dicts of them).
        Example: ``method.state()["model"]``.
        """

    def final_eval(self, checkpoint: Path, epoch: int | None) -> dict:
        """Evaluate after training (``checkpoint`` holds the last ``epoch``); returns the summary.
        Example: ``method.final_eval(Path("runs/dp/checkpoints/last.pt"), 9)``.
        """


class MethodBase:
    """What every :class:`TrainingMethod` shares: ``cfg``, ``device``, the run folder ``out``, ``say`` (print and
    log a line), no per-epoch validation, and the checkpoint's frame: the method name, the training state of
    ``model``, ``optimizer`` and (when the method has one) ``sched``, and the config around the method's parts.

    Example: ``class DirectPoseMethod(MethodBase): METHOD = "direct_pose"; log_fields = ("loss",) ...``.
    """

    METHOD = ""
    sched = None

    def __init__(self, cfg, device, out: Path, say=print):
        self.cfg, self.device, self.out, self.say = cfg, device, Path(out), say

    def validate(self) -> dict:
        """No held-out numbers in the log row. Example: ``method.validate()  # {}``."""
        return {}

    def checkpoint(self, **parts) -> dict:
        """A checkpoint's state: ``{"method", "model", "optim"[, "sched"], **parts, "config"}``.

        Example: ``self.checkpoint(setup=self.setup)``.
        """
        training = {"model": self.model.state_dict(), "optim": self.optimizer.state_dict(),
                    **({} if self.sched is None else {"sched": self.sched.state_dict()})}
        return {"method": self.METHOD, **training, **parts, "config": OmegaConf.to_container(self.cfg, resolve=True)}

    def resume(self, state: dict, saved: dict | None = None, current: dict | None = None) -> None:
        """Continue from the checkpoint ``state`` (:meth:`checkpoint`'s): load its network, optimiser and lr schedule,
        after refusing in one line a checkpoint whose ``saved`` settings (those that fix the network and the run)
        differ from this run's ``current`` ones.

        Example: ``self.resume(state, checkpoint_setup(state), self.setup)``.
        """
        saved, current = saved or {}, current or {}
        differ = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
        if differ:
            key = differ[0]
            raise TrainerUsageError(f"{self.out / 'checkpoints'} holds a checkpoint of another network or run ({key} "
                                    f"{saved.get(key)!r}, this run {current.get(key)!r}); use another out= or "
                                    "resume=false")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optim"])
        if self.sched is not None:
            self.sched.load_state_dict(state["sched"])


class Transcript:
    """Print a line and append it, time-stamped, to ``path`` (e.g. ``out/train.log``); ``path`` None only prints.

    Example: ``say = Transcript(Path("runs/dp/train.log")); say("epoch 0: loss 1.0")``.
    """

    def __init__(self, path: Path | None, quiet: bool = False):
        self.path, self.quiet = path, quiet

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(msg, flush=True)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(time.strftime("%Y-%m-%d %H:%M:%S ") + msg + "\n")


def prepare_run(cfg) -> torch.device:
    """Seed everything with ``cfg.seed``, set ``cfg.threads`` torch CPU threads (0: torch's default) and
    return the device of ``cfg.device`` (:func:`trainers.common.select_device`).

    Example: ``device = prepare_run(cfg)``.
    """
    seed_everything(int(cfg.seed))
    if int(cfg.threads) > 0:
        torch.set_num_threads(int(cfg.threads))
    return select_device(str(cfg.device))


def eval_folder(out: str, checkpoint) -> Path:
    """Where ``eval`` writes: ``out`` when given, else the run folder of ``checkpoint`` (``RUN/checkpoints/x.pt``
    → ``RUN``; any other file → its folder).

    Example: ``eval_folder("", "runs/ak/checkpoints/last.pt")  # PosixPath('runs/ak')``.
    """
    if out:
        return Path(out)
    path = Path(checkpoint)
    return path.parent.parent if path.parent.name == "checkpoints" else path.parent


def run_epoch(method: TrainingMethod, epoch: int, settings: LoopSettings) -> dict:
    """Train ``method`` for one epoch and return its ``log.csv`` row (validation included when due). The epoch makes
    :func:`epoch_steps` steps: passes over the training set until ``settings.min_steps_per_epoch``, cut at
    ``settings.steps_per_epoch``.

    Example: ``row = run_epoch(method, 0, LoopSettings(out=Path("runs/x"), epochs=1))``.
    """
    t0 = time.perf_counter()
    plan = method.epoch_batches(epoch)
    n = epoch_steps(plan.steps, settings.min_steps_per_epoch, settings.steps_per_epoch)
    sums: dict = {}
    steps = repeat = 0
    while True:
        before = steps
        steps = _run_pass(method, plan, n, steps, sums, epoch, settings.progress)
        if steps >= n or steps == before or settings.min_steps_per_epoch <= 0:
            break
        repeat += 1
        plan = method.epoch_batches(epoch, repeat)
    row = {"epoch": epoch, **method.end_epoch(epoch, sums, steps)}
    if settings.val_every > 0 and ((epoch + 1) % settings.val_every == 0 or epoch + 1 == settings.epochs):
        row.update(method.validate())
    row.update(steps=steps, seconds=time.perf_counter() - t0)
    return row


def _run_pass(method: TrainingMethod, plan: EpochBatches, n: int, steps: int, sums: dict, epoch: int,
              show: bool) -> int:
    """One pass over ``plan``'s batches, stopping at ``n`` steps of the epoch; adds the step values to ``sums`` and
    returns the epoch's steps so far."""
    # The bar wraps the loader itself and a pass that is not cut runs the loader to its end: both draw from the
    # loader's generator, so the shuffle of later epochs depends on them.
    cut = n - steps < plan.steps
    bar = progress(plan.batches, plan.label, total=min(plan.steps, n - steps), disable=not show, leave=False)
    for batch in bar:
        terms = method.step(batch)
        if not math.isfinite(terms["loss"]):
            raise FloatingPointError(f"non-finite loss at epoch {epoch} step {steps}: {terms}")
        for key, value in terms.items():
            sums[key] = sums.get(key, 0.0) + value
        steps += 1
        if show:
            bar.set_postfix(loss=f"{sums['loss'] / steps:.4f}")
        if steps >= n and cut:
            break
    bar.close()
    return steps


def run_training(method: TrainingMethod, settings: LoopSettings, say=print) -> dict:
    """Build ``method`` (resumed from ``settings.out/checkpoints`` when ``settings.resume``), train it to
    ``settings.epochs`` with a checkpoint, a ``log.csv`` row and a ``say`` line per epoch, then return its
    :meth:`TrainingMethod.final_eval`.

    Example: ``summary = run_training(DirectPoseMethod(cfg, device, say), LoopSettings.from_config(cfg, 2), say)``.
    """
    settings.out.mkdir(parents=True, exist_ok=True)
    ckpt = Checkpointer(settings.out / "checkpoints", keep=settings.keep_checkpoints)
    state = ckpt.load_latest() if settings.resume else None
    method.build(state)
    last_epoch = None if state is None else int(state["epoch"])
    start = 0 if last_epoch is None else last_epoch + 1
    log = CsvLog(settings.out / "log.csv", ["epoch", *method.log_fields, "steps", "seconds"])
    log.drop_after(start - 1)
    if state is not None:
        say(f"resuming from {ckpt.folder} (epoch {last_epoch})")
    for epoch in range(start, settings.epochs):
        row = run_epoch(method, epoch, settings)
        ckpt.save(method.state(), epoch)
        log.log(row)
        say(method.epoch_line(row))
        last_epoch = epoch
    return method.final_eval(ckpt.last_path, last_epoch)


def train_method(method_class, cfg, epochs: int, name: str) -> dict:
    """Seed (:func:`prepare_run`), then :func:`run_training` of ``method_class(cfg, device, out, say)`` for
    ``epochs`` epochs in ``cfg.out`` (default ``runs/NAME``), its lines also in ``out/train.log``.

    Example: ``train_method(DirectPoseMethod, cfg, int(cfg.epochs), "direct_pose")``.
    """
    device = prepare_run(cfg)
    settings = LoopSettings.from_config(cfg, int(epochs), default_out=f"runs/{name}")
    say = Transcript(settings.out / "train.log")
    return run_training(method_class(cfg, device, settings.out, say), settings, say)
