"""Detector-free inference on any BOP split, shared by the trainers (see "Crops at test time" in docs/trainers.md).

:func:`detect_crops` finds each target in the letterboxed full image with a segmentation network and
crops it like a training crop (``K_crop = A @ K``); :func:`bop_images` indexes any scenewise BOP split
with no synthgen file; :func:`match_estimates` pairs GT instances with estimates for the metrics.

Example::

    images = bop_images("/data/lm", "test", targets="/data/lm/test_targets_bop19.json", obj_ids=[1])
    res = infer_images(images, segment, estimate, crop_size=128, bbox_pad=1.3, detect=DetectConfig())
"""

from __future__ import annotations

import re as _re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np
import torch
from omegaconf import OmegaConf

from synthgen.dataset import bop_io
from synthgen.dataset.bop_io import split_root
from synthgen.dataset.bop_reader import Frame, load_targets, read_shard
from synthgen.dataset.sidecar import instance_aspect
from synthgen.pose.metrics import box_iou

from .data import crop_affine, letterbox_affine, normalize_image, warp_image

__all__ = ["CROPS", "DetectConfig", "NATIVE_SIZE", "detect_side", "detect_settings", "letterbox_affine", "normalize_image", "mask_regions", "detect_crops",
           "load_detector", "bop_images", "infer_images", "match_estimates", "detection_numbers", "object_models", "object_diameters", "metric_models",
           "bop_results_name", "crops_note"]

#: ``eval.crops`` choices: found without GT (default) or from the GT box (a perfect detector).
CROPS = ("detected", "gt_oracle")


@dataclass
class DetectConfig:
    """The full-image segmentation pass of ``eval.crops=detected`` (see the module docstring).

    Example: ``DetectConfig(size=160, threshold=0.5)``.
    """

    size: int = field(default=0, metadata={"help": "side of the letterboxed full-image pass in px (0: the method's "
                                                   "default; -1: each image's longer side, no resampling)"})
    threshold: float = field(default=0.5, metadata={"help": "object probability threshold of the full-image mask"})
    min_pixels: int = field(default=4, metadata={"help": "smallest component (pixels of the full-image pass) kept"})
    merge_gap: float = field(default=0.5, metadata={
        "help": "smaller components closer to a box than this fraction of its longer side join it, so that an object "
                "whose mask breaks into pieces gets one box (0: the largest components alone)"})


def crops_note(crops: str) -> str:
    """The label every reported number carries: ``"detected crops"`` or ``"GT-oracle crops"``.

    Example: ``crops_note("gt_oracle")  # 'GT-oracle crops'``.
    """
    if crops not in CROPS:
        raise ValueError(f"eval.crops must be one of {list(CROPS)}, got {crops!r}")
    return "detected crops" if crops == "detected" else "GT-oracle crops"


def mask_regions(prob: np.ndarray, threshold: float = 0.5, max_regions: int = 1, min_pixels: int = 4,
                 merge_gap: float = 0.0) -> list[dict]:
    """The ``max_regions`` largest 8-connected components of ``prob > threshold``, largest first, each grown by the
    smaller components (its fragments) whose box lies within ``merge_gap`` x its box's longer side of its box. A
    slender or self-occluding object's mask often breaks into pieces; the largest piece alone then gives a box too
    small, and the crop's zoom a wrong depth.

    Example: ``mask_regions(np.pad(np.ones((3, 4)), 2), 0.5)[0]["box"]  # [1.5, 1.5, 5.5, 4.5]``.
    """
    prob = np.asarray(prob, np.float32)
    fg = (prob > float(threshold)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return []
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA], kind="stable") + 1
    order = order[stats[order, cv2.CC_STAT_AREA] >= int(min_pixels)]
    k = max(0, int(max_regions))
    boxes = np.column_stack([stats[:, 0], stats[:, 1], stats[:, 0] + stats[:, 2], stats[:, 1] + stats[:, 3]])
    sums = np.bincount(labels.ravel(), weights=prob.ravel(), minlength=n)
    fragments, out = list(order[k:]), []
    for seed in order[:k]:
        members = [seed] + (_fragments_near(boxes, seed, fragments, float(merge_gap)) if merge_gap > 0 else [])
        x0, y0 = boxes[members, :2].min(0)
        x1, y1 = boxes[members, 2:].max(0)
        pixels = int(stats[members, cv2.CC_STAT_AREA].sum())
        out.append({"box": [x0 - 0.5, y0 - 0.5, x1 - 0.5, y1 - 0.5], "pixels": pixels,
                    "score": float(sums[members].sum() / pixels)})
    return out


