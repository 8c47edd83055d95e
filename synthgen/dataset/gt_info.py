"""Per-annotation ``scene_gt_info.json`` entries with bop_toolkit's exact semantics.

Mirrors ``bop_toolkit_lib`` (``calc_gt_info.py``, ``visibility.estimate_visib_mask_gt`` with
``visib_mode="bop19"``, ``misc.calc_2d_bbox`` without clipping):

* The full silhouette is drawn on a canvas of shape ``(3H, 3W)`` with the image at offset
  ``(H, W)`` (rows, cols), so the part of the object truncated by the image border still counts in
  ``px_count_all`` and in ``bbox_obj`` (which therefore may have negative x / y or extend past the
  image; it is not clipped).
* Boxes are ``[x, y, w, h]`` with ``w = xmax - xmin`` and ``h = ymax - ymin`` (no +1).
* Both boxes are ``[-1, -1, -1, -1]`` when nothing is visible (``px_count_visib == 0``) — as in
  bop_toolkit, ``bbox_obj`` is also -1 then, even if the silhouette is non-empty.
* ``visib_fract = px_count_visib / px_count_all`` (0.0 when ``px_count_all == 0``).

bop_toolkit compares *distance* images (distance to the camera centre), not planar depth, in the
visibility test; :func:`visib_mask` does the same when given ``K`` (see :func:`depth_to_distance`).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "visib_mask",
    "depth_to_distance",
    "bbox_from_mask",
    "embed_in_canvas",
    "crop_canvas",
    "gt_info_entry",
    "EMPTY_BBOX",
    "GT_INFO_KEYS",
]

EMPTY_BBOX = [-1, -1, -1, -1]
GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract")


def depth_to_distance(depth: np.ndarray, K) -> np.ndarray:
    """Planar depth (H, W) to distance from the camera centre, as bop_toolkit's ``depth_im_to_dist_im_fast``.

    Pixel centres are at integer coordinates (OpenCV); 0 stays 0.

    Example: ``dist = depth_to_distance(depth_mm, K)``.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    d = np.asarray(depth, dtype=np.float64)
    H, W = d.shape
    xs = (np.arange(W, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(H, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return d * np.sqrt(1.0 + xs[None, :] ** 2 + ys[:, None] ** 2)


def visib_mask(depth_model_mm: np.ndarray, depth_scene_mm: np.ndarray, delta_mm: float = 15.0, K=None) -> np.ndarray:
    """Visible part of an object's silhouette (bop_toolkit ``estimate_visib_mask_gt``, mode bop19).

    A silhouette pixel (``depth_model > 0``) is visible where ``d_model - d_scene <= delta`` or
    ``d_scene == 0`` (no scene depth). Like bop_toolkit, the difference is taken in float32.
    Without ``K`` the two images are compared as given (pass distance images for bop_toolkit's
    exact numbers); with ``K`` both planar depth images are first turned into distance images.

    Example: ``visib = visib_mask(depth_obj_alone_mm, depth_scene_mm, delta_mm=15.0, K=K)``.
    """
    d_model = np.asarray(depth_model_mm)
    d_scene = np.asarray(depth_scene_mm)
    if d_model.shape != d_scene.shape:
        raise ValueError(f"shape mismatch: depth_model {d_model.shape} vs depth_scene {d_scene.shape}")
    if K is not None:
        d_model = depth_to_distance(d_model, K)
        d_scene = depth_to_distance(d_scene, K)
    diff = d_model.astype(np.float32) - d_scene.astype(np.float32)
    return ((diff <= delta_mm) | (d_scene == 0)) & (d_model > 0)


def bbox_from_mask(mask: np.ndarray) -> list[int]:
    """``[x, y, w, h]`` of the True pixels with ``w = xmax - xmin``, ``h = ymax - ymin``; ``[-1]*4`` if empty.

    Example: ``bbox_from_mask(visib)  # e.g. [12, 40, 87, 63]``.
    """
    m = np.asarray(mask, dtype=bool)
    cols = m.any(axis=0)
    if not cols.any():
        return list(EMPTY_BBOX)
    rows = m.any(axis=1)
    x0 = int(np.argmax(cols))
    x1 = int(len(cols) - 1 - np.argmax(cols[::-1]))
    y0 = int(np.argmax(rows))
    y1 = int(len(rows) - 1 - np.argmax(rows[::-1]))
    return [x0, y0, x1 - x0, y1 - y0]


def embed_in_canvas(mask_image: np.ndarray) -> np.ndarray:
    """Place an (H, W) mask at offset (H, W) of an all-False (3H, 3W) canvas.

    Example: ``canvas = embed_in_canvas(mask)  # silhouette known only inside the image``.
    """
    m = np.asarray(mask_image, dtype=bool)
    H, W = m.shape
    canvas = np.zeros((3 * H, 3 * W), dtype=bool)
    canvas[H : 2 * H, W : 2 * W] = m
    return canvas


def crop_canvas(canvas: np.ndarray) -> np.ndarray:
    """The image part ``canvas[H:2H, W:2W]`` of a (3H, 3W) canvas.

    Example: ``mask = crop_canvas(mask_all_canvas)  # what goes into mask/*.png``.
    """
    c = np.asarray(canvas)
    if c.shape[0] % 3 or c.shape[1] % 3:
        raise ValueError(f"canvas shape {c.shape} is not (3H, 3W)")
    H, W = c.shape[0] // 3, c.shape[1] // 3
    return c[H : 2 * H, W : 2 * W]


def gt_info_entry(mask_all_canvas: np.ndarray, mask_visib: np.ndarray, depth_valid: np.ndarray) -> dict:
    """One ``scene_gt_info.json`` entry (bop_toolkit ``calc_gt_info.py`` semantics), JSON-ready.

    Args:
        mask_all_canvas: (3H, 3W) bool full silhouette (ignoring occlusion) with the image at
            offset (H, W).
        mask_visib: (H, W) bool visible part.
        depth_valid: (H, W) bool pixels with valid scene depth (``depth > 0``).

    Returns:
        dict with ``bbox_obj`` (canvas box shifted to image coordinates, not clipped),
        ``bbox_visib``, ``px_count_all``, ``px_count_valid``, ``px_count_visib`` (Python ints) and
        ``visib_fract`` (Python float). Both boxes are ``[-1, -1, -1, -1]`` if nothing is visible.

    Example: ``info = gt_info_entry(canvas, visib, depth_mm > 0)``.
    """
    canvas = np.asarray(mask_all_canvas, dtype=bool)
    visib = np.asarray(mask_visib, dtype=bool)
    valid = np.asarray(depth_valid, dtype=bool)
    H, W = visib.shape
    if canvas.shape != (3 * H, 3 * W):
        raise ValueError(f"mask_all_canvas shape {canvas.shape} != (3H, 3W) = {(3 * H, 3 * W)}")
    if valid.shape != (H, W):
        raise ValueError(f"depth_valid shape {valid.shape} != mask_visib shape {(H, W)}")
    in_image = canvas[H : 2 * H, W : 2 * W]
    px_all = int(np.count_nonzero(canvas))
    px_valid = int(np.count_nonzero(in_image & valid))
    px_visib = int(np.count_nonzero(visib))
    bbox_obj, bbox_visib = list(EMPTY_BBOX), list(EMPTY_BBOX)
    if px_visib > 0:
        x, y, w, h = bbox_from_mask(canvas)
        bbox_obj = [x - W, y - H, w, h]
        bbox_visib = bbox_from_mask(visib)
    return {
        "bbox_obj": bbox_obj,
        "bbox_visib": bbox_visib,
        "px_count_all": px_all,
        "px_count_valid": px_valid,
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }
