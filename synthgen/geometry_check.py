"""Ground truth against independent geometry: each instance's ``mask/`` against the silhouette that its
``scene_gt`` pose gives the ``models/`` mesh in our own rasterizer, and the rendered depth against that
raster's depth.

Pure numpy (no Blender): it checks any scenewise BOP dataset from its own files, so a pose that does
not match the pixels (an object drawn where its GT does not put it) cannot go unnoticed.

Example::

    report = check_geometry("out/junkshop")
    assert not report.failures()
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bop_io import (camera_path, depth_path, load_depth, load_json, load_mask, mask_path, mask_visib_path,
                     model_path, scene_camera_path, scene_gt_path, shard_dir, shard_ids)
from .raster import rasterize

MIN_PIXELS = 2000  # instances at least this large are held to the IoU / centroid limits
MIN_IOU = 0.98
MAX_CENTROID_PX = 0.3
MAX_DEPTH_MM = 2.0  # median |rendered depth - raster depth| over the visible pixels


@dataclass
class InstanceCheck:
    """One instance's agreement: ``iou`` of mask vs raster silhouette, ``centroid_px`` distance of their
    centroids, ``depth_mm`` median depth difference where the instance is seen (nan without depth)."""

    shard: str
    im_id: int
    gt_id: int
    obj_id: int
    pixels: int
    iou: float
    centroid_px: float
    depth_mm: float

    def problem(self, min_pixels: int = MIN_PIXELS) -> str | None:
        """Why this instance (if at least ``min_pixels`` large) fails the limits, or None.

        Example: ``check.problem()``.
        """
        if self.pixels < min_pixels:
            return None
        where = f"{self.shard}/mask/{self.im_id:06d}_{self.gt_id:06d}.png (obj {self.obj_id}, {self.pixels} px)"
        if self.iou < MIN_IOU:
            return f"{where}: IoU with the GT-pose silhouette {self.iou:.4f} < {MIN_IOU}"
        if self.centroid_px >= MAX_CENTROID_PX:
            return f"{where}: centroid {self.centroid_px:.2f} px from the GT-pose silhouette's (limit {MAX_CENTROID_PX})"
        if self.depth_mm > MAX_DEPTH_MM:
            return f"{where}: rendered depth {self.depth_mm:.2f} mm from the GT-pose depth (limit {MAX_DEPTH_MM})"
        return None


@dataclass
class GeometryReport:
    """Every checked instance of a split. Example: ``report.failures()``."""

    checks: list = field(default_factory=list)

    def failures(self, min_pixels: int = MIN_PIXELS) -> list[str]:
        """One line per instance of ``min_pixels`` or more that fails.

        Example: ``for line in report.failures(): print(line)``.
        """
        return [p for p in (c.problem(min_pixels) for c in self.checks) if p]

    def large(self, min_pixels: int = MIN_PIXELS) -> list:
        """The checks of instances with at least ``min_pixels`` mask pixels. Example: ``report.large(500)``."""
        return [c for c in self.checks if c.pixels >= min_pixels]

    def summary(self, min_pixels: int = MIN_PIXELS) -> str:
        """Counts and the worst large instance. Example: ``print(report.summary())``."""
        big = self.large(min_pixels)
        if not big:
            return f"{len(self.checks)} instance(s), none of {min_pixels}+ px"
        depth = [c.depth_mm for c in big if np.isfinite(c.depth_mm)]
        return (f"{len(self.checks)} instance(s), {len(big)} of {min_pixels}+ px: min IoU "
                f"{min(c.iou for c in big):.4f}, max centroid offset {max(c.centroid_px for c in big):.3f} px"
                + (f", max median depth error {max(depth):.2f} mm" if depth else ""))


def mask_agreement(mask: np.ndarray, silhouette: np.ndarray) -> tuple[float, float]:
    """IoU of two boolean masks and the distance (px) between their centroids (inf if one is empty).

    Example: ``iou, offset = mask_agreement(rendered > 0, raster.depth > 0)``.
    """
    inter = np.logical_and(mask, silhouette).sum()
    union = np.logical_or(mask, silhouette).sum()
    iou = float(inter / union) if union else 1.0
    if not mask.any() or not silhouette.any():
        return iou, float("inf") if mask.any() != silhouette.any() else 0.0
    ca = np.argwhere(mask).mean(axis=0)
    cb = np.argwhere(silhouette).mean(axis=0)
    return iou, float(np.linalg.norm(ca - cb))


def check_instance(vertices, faces, K, R_m2c, t_m2c, mask: np.ndarray, depth_mm: np.ndarray | None = None,
                   visible: np.ndarray | None = None) -> tuple[int, float, float, float]:
    """``(pixels, iou, centroid_px, depth_mm)`` of one instance's mask (and depth) against its raster.

    ``depth_mm`` is the frame's depth image, compared on ``visible`` (default: the mask) pixels.

    Example: ``n, iou, off, dz = check_instance(V, F, K, R, t, mask, depth, mask_visib)``.
    """
    h, w = mask.shape
    raster = rasterize(vertices, faces, K, R_m2c, t_m2c, w, h)
    own = raster.depth > 0
    iou, offset = mask_agreement(mask, own)
    dz = float("nan")
    if depth_mm is not None:
        seen = (mask if visible is None else visible) & own & (depth_mm > 0)
        if seen.any():
            dz = float(np.median(np.abs(depth_mm[seen] - raster.depth[seen])))
    return int(mask.sum()), iou, offset, dz


def check_geometry(root, split: str = "train_pbr", max_images: int | None = None) -> GeometryReport:
    """Check every instance of ``root/split`` against its GT pose and the dataset's ``models/``.

    ``max_images`` limits the images per shard (the first ones, which include each shard's first frame).

    Example: ``check_geometry("out/clutter").failures() == []``.
    """
    from .models import load_mesh

    root = Path(root)
    depth_scale_default = float(load_json(camera_path(root)).get("depth_scale", 1.0))
    meshes: dict[int, tuple] = {}
    report = GeometryReport()
    for shard in (shard_dir(root, split, i) for i in shard_ids(root / split)):
        cams = load_json(scene_camera_path(shard), keys_to_int=True)
        gts = load_json(scene_gt_path(shard), keys_to_int=True)
        for im_id in sorted(gts)[:max_images]:
            cam = cams[im_id]
            K = np.asarray(cam["cam_K"], float).reshape(3, 3)
            dpath = depth_path(shard, im_id)
            depth = load_depth(dpath, float(cam.get("depth_scale", depth_scale_default))) if dpath.exists() else None
            for gt_id, gt in enumerate(gts[im_id]):
                obj_id = int(gt["obj_id"])
                if obj_id not in meshes:
                    m = load_mesh(model_path(root, obj_id), obj_id=obj_id)
                    meshes[obj_id] = (m.vertices, m.faces)
                mask = load_mask(mask_path(shard, im_id, gt_id)) > 0
                vpath = mask_visib_path(shard, im_id, gt_id)
                visible = load_mask(vpath) > 0 if vpath.exists() else None
                n, iou, off, dz = check_instance(*meshes[obj_id], K, np.asarray(gt["cam_R_m2c"], float).reshape(3, 3),
                                                 np.asarray(gt["cam_t_m2c"], float).reshape(3), mask, depth, visible)
                report.checks.append(InstanceCheck(shard.name, im_id, gt_id, obj_id, n, iou, off, dz))
    return report