def _fragments_near(boxes: np.ndarray, seed: int, fragments: list, gap: float) -> list:
    """The components of ``fragments`` (removed from it) that join ``seed``'s box, repeatedly grown: each within
    ``gap`` x the grown box's longer side of it (``boxes``: (n, 4) x0, y0, x1, y1 of every component)."""
    box, joined = boxes[seed].astype(float), []
    while fragments:
        f = np.asarray(fragments)
        dist = np.maximum.reduce([boxes[f, 0] - box[2], box[0] - boxes[f, 2], boxes[f, 1] - box[3],
                                  box[1] - boxes[f, 3], np.zeros(len(f))])
        near = dist <= gap * max(box[2] - box[0], box[3] - box[1])
        if not near.any():
            break
        joined += f[near].tolist()
        fragments[:] = f[~near].tolist()
        box = np.concatenate([np.minimum(box[:2], boxes[f[near], :2].min(0)), np.maximum(box[2:], boxes[f[near], 2:].max(0))])
    return joined


def load_detector(path, device) -> tuple[Callable[[torch.Tensor, int], np.ndarray], int]:
    """``(segment, size)`` of a checkpoint with a segmentation head, for :func:`infer_images`: ``size`` is its
    method's side of the full-image pass when ``detect.size`` is 0 (:func:`detect_side`).

    Example: ``segment, size = load_detector("runs/ak/checkpoints/last.pt", "cpu")``.
    """
    from .registry import TrainerUsageError, checkpoint_method, method_module, read_checkpoint

    state = read_checkpoint(path, "detector")
    module = method_module(checkpoint_method(state))
    if not hasattr(module, "segmenter_from_state"):
        raise TrainerUsageError(f"detector {path} is a {module.METHOD} checkpoint, which has no segmentation head "
                                "(use an aspect_keypoints or direct_pose one)")
    return module.segmenter_from_state(state, device)


# detect.size of a pass at each image's own resolution (no resampling).
NATIVE_SIZE = -1


def detect_side(size: int, crop_size: int, image_hw) -> int:
    """The letterbox side of the full-image pass: ``size`` px; :data:`NATIVE_SIZE`: the image's longer side; 0: the
    crop size.

    Example: ``detect_side(NATIVE_SIZE, 96, (480, 640))  # 640``.
    """
    if int(size) == NATIVE_SIZE:
        return int(max(image_hw))
    return int(size) or int(crop_size)


def detect_settings(section, default_size: int) -> DetectConfig:
    """The :class:`DetectConfig` of a config's ``detect`` section, ``size`` 0 replaced by ``default_size`` (the head's
    method's choice, e.g. :func:`load_detector`'s size).

    Example: ``detect_settings(cfg.detect, 512).size  # 512 when detect.size is 0``.
    """
    values = OmegaConf.to_container(section, resolve=True) if OmegaConf.is_config(section) else dict(section)
    detect = DetectConfig(**values)
    detect.size = int(detect.size) or int(default_size)
    return detect


