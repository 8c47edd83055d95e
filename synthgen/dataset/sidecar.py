"""The sidecar labels of a shard (``synthgen_labels.json``): one schema for its writer and its readers.

:func:`synthgen.generate.annotate.annotate` builds one :class:`FrameLabels` per image (the worker adds its
``exposure``), :func:`synthgen.dataset.shards.finalize_shard` stores them keyed by im_id in the shard's sidecar
(:func:`synthgen.dataset.shards.sidecar_path`), and every reader (``synthgen inspect``, ``synthgen export-wds``,
the trainers' datasets and evaluation) gets them with :func:`read_sidecar` (through
:mod:`synthgen.dataset.bop_reader`, as each frame's ``labels``) and reads them with the accessors below.
An entry holds only what the :class:`FrameLabels` keys name; the types are plain JSON values (dicts
and lists), so an entry is exported exactly as it was written.

Example::

    labels = read_sidecar("out/lm/train_pbr/000000")
    aspect = instance_aspect(instances_by_gt_id(labels.get(0))[0])
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

from synthgen.dataset import bop_io
from synthgen.dataset.shards import sidecar_path

__all__ = ["KeypointLabels", "InstanceLabels", "PoseGroup", "SupportLabels", "FrameLabels", "NO_ASPECT",
           "read_sidecar", "instances_by_gt_id", "instance_aspect", "keypoint_sets", "pose_group", "support"]

NO_ASPECT = -1  # what instance_aspect gives an instance without an aspect label


class KeypointLabels(TypedDict):
    """One keypoint set of one instance: 2D projections (px, ``[[u, v], ...]``) and visibility (inside mask_visib)."""

    uv: list
    visible: list


class InstanceLabels(TypedDict):
    """The labels of one annotation: its ``gt_id`` in scene_gt, ``obj_id``, aspect id and keypoint sets by name."""

    gt_id: int
    obj_id: int
    aspect: int
    keypoints: dict  # set name -> KeypointLabels


class PoseGroup(TypedDict, total=False):
    """A frame's pose group: ``id``, ``member`` (0: the reference view), ``size`` and the member's motion."""

    id: int
    member: int
    size: int
    rotation_deg: float
    translation_mm: list


class SupportLabels(TypedDict):
    """The support a physics frame's targets had to stay on, and what settling them took (tabletop).

    Rule: a target is on the support when the centre of its posed bounding box is above ``z_mm`` and inside
    ``top``. Bodies are dropped at most ``drop_radius_mm`` from the top's centre and at least ``margin_mm`` plus
    their own radius inside its edge. While a drop leaves a target off the support, the same bodies are
    re-dropped from fresh start poses drawn from ``seed`` (the arrangement's own random stream), at most
    ``max_drops`` drops in all, and the first drop with the fewest targets off is kept.
    """

    top: list  # [x_min, y_min, x_max, y_max] of the table top, mm, world frame
    z_mm: float  # height of the top
    margin_mm: float  # least distance of a dropped body (plus its radius) from the top's edge
    drop_radius_mm: float  # largest distance of a dropped body from the top's centre (scene.drop_radius_mm)
    max_drops: int  # the planned drop and its re-drops, in all (scene.max_drops)
    seed: int  # of the re-drops' start poses
    drops: int  # drops settled: 1 when the planned drop kept every target on the support
    off_support: int  # targets that left the support in the drop kept: 0 unless every drop lost one


class FrameLabels(TypedDict, total=False):
    """One image's sidecar entry; ``pose_group``, ``props``, ``textures``, ``world``, ``support`` and ``instances``
    are optional."""

    view: dict  # camera view sampled for the frame (distance, elevation, azimuth, inplane, ...)
    background_rgb: list
    ambient: float
    lights: list
    materials: list  # per gt_id: hue/saturation/value/roughness/specular
    layout: int  # which procedural interior (scene.layouts) the frame is in; 0 otherwise
    pose_group: PoseGroup
    props: list  # shape, obj_id, scale, R, t, role of every prop that is not the scene itself
    textures: dict  # {"props": [texture per prop], "layout": ...} with materials.textures_dir
    world: dict  # the HDRI, its rotation and strength with lights.hdri_dir
    support: SupportLabels  # physics scenes (tabletop): the support rule and what settling took
    instances: list  # InstanceLabels, with labels.enabled
    exposure: float


def read_sidecar(shard_dir) -> dict[int, FrameLabels]:
    """The sidecar entries of a shard folder by im_id; ``{}`` when it has none (any BOP dataset).

    Raises ``ValueError`` naming the file when it is not JSON or not an object keyed by im_id.

    Example: ``read_sidecar("out/lm/train_pbr/000000")[0]["view"]["azimuth"]``.
    """
    path = sidecar_path(Path(shard_dir))
    if not path.is_file():
        return {}
    try:
        data = bop_io.load_json(path)
    except (OSError, ValueError) as exc:
        raise bop_io.DatasetError(f"{path}: cannot parse JSON: {exc}") from exc
    if not isinstance(data, dict) or not all(k.isdigit() for k in data):
        raise bop_io.DatasetError(f"{path}: expected a JSON object keyed by im_id")
    return {int(k): v for k, v in data.items()}


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def instances_by_gt_id(entry: FrameLabels | None) -> dict[int, InstanceLabels]:
    """The instance labels of one entry by ``gt_id``; ``{}`` for no entry or one without labels.

    Example: ``instances_by_gt_id(read_sidecar(shard).get(0)).get(0, {}).get("aspect")``.
    """
    instances = entry.get("instances") if isinstance(entry, dict) else None
    if not isinstance(instances, list):
        return {}
    return {inst["gt_id"]: inst for inst in instances if isinstance(inst, dict) and _is_int(inst.get("gt_id"))}


def instance_aspect(instance: InstanceLabels | None) -> int:
    """The aspect id of an instance's labels, :data:`NO_ASPECT` when it has none.

    Example: ``instance_aspect(instances_by_gt_id(entry).get(gt_id))  # 11, or -1``.
    """
    aspect = instance.get("aspect") if isinstance(instance, dict) else None
    return int(aspect) if _is_int(aspect) else NO_ASPECT


def keypoint_sets(instance: InstanceLabels | None) -> dict[str, KeypointLabels]:
    """The keypoint sets of an instance's labels by name (``{}`` without any).

    Example: ``keypoint_sets(inst).get("fps8", {}).get("uv")``.
    """
    sets = instance.get("keypoints") if isinstance(instance, dict) else None
    if not isinstance(sets, dict):
        return {}
    return {name: kps for name, kps in sets.items() if isinstance(kps, dict)}


def support(entry: FrameLabels | None) -> SupportLabels | None:
    """The support rule of one entry and what settling its physics took, or None (no physics, or no entry).

    Example: ``support(read_sidecar(shard).get(0))["drops"]  # 1: the planned drop kept every target on the table``.
    """
    rule = entry.get("support") if isinstance(entry, dict) else None
    return rule if isinstance(rule, dict) and _is_int(rule.get("drops")) else None


def pose_group(entry: FrameLabels | None) -> PoseGroup | None:
    """The pose group of one entry, or None when the frame is in none (or has no entry).

    Example: ``pose_group(read_sidecar(shard).get(3))["id"]``.
    """
    group = entry.get("pose_group") if isinstance(entry, dict) else None
    return group if isinstance(group, dict) and _is_int(group.get("id")) else None
