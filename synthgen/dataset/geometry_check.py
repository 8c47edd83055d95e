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

from synthgen.dataset.bop_io import camera_path, load_depth, load_json, load_mask, mask_path, model_path, shard_dir, shard_ids
from synthgen.dataset.bop_reader import read_shard
from synthgen.raster import rasterize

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
        where = f"{mask_path(self.shard, self.im_id, self.gt_id).as_posix()} (obj {self.obj_id}, {self.pixels} px)"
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
    from synthgen.models import load_mesh

    root = Path(root)
    depth_scale_default = float(load_json(camera_path(root)).get("depth_scale", 1.0))
    meshes: dict[int, tuple] = {}
    report = GeometryReport()
    for sid in shard_ids(root / split):
        for frame in read_shard(shard_dir(root, split, sid))[:max_images]:
            dpath = frame.depth_path()
            depth_scale = float(frame.camera.get("depth_scale", depth_scale_default))
            depth = load_depth(dpath, depth_scale) if dpath.exists() else None
            for g in frame.instances():
                if g.obj_id not in meshes:
                    m = load_mesh(model_path(root, g.obj_id), obj_id=g.obj_id)
                    meshes[g.obj_id] = (m.vertices, m.faces)
                mask = load_mask(frame.mask_path(g.gt_id)) > 0
                vpath = frame.mask_visib_path(g.gt_id)
                visible = load_mask(vpath) > 0 if vpath.exists() else None
                n, iou, off, dz = check_instance(*meshes[g.obj_id], frame.K, g.R, g.t, mask, depth, visible)
                report.checks.append(InstanceCheck(frame.shard_dir.name, frame.im_id, g.gt_id, g.obj_id, n, iou, off,
                                                   dz))
    return report