def detect_crops(rgb: np.ndarray, segment: Callable[[torch.Tensor], np.ndarray], crop_size: int, bbox_pad: float,
                 detect: Optional[DetectConfig] = None, max_instances: int = 1) -> dict:
    """Find up to ``max_instances`` objects in the full image and cut a training-style crop around each.

    Example: ``found = detect_crops(rgb, lambda x: predict(net, x)["prob"][0], 128, 1.3)["crops"]``.
    """
    d = detect if detect is not None else DetectConfig()
    side = detect_side(int(d.size), int(crop_size), rgb.shape[:2])
    A_lb = letterbox_affine(rgb.shape[:2], side)
    x = normalize_image(warp_image(rgb, A_lb, (side, side)))[None]
    t0 = time.perf_counter()
    prob = np.asarray(segment(x), np.float32).reshape(side, side)
    seg_ms = (time.perf_counter() - t0) * 1e3
    inv = np.linalg.inv(A_lb)
    crops = []
    for r in mask_regions(prob, float(d.threshold), int(max_instances), int(d.min_pixels), float(d.merge_gap)):
        x0, y0, x1, y1 = r["box"]
        (sx0, sy0, _), (sx1, sy1, _) = inv @ [x0, y0, 1.0], inv @ [x1, y1, 1.0]
        bbox = [sx0, sy0, sx1 - sx0, sy1 - sy0]
        A = crop_affine(bbox, None, (crop_size, crop_size), "bbox", float(bbox_pad))
        crops.append({"bbox": bbox, "A": A, "image": normalize_image(warp_image(rgb, A, (crop_size, crop_size))),
                      "score": r["score"], "pixels": r["pixels"]})
    return {"crops": crops, "seg_ms": seg_ms, "letterbox": A_lb}


def _targets_by_image(path) -> dict:
    """``{(scene_id, im_id): {obj_id: inst_count}}`` from a BOP targets file (:func:`synthgen.dataset.bop_reader.load_targets`)."""
    out: dict = {}
    for (sid, im_id, obj_id), n in load_targets(path).items():
        out.setdefault((sid, im_id), {})[obj_id] = n
    return out


def _selected_scenes(folder: Path, frames, wanted) -> tuple[list[int], dict | None]:
    """The scene ids of ``folder`` that ``frames`` and the targets keep, and ``frames`` as ``{scene: set or None}``."""
    scenes = bop_io.shard_ids(folder)
    if frames is not None:
        frames = ({int(s): {int(i) for i in ims} for s, ims in frames.items()} if isinstance(frames, Mapping)
                  else {int(s): None for s in frames})
        missing = sorted(set(frames) - set(scenes))
        if missing:
            raise FileNotFoundError(f"scene(s) {missing} not found in {folder}")
        scenes = [s for s in scenes if s in frames]
    if wanted is not None:
        scenes = [s for s in scenes if any(k[0] == s for k in wanted)]
    return scenes, frames


def _gt_instances(frame: Frame, keep_objs) -> list[dict]:
    """The frame's GT instances as :func:`bop_images` gives them (``keep_objs`` only, when not None)."""
    return [{"gt_id": g.gt_id, "obj_id": g.obj_id, "visib_fract": g.visib_fract(), "R": g.R, "t": g.t,
             "aspect": instance_aspect(g.labels), "bbox_visib": (g.info or {}).get("bbox_visib")}
            for g in frame.instances() if keep_objs is None or g.obj_id in keep_objs]


def _gt_targets(gts: list[dict], min_visib_fract: float) -> dict:
    """``{obj_id: n}`` of the GT instances visible enough to be targets (see :func:`bop_images`)."""
    tg: dict = {}
    for g in gts:
        v = g["visib_fract"]
        if (v >= min_visib_fract if min_visib_fract > 0 else v > 0):
            tg[g["obj_id"]] = tg.get(g["obj_id"], 0) + 1
    return tg


def bop_images(root, split: str = "test", targets=None, frames=None, obj_ids=None,
               min_visib_fract: float = 0.0) -> list[dict]:
    """The images of a scenewise BOP split with their targets and (when the split has them) GT poses.

    Example: ``ims = bop_images("/data/lmo", "test", targets="/data/lmo/test_targets_bop19.json")``.
    """
    root, split = split_root(Path(root), split)
    folder = Path(root) / split
    if not folder.is_dir():
        raise FileNotFoundError(f"no split folder {folder}")
    wanted = _targets_by_image(targets) if targets else None
    keep_objs = None if obj_ids is None else {int(o) for o in obj_ids}
    scenes, frames = _selected_scenes(folder, frames, wanted)
    out = []
    for sid in scenes:
        shard = bop_io.shard_dir(root, split, sid)
        for frame in read_shard(shard, require_gt=False):
            if frame.rgb is None or (frames is not None and frames[sid] is not None and frame.im_id not in frames[sid]):
                continue
            gts = _gt_instances(frame, keep_objs)
            if wanted is not None:
                tg = {o: n for o, n in wanted.get((sid, frame.im_id), {}).items() if keep_objs is None or o in keep_objs}
            elif not bop_io.scene_gt_path(shard).is_file():
                raise FileNotFoundError(f"{bop_io.scene_gt_path(shard)} missing: without GT give the targets file "
                                        "(eval.targets=PATH)")
            else:
                tg = _gt_targets(gts, min_visib_fract)
            if tg:
                out.append({"scene_id": sid, "im_id": frame.im_id, "rgb": str(frame.rgb), "K": frame.K,
                            "targets": tg, "gt": gts})
    if not out:
        raise ValueError(f"no images with targets in {folder} (targets {targets}, obj_ids {obj_ids})")
    return out


