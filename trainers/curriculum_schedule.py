"""The curriculum's plan and batch composition (thesis chapter 5): which chapter each epoch belongs to, and
what each position of a batch holds (chapter-1 or chapter-2 data, masked, saliency-occluded or from a pose group).

Plain Python and numpy; :class:`ChapterBatchSampler` is a torch ``Sampler`` over ``ConcatDataset([ch1, ch2])``.
:mod:`trainers.curriculum` trains with them and :mod:`trainers.configs.curriculum` checks a plan before anything
is read.

Example: ``[c.name for c in curriculum_plan(cfg)]  # ['ch1', 'ch2', 'ch3']``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch.utils.data import Sampler

__all__ = ["Chapter", "curriculum_plan", "locate_epoch", "BatchLayout", "batch_layout", "ChapterBatchSampler"]


@dataclass
class Chapter:
    """A chapter of the plan: name, its settings, first global epoch, number of epochs.

    Example: ``Chapter("ch2", cfg.chapters.ch2, start=60, epochs=80).end  # 140``.
    """

    name: str
    cfg: Any
    start: int
    epochs: int

    @property
    def end(self) -> int:
        """First global epoch after the chapter. Example: ``plan[0].end  # 60``."""
        return self.start + self.epochs


def curriculum_plan(cfg) -> list[Chapter]:
    """The chapters of ``cfg.curriculum``: ``chapters`` → ch1, ch2, ch3 (those with epochs > 0) in
    order; ``mixed`` → one chapter of ``mixed.epochs`` (0: ch1 + ch2 + ch3 epochs).

    Example: ``[(c.name, c.start, c.epochs) for c in curriculum_plan(cfg)]``
    → ``[('ch1', 0, 60), ('ch2', 60, 80), ('ch3', 140, 60)]``.
    """
    mode = str(cfg.curriculum)
    chs = [("ch1", cfg.chapters.ch1), ("ch2", cfg.chapters.ch2), ("ch3", cfg.chapters.ch3)]
    plan, start = [], 0
    if mode == "chapters":
        for name, c in chs:
            if int(c.epochs) > 0:
                plan.append(Chapter(name, c, start, int(c.epochs)))
                start += int(c.epochs)
    elif mode == "mixed":
        n = int(cfg.mixed.epochs) or sum(int(c.epochs) for _, c in chs)
        if n > 0:
            plan.append(Chapter("mixed", cfg.mixed, 0, n))
    else:
        raise ValueError(f"curriculum must be 'chapters' or 'mixed', got {mode!r}")
    if not plan:
        raise ValueError("curriculum: every chapter has 0 epochs")
    return plan


def locate_epoch(plan: list[Chapter], epoch: int) -> tuple[Chapter, int]:
    """``(chapter, epoch within it)`` of global ``epoch``. Example: ``locate_epoch(plan, 61)  # (ch2, 1)``."""
    for ch in plan:
        if ch.start <= epoch < ch.end:
            return ch, epoch - ch.start
    raise IndexError(f"epoch {epoch} is past the curriculum ({plan[-1].end} epochs)")


def _apportion(total: int, weights) -> list[int]:
    """Split ``total`` into integers proportional to ``weights`` (largest remainder, ties to the first)."""
    w = np.clip(np.asarray(weights, float), 0.0, None)
    if total <= 0 or w.sum() <= 0:
        return [0] * len(w)
    exact = total * w / w.sum()
    out = np.floor(exact + 1e-9).astype(int)
    rest = total - int(out.sum())
    order = sorted(range(len(w)), key=lambda i: (-(exact[i] - out[i]), i))
    for i in order[:rest]:
        out[i] += 1
    return [int(v) for v in out]


@dataclass
class BatchLayout:
    """Positional roles of one batch and how many non-group slots come from each source.

    Example: ``lay = batch_layout(32, 0.5, 1/3, 1/3, 1/3); lay.count("group"), lay.n_ch1  # (10, 11)``.
    """

    roles: list
    n_ch1: int
    n_ch2: int

    @property
    def batch_size(self) -> int:
        """Example: ``batch_layout(16).batch_size  # 16``."""
        return len(self.roles)

    @property
    def n_group(self) -> int:
        """Group positions. Example: ``batch_layout(30, 0.5, 0, 0, 1/3).n_group  # 10``."""
        return self.roles.count("group")

    def count(self, role: str) -> int:
        """Positions with ``role``. Example: ``lay.count("saliency")``."""
        return self.roles.count(role)

    def without_groups(self, ch1_fraction: float) -> "BatchLayout":
        """The same layout with group slots turned into plain ones (no pose groups available).

        Example: ``lay.without_groups(0.5).n_group  # 0``.
        """
        roles = ["plain" if r == "group" else r for r in self.roles]
        n1, n2 = _apportion(len(roles), [ch1_fraction, 1.0 - ch1_fraction])
        return BatchLayout(roles, n1, n2)


