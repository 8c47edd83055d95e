"""BOP test targets (``test_targets_bop19.json``) of a scenewise split (pure Python, no bpy).

A target is one (scene, image, object) with the number of its instances that are visible enough, as
bop_toolkit's ``scripts/enumerate_test_targets.py`` makes BOP's own files: an object is a target of an
image when at least one of its GT instances has ``visib_fract >= min_visib_fract`` (BOP: 0.1), and
``inst_count`` counts those instances. bop_toolkit's ``eval_bop19_pose.py`` (``visib_gt_min=-1``) then
scores, per target, the ``inst_count`` most visible GT instances. The file is a list of
``{"im_id", "inst_count", "obj_id", "scene_id"}`` sorted by (scene_id, im_id, obj_id), at the dataset
root (:func:`synthgen.dataset.bop_io.targets_path`), read back by
:func:`synthgen.dataset.bop_reader.load_targets`.

Example::

    summary = export_targets("out/lm", split="train_pbr")
    load_targets(summary["out"])  # {(0, 0, 1): 1, ...}
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

from synthgen.dataset import bop_io
from synthgen.dataset.bop_io import DatasetError
from synthgen.dataset.bop_reader import Frame, GtInstance, read_split

__all__ = ["VISIB_GT_MIN", "visible_instances", "frame_targets", "split_targets", "export_targets"]

#: BOP 2019+'s least visible fraction of a target instance (``enumerate_test_targets.py`` ``min_visib_fract``).
VISIB_GT_MIN = 0.1


def visible_instances(instances: list[GtInstance], min_visib_fract: float = VISIB_GT_MIN) -> list[GtInstance]:
    """The instances whose gt_info ``visib_fract`` is at least ``min_visib_fract`` (an instance without
    gt_info counts as fully visible).

    Example: ``[g.gt_id for g in visible_instances(frame.instances())]``.
    """
    return [g for g in instances if g.visib_fract() >= min_visib_fract]


def frame_targets(frame: Frame, min_visib_fract: float = VISIB_GT_MIN) -> list[dict]:
    """The targets of one image: one ``{"im_id", "inst_count", "obj_id", "scene_id"}`` per object with a
    visible enough instance, by obj_id.

    Example: ``frame_targets(frame)  # [{"im_id": 3, "inst_count": 2, "obj_id": 5, "scene_id": 0}]``.
    """
    counts = Counter(g.obj_id for g in visible_instances(frame.instances(), min_visib_fract))
    return [{"im_id": frame.im_id, "inst_count": n, "obj_id": obj_id, "scene_id": frame.scene_id}
            for obj_id, n in sorted(counts.items())]


def split_targets(root, split: str, min_visib_fract: float = VISIB_GT_MIN) -> tuple[list[dict], list[Frame]]:
    """The targets of every image of ``root/split`` (sorted by scene_id, im_id, obj_id) and the frames read.

    Raises :class:`DatasetError` (one line) for a fraction outside [0, 1] and the reader's
    :class:`synthgen.dataset.bop_reader.BopFileError` for a missing or malformed split; scene_gt_info.json
    is required unless ``min_visib_fract`` is 0.

    Example: ``targets, frames = split_targets("out/lm", "train_pbr")``.
    """
    if not 0.0 <= float(min_visib_fract) <= 1.0:
        raise DatasetError(f"min_visib_fract must lie in [0, 1], got {min_visib_fract}")
    frames = read_split(root, split, require_gt_info=min_visib_fract > 0)
    return [t for f in frames for t in frame_targets(f, min_visib_fract)], frames


def export_targets(root, split: str, min_visib_fract: float = VISIB_GT_MIN, out=None) -> dict:
    """Write the BOP targets of ``root/split`` to ``out`` (default: ``root/test_targets_bop19.json``).

    Nothing is written when the split cannot be read. Returns ``{"out", "split", "targets", "instances",
    "images", "left_out", "seconds"}``: ``instances`` the sum of ``inst_count``, ``left_out`` the GT
    instances below ``min_visib_fract``.

    Example: ``export_targets("out/lm", "train_pbr", min_visib_fract=0.1)["targets"]``.
    """
    start = time.perf_counter()
    root = Path(root)
    targets, frames = split_targets(root, split, min_visib_fract)
    out = Path(out) if out is not None else bop_io.targets_path(root)
    bop_io.save_json(out, targets)
    instances = sum(t["inst_count"] for t in targets)
    return {"out": out, "split": split, "targets": len(targets), "instances": instances, "images": len(frames),
            "left_out": sum(len(f.gt) for f in frames) - instances, "seconds": time.perf_counter() - start}