def infer_images(images: list[dict], segment: Callable[[torch.Tensor, int], np.ndarray],
                 estimate: Callable[[dict, int, int], dict], crop_size: int, bbox_pad: float,
                 detect: Optional[DetectConfig] = None, show_progress: bool = False) -> dict:
    """Detector-free estimates for every target of ``images`` (:func:`bop_images`).

    Example: ``ests = infer_images(bop_images(d, "test"), seg, est, 128, 1.3)["estimates"]``.
    """
    from .common import progress

    out, per_image = [], []
    it = progress(images, "eval", leave=False) if show_progress else images
    for n_im, im in enumerate(it):
        t0 = time.perf_counter()
        rgb = bop_io.load_rgb(im["rgb"])
        mine, seg_ms = [], 0.0
        for obj_id, n in sorted(im["targets"].items()):
            found = detect_crops(rgb, lambda x, o=obj_id: segment(x, o), crop_size, bbox_pad, detect, int(n))
            seg_ms += found["seg_ms"]
            for k, crop in enumerate(found["crops"]):
                crop = {**crop, "K": crop["A"] @ im["K"]}
                est = dict(estimate(crop, int(obj_id), n_im * 1000 + k))
                R, t = est.pop("R", None), est.pop("t", None)
                mine.append({**est, "scene_id": im["scene_id"], "im_id": im["im_id"], "obj_id": int(obj_id),
                             "R_est": R, "t_est": t, "score": float(est.get("score", 1.0)), "bbox": crop["bbox"],
                             "det_score": crop["score"]})
        wall = time.perf_counter() - t0
        for e in mine:
            e["time"] = wall
        out.extend(mine)
        per_image.append({"scene_id": im["scene_id"], "im_id": im["im_id"], "seg_ms": seg_ms, "time": wall,
                          "n_found": len(mine)})
    return {"estimates": out, "images": per_image}


def _box_match(est: dict, gt: dict) -> dict:
    """``{"box_iou": ...}`` of a detected box against the GT visible box (0: nothing found); ``{}`` without a GT box."""
    gt_box = gt.get("bbox_visib")
    if gt_box is None or gt_box[2] <= 0 or gt_box[3] <= 0:
        return {}
    # bbox_visib spans first to last pixel centre (w = x_max - x_min); a found box spans pixel edges (w = pixels)
    x, y, w, h = (float(v) for v in gt_box)
    edges = [x - 0.5, y - 0.5, w + 1.0, h + 1.0]
    return {"box_iou": box_iou(est["bbox"], edges) if est.get("bbox") is not None else 0.0}


def detection_numbers(records: list[dict]) -> dict:
    """How well the detected boxes cover the targets (records of :func:`match_estimates` that have a GT box):
    ``{"box_n", "box_iou_median", "box_iou_0.5", "box_iou_0.7"}`` (fractions of targets; a missed one counts 0);
    ``{}`` when no record has a box IoU (GT-box crops).

    Example: ``detection_numbers([{"box_iou": 0.8}, {"box_iou": 0.4}])["box_iou_0.7"]  # 0.5``.
    """
    ious = np.array([r["box_iou"] for r in records if "box_iou" in r], np.float64)
    if not len(ious):
        return {}
    return {"box_n": int(len(ious)), "box_iou_median": float(np.median(ious)),
            "box_iou_0.5": float(np.mean(ious > 0.5)), "box_iou_0.7": float(np.mean(ious > 0.7))}