def batch_layout(batch_size: int, ch1_fraction: float = 1.0, mask_fraction: float = 0.0,
                 saliency_fraction: float = 0.0, group_fraction: float = 0.0) -> BatchLayout:
    """Batch composition: role counts by largest remainder, then the sources of the non-group slots.

    Example: ``batch_layout(32, 0.5)  # 32 plain, n_ch1=16, n_ch2=16``;
    ``batch_layout(30, 0.5, 1/3, 1/3, 1/3)  # 10 mask, 10 saliency, 10 group; n_ch1=n_ch2=10``.
    """
    B = int(batch_size)
    if B < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    fr = [float(mask_fraction), float(saliency_fraction), float(group_fraction)]
    if any(f < 0 for f in fr) or sum(fr) > 1 + 1e-9:
        raise ValueError(f"role fractions must be >= 0 and sum to <= 1, got {fr}")
    if not 0.0 <= float(ch1_fraction) <= 1.0:
        raise ValueError(f"ch1_fraction must be in [0, 1], got {ch1_fraction}")
    n_mask, n_sal, n_plain, n_group = _apportion(B, [fr[0], fr[1], max(0.0, 1.0 - sum(fr)), fr[2]])
    roles = ["mask"] * n_mask + ["saliency"] * n_sal + ["plain"] * n_plain + ["group"] * n_group
    n1, n2 = _apportion(B - n_group, [float(ch1_fraction), 1.0 - float(ch1_fraction)])
    return BatchLayout(roles, n1, n2)


def _cycle(rng: np.random.Generator, n: int):
    """Endless sampling without replacement from ``range(n)``: a new permutation after each pass."""
    while True:
        yield from rng.permutation(n).tolist()


class ChapterBatchSampler(Sampler):
    """Batches of indices into ``ConcatDataset([chapter-1 data, chapter-2 data])`` following a :class:`BatchLayout`.

    Example::

        layout = batch_layout(32, ch1_fraction=0.5)
        sampler = ChapterBatchSampler(layout, sizes=(len(ds1), len(ds2)), seed=0, epoch=3)
        loader = make_loader(ConcatDataset([ds1, ds2]), 32, batch_sampler=sampler)
    """

    def __init__(self, layout: BatchLayout, sizes, n_batches: int = 0, seed: int = 0, epoch: int = 0,
                 group_pool=None, min_batches: int = 0):
        self.layout = layout
        self.sizes = (int(sizes[0]), int(sizes[1]) if len(sizes) > 1 else 0)
        self.seed, self.epoch = int(seed), int(epoch)
        self.group_pool = [list(g) for g in (group_pool or []) if len(g)]
        for need, have, name in ((layout.n_ch1, self.sizes[0], "chapter-1"),
                                 (layout.n_ch2, self.sizes[1], "chapter-2")):
            if need and not have:
                raise ValueError(f"ChapterBatchSampler: the layout takes {need} {name} samples per batch "
                                 "but that source is empty")
        if layout.n_group and not self.group_pool:
            raise ValueError("ChapterBatchSampler: group slots but an empty group_pool (use layout.without_groups)")
        if int(n_batches) <= 0:
            counts = [math.ceil(s / n) for s, n in zip(self.sizes, (layout.n_ch1, layout.n_ch2)) if n > 0]
            n_pool = sum(len(g) for g in self.group_pool)
            n_batches = max(counts) if counts else max(1, math.ceil(n_pool / max(1, layout.n_group)))
            n_batches = max(n_batches, int(min_batches))
        self.n_batches = int(n_batches)

    def __len__(self) -> int:
        return self.n_batches

    def __iter__(self):
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, self.epoch & 0xFFFFFFFF, 0xC0FFEE])
        streams = [_cycle(rng, n) if n else None for n in self.sizes]
        offsets = (0, self.sizes[0])
        lay = self.layout
        for _ in range(self.n_batches):
            srcs = np.array([0] * lay.n_ch1 + [1] * lay.n_ch2)
            rng.shuffle(srcs)
            it = iter(srcs.tolist())
            batch = []
            for role in lay.roles:
                if role == "group":
                    g = self.group_pool[int(rng.integers(len(self.group_pool)))]
                    batch.append(int(g[int(rng.integers(len(g)))]))
                else:
                    s = next(it)
                    batch.append(offsets[s] + next(streams[s]))
            yield batch
