"""Targets-first rendering's image regions (pure numpy): where the targets are, and how their renders blend in.

``render.targets_first`` renders a full frame at ``render.background_samples`` and then each target region at
``render.samples``; this module finds those regions in the low-sample frame's object-index pass
(:func:`target_regions`) and blends each region's render into the frame with a feathered edge
(:func:`blend_region`), so that the denoiser's border and the change of noise level leave no seam.

Example::

    regions = target_regions(index, margin=16)
    for region in regions:
        rgba = blend_region(rgba, region_rgba, region, feather=8)
"""

from __future__ import annotations

import numpy as np


def visible_boxes(index: np.ndarray) -> list[list[int]]:
    """Pixel box ``[x0, y0, x1, y1]`` (x1, y1 exclusive) of each target visible in an object-index pass.

    Targets are the pixels whose rounded index is >= 1 (``gt_id + 1``); a target that shows no pixel has no box.

    Example: ``visible_boxes(np.pad(np.ones((2, 3)), 1))  # [[1, 1, 4, 3]]``.
    """
    from scipy.ndimage import find_objects

    ids = np.rint(index).astype(np.int64)
    ids[ids < 0] = 0
    return [[sx.start, sy.start, sx.stop, sy.stop] for sy, sx in filter(None, find_objects(ids))]


def merge_boxes(boxes: list[list[int]]) -> list[list[int]]:
    """Merge boxes that overlap or touch into their bounding boxes until none do (fewer, larger renders).

    Example: ``merge_boxes([[0, 0, 4, 4], [3, 3, 6, 6], [10, 10, 12, 12]])  # [[0, 0, 6, 6], [10, 10, 12, 12]]``.
    """
    merged = [list(b) for b in boxes]
    changed = True
    while changed:
        changed = False
        for i in range(len(merged)):
            for j in range(i + 1, len(merged)):
                a, b = merged[i], merged[j]
                if a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]:
                    merged[i] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    del merged[j]
                    changed = True
                    break
            if changed:
                break
    return sorted(merged)


def target_regions(index: np.ndarray, margin: int) -> list[list[int]]:
    """The render regions of targets-first rendering: each visible target's box grown by ``margin`` px (clipped
    to the image), boxes that then overlap merged into one, sorted.

    Example: ``target_regions(scene_index, margin=16)``.
    """
    height, width = np.shape(index)
    grown = [[max(0, x0 - margin), max(0, y0 - margin), min(width, x1 + margin), min(height, y1 + margin)]
             for x0, y0, x1, y1 in visible_boxes(index)]
    return merge_boxes(grown)


def _ramp(n: int, start: int, stop: int, feather: int, open_start: bool, open_stop: bool) -> np.ndarray:
    """Weight along one axis: 0 outside ``[start, stop)``, rising linearly over ``feather`` px from each edge that
    lies inside the image (``open_*``: the edge is the image border, no seam to hide: weight 1 up to it)."""
    pos = np.arange(n, dtype=np.float64) + 0.5
    weight = np.ones(n)
    if feather > 0:
        if not open_start:
            weight = np.minimum(weight, (pos - start) / feather)
        if not open_stop:
            weight = np.minimum(weight, (stop - pos) / feather)
    weight = np.clip(weight, 0.0, 1.0)
    weight[:start] = 0.0
    weight[stop:] = 0.0
    return weight


def region_weight(shape: tuple[int, int], region: list[int], feather: int) -> np.ndarray:
    """(H, W) blend weight of a region render: 1 in its core, 0 outside it, a linear ramp over the ``feather`` px
    inside each of its edges that is not the image border.

    Example: ``region_weight((120, 160), [40, 30, 100, 90], 8)[60, 70]  # 1.0``.
    """
    height, width = shape
    x0, y0, x1, y1 = region
    wx = _ramp(width, x0, x1, feather, x0 == 0, x1 == width)
    wy = _ramp(height, y0, y1, feather, y0 == 0, y1 == height)
    return np.minimum.outer(wy, wx)


def blend_region(frame: np.ndarray, region_render: np.ndarray, region: list[int], feather: int) -> np.ndarray:
    """``frame`` with ``region_render``'s pixels blended in over ``region`` (:func:`region_weight`), all channels.

    Both are (H, W, C) float renders of the same frame (the region render holds its region, anything outside).

    Example: ``rgba = blend_region(low_rgba, region_rgba, [40, 30, 100, 90], feather=8)``.
    """
    weight = region_weight(frame.shape[:2], region, feather)[..., None].astype(frame.dtype)
    return frame * (1 - weight) + region_render * weight