def match_estimates(images: list[dict], estimates: list[dict]) -> list[dict]:
    """One metrics record per GT target instance of ``images``, paired with at most one estimate.

    Example: ``ev = evaluate_poses(match_estimates(ims, ests), models)``.
    """
    by_key: dict = {}
    for e in estimates:
        by_key.setdefault((e["scene_id"], e["im_id"], e["obj_id"]), []).append(e)
    out = []
    for im in images:
        for obj_id, n in sorted(im["targets"].items()):
            gts = [g for g in im["gt"] if g["obj_id"] == obj_id]
            if not gts:
                continue
            ests = [e for e in by_key.get((im["scene_id"], im["im_id"], obj_id), []) if e["R_est"] is not None]
            if len(gts) > 1:  # more GT than targets: the most visible ones are the targets
                gts = sorted(gts, key=lambda g: -g["visib_fract"])[:max(int(n), 1)]
            pairs = sorted((float(np.linalg.norm(np.asarray(e["t_est"]) - g["t"])), gi, ei)
                           for gi, g in enumerate(gts) for ei, e in enumerate(ests))
            used_g, used_e, match = set(), set(), {}
            for _, gi, ei in pairs:
                if gi not in used_g and ei not in used_e:
                    used_g.add(gi)
                    used_e.add(ei)
                    match[gi] = ests[ei]
            for gi, g in enumerate(gts):
                e = match.get(gi, {"R_est": None, "t_est": None, "score": 0.0, "time": None})
                out.append({**e, "scene_id": im["scene_id"], "im_id": im["im_id"], "obj_id": obj_id,
                            "R_gt": g["R"], "t_gt": g["t"], "K": im["K"], "gt_id": g["gt_id"],
                            "aspect_gt": g["aspect"], "matched": gi in match, **_box_match(e, g)})
    return out


def object_models(dataset, obj_ids, n_points: int = 1000) -> dict:
    """What evaluation needs of each object, checkpoint-safe: ``{obj_id: {"diameter", "symmetries_discrete",
    "symmetries_continuous", "points" (n, 3) float32 tensor}}`` from a :class:`trainers.data.BopShards`-like
    ``dataset`` (``models_info`` and ``model_points``).

    Example: ``state["objects"] = object_models(ds, [1, 5])``.
    """
    out = {}
    for o in obj_ids:
        info = dataset.models_info.get(int(o), {})
        out[int(o)] = {"diameter": float(info["diameter"]),
                       "symmetries_discrete": [list(map(float, np.ravel(s))) for s in info.get("symmetries_discrete", [])],
                       "symmetries_continuous": [{"axis": list(map(float, s["axis"])), "offset": list(map(float, s.get("offset", [0, 0, 0])))}
                                                 for s in info.get("symmetries_continuous", [])],
                       "points": torch.from_numpy(np.asarray(dataset.model_points(int(o), int(n_points)), np.float32))}
    return out


def object_diameters(objects: dict | None) -> dict[int, float]:
    """``{obj_id: diameter mm}`` of :func:`object_models`' table as a checkpoint stores it (empty for None).

    Example: ``object_diameters(checkpoint_setup(state).get("objects"))[3]``.
    """
    return {int(o): float(e["diameter"]) for o, e in (objects or {}).items()}


def metric_models(objects: dict) -> dict:
    """:func:`object_models`' entries → :func:`synthgen.pose.metrics.evaluate_poses` models ``{obj_id: {"pts", "diameter",
    "symmetric", "syms"}}`` (symmetries discretised as for MSSD).

    Example: ``models = metric_models(state["objects"])``.
    """
    from synthgen.pose.metrics import metric_model

    return {int(o): metric_model(np.asarray(e["points"], np.float64), e) for o, e in objects.items()}


def bop_results_name(method: str, root, split: str, crops: str) -> str:
    """BOP results file name ``METHOD-CROPS_DATASET-SPLIT.csv`` that bop_toolkit parses (no ``_`` inside a part).

    Example: ``bop_results_name("aspectkeypoints", "/data/lm", "test", "detected")  # 'aspectkeypoints-detected_lm-test.csv'``.
    """
    def part(s):
        return _re.sub(r"[^A-Za-z0-9]+", "-", str(s)).strip("-") or "x"

    dataset = Path(split_root(Path(root), split)[0]).resolve().name
    return f"{part(method)}-{part(crops)}_{part(dataset)}-{part(split)}.csv"
