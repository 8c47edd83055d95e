"""Look at a BOP dataset: a contact sheet with GT overlays, pose histograms and a text summary.

:func:`inspect_dataset` writes into ``out_dir`` (default ``DATASET/inspect/``):

* ``contact_sheet.png``: a grid of sampled images. Per instance: the ``mask_visib`` outline, the 3D
  bounding box of the model (``models_info`` ``min_*`` / ``size_*``) projected with the GT pose and
  ``cam_K``, the object axes (x red, y green, z blue, from the model origin), ``obj_id`` and
  ``visib_fract``; and, when the ``synthgen_labels.json`` sidecar has them, the aspect id (``a``),
  the pose group id (``g``) and keypoints (filled dots visible, hollow not visible).
* ``distributions.png``: histograms of camera azimuth, elevation, distance and in-plane rotation
  (see :func:`pose_statistics`), ``visib_fract``, instances per object, the view directions, and the
  aspect ids when the sidecar has them.
* ``summary.txt``: images, instances, objects (ids and counts), shards, image size and ranges.

Everything is read with :mod:`synthgen.dataset.bop_io`; plots use matplotlib's Agg canvas directly (no
pyplot, no global backend switch). Per-instance sidecar labels (:mod:`synthgen.dataset.sidecar`) are optional
and read by :func:`instance_labels`; malformed values are ignored.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np

from synthgen.dataset import bop_io
from synthgen.dataset import sidecar
from synthgen.geometry import inplane_from_pose, pose_view, project_points
from synthgen.dataset.bop_reader import Frame, read_split
from synthgen.dataset.shards import LABELS_FILE

__all__ = ["pose_statistics", "inplane_from_pose", "instance_labels", "draw_instance", "contact_sheet",
           "distributions_figure", "inspect_dataset"]

DEFAULT_SPLIT = "train_pbr"
TILE_WIDTH = 400  # contact-sheet tiles are scaled to this width (small renders are enlarged)
# BGR colours for instances (outline / box) and the three axes.
_PALETTE = np.array([[255, 255, 0], [0, 255, 255], [255, 0, 255], [0, 165, 255], [255, 128, 0],
                     [128, 255, 0], [203, 192, 255], [0, 215, 255]], dtype=np.uint8)
_AXIS_BGR = ((0, 0, 255), (0, 200, 0), (255, 0, 0))
_BOX_EDGES = np.array([[0, 1], [1, 3], [3, 2], [2, 0], [4, 5], [5, 7], [7, 6], [6, 4],
                       [0, 4], [1, 5], [2, 6], [3, 7]])
_SHIFT = 4  # fixed-point bits for sub-pixel OpenCV drawing
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ------------------------------------------------------------------------------------ statistics


def _as_int(x):
    if isinstance(x, bool):
        return None
    if isinstance(x, (int, np.integer)):
        return int(x)
    return None


#: Keypoint set drawn when the sidecar has several named sets and none is asked for.
KEYPOINT_SET_ORDER = ("thesis", "fps8", "bbox8", "random18")


def _keypoint_arrays(kps: dict) -> tuple:
    """``(uv (K, 2), visible (K,) bool or None)`` of one sidecar keypoint set; ``(None, None)`` when malformed."""
    try:
        uv = np.asarray(kps.get("uv"), dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
            return None, None
        vis = kps.get("visible")
        vis = None if vis is None else np.asarray(vis).astype(bool).reshape(-1)
    except (TypeError, ValueError):
        return None, None
    return uv, (vis if vis is not None and len(vis) == len(uv) else None)


def instance_labels(entry, gt_idx: int, keypoint_set: str | None = None) -> dict:
    """Per-instance labels of one image's sidecar entry (:mod:`synthgen.dataset.sidecar`); missing or malformed -> None.

    Returns ``{"aspect_id", "pose_group", "pose_group_member": int|None, "keypoints_uv": (K, 2)|None,
    "keypoints_visible": (K,) bool|None, "keypoint_set": str|None, "keypoint_sets": [names]}``: the
    instance of ``entry["instances"]`` whose ``gt_id`` is ``gt_idx``, its ``aspect`` and the keypoint set
    ``keypoint_set`` (else the first of :data:`KEYPOINT_SET_ORDER` present), and the image's pose group.

    Example: ``instance_labels(labels[3], 0)["aspect_id"]``.
    """
    inst = sidecar.instances_by_gt_id(entry).get(gt_idx)
    group = sidecar.pose_group(entry) or {}
    sets = sidecar.keypoint_sets(inst)
    names = sorted(sets)
    if keypoint_set is not None:
        name = keypoint_set if keypoint_set in sets else None
    else:
        name = next((n for n in KEYPOINT_SET_ORDER if n in sets), names[0] if names else None)
    uv, vis = _keypoint_arrays(sets[name]) if name is not None else (None, None)
    return {"aspect_id": _as_int((inst or {}).get("aspect")), "pose_group": _as_int(group.get("id")),
            "pose_group_member": _as_int(group.get("member")), "keypoints_uv": uv, "keypoints_visible": vis,
            "keypoint_set": name, "keypoint_sets": names}


def _view_is_instance_view(sample: Frame, R: np.ndarray, t: np.ndarray) -> bool:
    """True when the sidecar's camera ``view`` (sampled around the world origin) is this instance's view.

    That holds when the instance is alone in the image and its model frame is the world frame
    (``cam_R_m2c, cam_t_m2c == cam_R_w2c, cam_t_w2c``; pose-group members are moved, so their roll
    is computed from the pose). Without ``cam_*_w2c`` a lone instance is trusted.
    """
    if len(sample.gt) != 1:
        return False
    cam = sample.camera
    if not isinstance(cam, dict) or "cam_R_w2c" not in cam or "cam_t_w2c" not in cam:
        return True
    try:
        Rw = np.asarray(cam["cam_R_w2c"], float).reshape(3, 3)
        tw = np.asarray(cam["cam_t_w2c"], float).reshape(3)
    except (TypeError, ValueError):
        return True
    return bool(np.allclose(Rw, R, atol=1e-6) and np.allclose(tw, t, atol=1e-3))


def _statistics(samples: list[Frame]) -> dict:
    rows = [(s, inst) for s in samples for inst in s.instances()]
    n = len(rows)
    R = np.array([inst.R for _, inst in rows]).reshape(-1, 3, 3)
    t = np.array([inst.t for _, inst in rows]).reshape(-1, 3)
    view = pose_view(R, t)  # camera centre in the model frame, C = -R^T t, and its view
    C, dist, elev, azim, inplane_pose = (view[k] for k in ("camera_center", "distance", "elevation", "azimuth",
                                                           "inplane"))
    inplane = inplane_pose.copy()
    visib = np.array([inst.visib_fract(np.nan) for _, inst in rows], dtype=float)
    aspect = np.full(n, -1, dtype=np.int64)
    group = np.full(n, -1, dtype=np.int64)
    source = np.zeros(n, dtype=bool)
    for i, (s, inst) in enumerate(rows):
        labels = s.labels
        if isinstance(labels, dict):
            view = labels.get("view")
            if (isinstance(view, dict) and isinstance(view.get("inplane"), (int, float))
                    and _view_is_instance_view(s, R[i], t[i])):
                inplane[i] = float(view["inplane"])
                source[i] = True
            lab = instance_labels(labels, inst.gt_id)
            aspect[i] = -1 if lab["aspect_id"] is None else lab["aspect_id"]
            group[i] = -1 if lab["pose_group"] is None else lab["pose_group"]
    return {
        "scene_id": np.array([s.scene_id for s, _ in rows], dtype=np.int64),
        "im_id": np.array([s.im_id for s, _ in rows], dtype=np.int64),
        "gt_idx": np.array([inst.gt_id for _, inst in rows], dtype=np.int64),
        "obj_id": np.array([inst.obj_id for _, inst in rows], dtype=np.int64),
        "camera_center": C, "distance": dist, "elevation": elev, "azimuth": azim,
        "inplane": inplane, "inplane_pose": inplane_pose, "inplane_from_sidecar": source,
        "visib_fract": visib, "aspect_id": aspect, "pose_group": group,
    }


def pose_statistics(dataset_dir, split: str = DEFAULT_SPLIT) -> dict:
    """Per-instance pose statistics of a dataset split as numpy arrays (one row per GT instance).

    From the GT pose (camera centre in the model frame ``C = -R^T t``): ``distance`` = ``|C|`` (mm),
    ``elevation`` above the model's xy-plane (deg, z up), ``azimuth`` (deg in [0, 360), from +x
    towards +y), ``inplane_pose`` (:func:`inplane_from_pose`). ``inplane`` is the sidecar's
    ``view.inplane`` where that view is the instance's (alone in the image, model frame = world
    frame), else ``inplane_pose`` (``inplane_from_sidecar`` says which). Also ``scene_id``,
    ``im_id``, ``gt_idx``, ``obj_id``, ``camera_center`` (N, 3), ``visib_fract`` (NaN without
    gt_info), ``aspect_id`` and ``pose_group`` (-1 where the sidecar has none). Raises
    ``ValueError`` for a missing/invalid split.

    Example: ``st = pose_statistics("out/lm"); np.histogram(st["elevation"], bins=18, range=(0, 90))``.
    """
    return _statistics(read_split(dataset_dir, split))


# -------------------------------------------------------------------------------------- drawing


def _box_corners(info: dict) -> np.ndarray | None:
    try:
        lo = np.array([info["min_x"], info["min_y"], info["min_z"]], dtype=float)
        size = np.array([info["size_x"], info["size_y"], info["size_z"]], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None
    bits = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=float)
    return lo + bits * size  # corner i: x bit 2, y bit 1, z bit 0


def _fx(p: np.ndarray) -> np.ndarray:
    return np.rint(p * (1 << _SHIFT)).astype(np.int64)


def _to_tile(uv: np.ndarray, scale: float) -> np.ndarray:
    """Map OpenCV pixel coordinates (centres at integers) into a tile scaled by ``scale``."""
    return (np.asarray(uv, float) + 0.5) * scale - 0.5


def _segments(img, p0, p1, ok, color, thickness=1) -> None:
    h, w = img.shape[:2]
    lim = 4.0 * max(h, w)
    for a, b, good in zip(p0, p1, ok):
        if good and np.all(np.abs(a) < lim) and np.all(np.abs(b) < lim):
            cv2.line(img, tuple(_fx(a).tolist()), tuple(_fx(b).tolist()), color, thickness, cv2.LINE_AA, _SHIFT)


def _label(img, text_lines, org, color) -> None:
    """Text lines on a dark box whose top-left is near ``org``, kept inside the image."""
    scale, thick = 0.42, 1
    sizes = [cv2.getTextSize(t, _FONT, scale, thick) for t in text_lines]
    lh = max(s[0][1] + s[1] for s in sizes) + 3
    bw = max(s[0][0] for s in sizes) + 6
    bh = lh * len(text_lines) + 3
    h, w = img.shape[:2]
    x = int(np.clip(org[0], 0, max(0, w - bw)))
    y = int(np.clip(org[1] - bh, 0, max(0, h - bh)))
    sub = img[y:y + bh, x:x + bw]
    sub[:] = (sub * 0.35).astype(np.uint8)
    for k, t in enumerate(text_lines):
        cv2.putText(img, t, (x + 3, y + lh * (k + 1) - 2), _FONT, scale, color, thick, cv2.LINE_AA)


def draw_instance(img, scale: float, gt: dict, K, model_info: dict | None, mask_visib=None,
                  gt_info: dict | None = None, labels: dict | None = None, color=(255, 255, 0)) -> None:
    """Draw one GT instance onto a BGR tile ``img`` (the image resized by ``scale``), in place.

    Draws the ``mask_visib`` outline, the projected 3D bounding box of ``model_info``, the model axes
    (x red, y green, z blue; half the largest box side long), keypoints from ``labels`` (an
    :func:`instance_labels` dict; hollow when not visible) and a text box with ``obj_id``,
    ``visib_fract`` and, when present, aspect id ``a`` and pose group ``g``.

    Example: ``draw_instance(tile, 2.5, scene_gt[0][0], K, models_info[5], load_mask(p), gt_info[0][0])``.
    """
    K = np.asarray(K, float).reshape(3, 3)
    R = np.asarray(gt["cam_R_m2c"], float).reshape(3, 3)
    t = np.asarray(gt["cam_t_m2c"], float).reshape(3)
    h, w = img.shape[:2]
    color = tuple(int(c) for c in color)
    anchor = None
    if mask_visib is not None and np.any(mask_visib):
        up = cv2.resize(mask_visib.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
        contours, _ = cv2.findContours(up.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, color, 1, cv2.LINE_AA)
        ys, xs = np.nonzero(mask_visib)
        anchor = _to_tile(np.array([xs.min() - 0.5, ys.min() - 0.5]), scale)
    corners = _box_corners(model_info) if model_info else None
    if corners is not None:
        uv, z = project_points(corners, K, R, t)
        p = _to_tile(uv, scale)
        e = _BOX_EDGES
        _segments(img, p[e[:, 0]], p[e[:, 1]], (z[e[:, 0]] > 0) & (z[e[:, 1]] > 0), color, 1)
        if anchor is None and np.all(z > 0):
            anchor = p.min(axis=0)
        length = 0.5 * float(np.max([model_info["size_x"], model_info["size_y"], model_info["size_z"]]))
        pts = np.vstack([np.zeros(3), np.eye(3) * length])
        uv, z = project_points(pts, K, R, t)
        p = _to_tile(uv, scale)
        for k in range(3):
            _segments(img, p[[0]], p[[k + 1]], [z[0] > 0 and z[k + 1] > 0], _AXIS_BGR[k], 2)
    labels = labels or {}
    kp_uv, kp_vis = labels.get("keypoints_uv"), labels.get("keypoints_visible")
    if kp_uv is not None:
        if kp_vis is None:
            kp_vis = np.ones(len(kp_uv), bool)
        r = max(3, int(round(1.5 * scale)))
        for (x, y), v in zip(_to_tile(kp_uv, scale), kp_vis):
            if np.isfinite(x) and np.isfinite(y) and -r <= x < w + r and -r <= y < h + r:
                c = tuple(_fx(np.array([x, y])).tolist())
                cv2.circle(img, c, r << _SHIFT, (0, 0, 0), -1 if v else 3, cv2.LINE_AA, _SHIFT)
                cv2.circle(img, c, r << _SHIFT, (0, 255, 255) if v else (255, 255, 255), -1 if v else 1,
                           cv2.LINE_AA, _SHIFT)
    text = [f"obj {int(gt['obj_id'])}"]
    vf = (gt_info or {}).get("visib_fract")
    if isinstance(vf, (int, float)):
        text[0] += f" v={vf:.2f}"
    extra = []
    if labels.get("aspect_id") is not None:
        extra.append(f"a{labels['aspect_id']}")
    if labels.get("pose_group") is not None:
        member = labels.get("pose_group_member")
        extra.append(f"g{labels['pose_group']}" + (f".{member}" if member is not None else ""))
    if extra:
        text.append(" ".join(extra))
    if anchor is None:
        anchor = np.array([2.0, 40.0])
    _label(img, text, (int(anchor[0]), int(anchor[1])), color)


def _tile(sample: Frame, models_info: dict, tile_width: int, keypoint_set: str | None = None) -> np.ndarray:
    im_id = sample.im_id
    rgb = bop_io.load_rgb(sample.rgb_file())
    H, W = rgb.shape[:2]
    scale = tile_width / W
    th = int(round(H * scale))
    interp = cv2.INTER_LINEAR if scale >= 1 else cv2.INTER_AREA
    img = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (tile_width, th), interpolation=interp)
    K = sample.camera["cam_K"]
    for g, gt in enumerate(sample.gt):
        mp = sample.mask_visib_path(g)
        mask = bop_io.load_mask(mp) if mp.is_file() else None
        info = sample.gt_info[g] if sample.gt_info is not None and g < len(sample.gt_info) else None
        labels = instance_labels(sample.labels, g, keypoint_set) if sample.labels is not None else None
        draw_instance(img, scale, gt, K, models_info.get(int(gt["obj_id"])), mask, info, labels,
                      _PALETTE[g % len(_PALETTE)])
    cv2.putText(img, f"{sample.scene_id:06d}/{im_id:06d}", (4, th - 6), _FONT, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, f"{sample.scene_id:06d}/{im_id:06d}", (4, th - 6), _FONT, 0.42, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


def contact_sheet(samples: list[Frame], models_info: dict, title: str = "", tile_width: int = TILE_WIDTH,
                  keypoint_set: str | None = None) -> np.ndarray:
    """A BGR uint8 grid of the ``samples`` (:class:`synthgen.dataset.bop_reader.Frame`, from :func:`~synthgen.dataset.bop_reader.read_split`) with GT overlays.

    Tiles are ``tile_width`` wide (aspect kept), about square-grid arranged, under a title bar that
    also explains the overlays. ``models_info`` maps obj_id (int) to its ``models_info.json`` entry;
    ``keypoint_set`` picks the sidecar keypoint set to draw (see :func:`instance_labels`).

    Example: ``cv2.imwrite("sheet.png", contact_sheet(read_split("out/lm")[:9], info, "lm"))``.
    """
    if not samples:
        raise bop_io.DatasetError("contact_sheet: no images to show")
    tiles = [_tile(s, models_info, tile_width, keypoint_set) for s in samples]
    th = max(t.shape[0] for t in tiles)
    cols = int(math.ceil(math.sqrt(len(tiles))))
    rows = int(math.ceil(len(tiles) / cols))
    pad, head = 4, 44
    sheet = np.full((head + rows * (th + pad) + pad, pad + cols * (tile_width + pad), 3), 245, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        y, x = head + pad + r * (th + pad), pad + c * (tile_width + pad)
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
    legend = ("outline: mask_visib   box: 3D bbox (models_info)   axes: x red, y green, z blue   "
              "dots: keypoints (hollow = hidden)   a: aspect  g: pose group  v: visib_fract")
    cv2.putText(sheet, title, (pad + 2, 18), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    fs = min(0.42, 0.42 * (sheet.shape[1] - 2 * pad) / max(1, cv2.getTextSize(legend, _FONT, 0.42, 1)[0][0]))
    cv2.putText(sheet, legend, (pad + 2, 37), _FONT, fs, (60, 60, 60), 1, cv2.LINE_AA)
    return sheet


def distributions_figure(stats: dict, path) -> Path:
    """Save histograms of :func:`pose_statistics` output as a PNG (matplotlib Agg canvas) at ``path``.

    Panels: azimuth, elevation, distance, in-plane rotation, visib_fract, instances per object, view
    directions (azimuth vs elevation) and, when any instance has one, aspect ids.

    Example: ``distributions_figure(pose_statistics("out/lm"), "out/lm/inspect/distributions.png")``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator, MultipleLocator

    n = len(stats["distance"])
    fig = Figure(figsize=(16, 8), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 4).ravel()
    # fixed margins: constrained layout would double the drawing time
    fig.subplots_adjust(left=0.045, right=0.985, bottom=0.075, top=0.9, wspace=0.28, hspace=0.38)
    color = "#3a6ea5"

    def hist(ax, data, title, xlabel, bins, rng=None, major=None):
        data = np.asarray(data, float)
        data = data[np.isfinite(data)]
        ax.hist(data, bins=bins, range=rng, color=color, edgecolor="white")
        ax.set_title(f"{title} (n={len(data)})")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("instances")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        if rng is not None:
            ax.set_xlim(*rng)
        if major is not None:
            ax.xaxis.set_major_locator(MultipleLocator(major))

    hist(axes[0], stats["azimuth"], "Camera azimuth", "azimuth [deg] (model frame, +x towards +y)",
         np.arange(0, 361, 15), (0, 360), 90)
    elev = stats["elevation"]
    lo = -90 if n and np.nanmin(elev) < 0 else 0
    hist(axes[1], elev, "Camera elevation", "elevation [deg] above the model xy-plane",
         np.arange(lo, 91, 5), (lo, 90), 15)
    hist(axes[2], stats["distance"], "Camera distance", "distance to the model origin [mm]", 20)
    src = "sidecar" if n and stats["inplane_from_sidecar"].all() else (
        "pose" if n and not stats["inplane_from_sidecar"].any() else "sidecar/pose")
    hist(axes[3], stats["inplane"], f"In-plane rotation [{src}]", "roll about the optical axis [deg]",
         np.arange(-180, 181, 15), (-180, 180), 90)
    hist(axes[4], stats["visib_fract"], "Visible fraction", "visib_fract", 20, (0, 1))
    ids, counts = np.unique(stats["obj_id"], return_counts=True)
    axes[5].bar([str(i) for i in ids], counts, color=color)
    axes[5].set_title(f"Instances per object ({len(ids)} objects)")
    axes[5].set_xlabel("obj_id")
    axes[5].set_ylabel("instances")
    axes[5].yaxis.set_major_locator(MaxNLocator(integer=True))
    ax = axes[6]
    ax.scatter(stats["azimuth"], elev, s=8 if n > 500 else 16, alpha=0.6, color=color)
    ax.set_xlim(0, 360)
    ax.set_ylim(lo, 90)
    ax.xaxis.set_major_locator(MultipleLocator(90))
    ax.set_title("View directions")
    ax.set_xlabel("azimuth [deg]")
    ax.set_ylabel("elevation [deg]")
    ax = axes[7]
    aspect = stats["aspect_id"][stats["aspect_id"] >= 0]
    if aspect.size:
        a_ids, a_counts = np.unique(aspect, return_counts=True)
        ax.bar(a_ids, a_counts, width=0.9, color=color)
        ax.set_title(f"Aspect ids ({len(a_ids)} used, n={aspect.size})")
        ax.set_xlabel("aspect id")
        ax.set_ylabel("instances")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    else:
        ax.set_axis_off()
        ax.text(0.5, 0.5, f"no aspect ids in {LABELS_FILE}", ha="center", va="center",
                transform=ax.transAxes, color="grey")
    fig.suptitle(f"Pose distributions: {n} instances", fontsize=14)
    path = Path(path)
    fig.savefig(path)
    return path


# ------------------------------------------------------------------------------------- dataset


def _models_info(dataset_dir: Path) -> dict:
    p = bop_io.models_info_path(dataset_dir)
    if p.is_file():
        try:
            return {int(k): v for k, v in bop_io.load_json(p).items()}
        except (OSError, ValueError, AttributeError) as exc:
            raise bop_io.DatasetError(f"{p}: cannot parse: {exc}") from exc
    if (dataset_dir / "models").is_dir():
        from synthgen.models import load_models

        return {m.obj_id: m.info for m in load_models(dataset_dir / "models")}
    return {}


def _image_size(dataset_dir: Path, samples: list[Frame]):
    p = bop_io.camera_path(dataset_dir)
    if p.is_file():
        try:
            cam = bop_io.load_json(p)
            return int(cam["width"]), int(cam["height"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
    if samples[0].rgb is None:
        return None
    h, w = bop_io.load_rgb(samples[0].rgb).shape[:2]
    return w, h


def _range(a) -> str:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return f"{a.min():.1f} .. {a.max():.1f} (mean {a.mean():.1f})" if a.size else "n/a"


def _keypoint_note(samples: list[Frame], keypoint_set: str | None) -> str | None:
    for s in samples:
        for g in range(len(s.gt)):
            lab = instance_labels(s.labels, g, keypoint_set)
            if lab["keypoint_sets"]:
                return f"keypoint sets: {', '.join(lab['keypoint_sets'])} (drawn: {lab['keypoint_set'] or 'none'})"
    return None


def _summary_text(dataset_dir: Path, split: str, samples: list[Frame], stats: dict, size, shown,
                  keypoint_note: str | None = None) -> str:
    scenes = sorted({s.scene_id for s in samples})
    ids, counts = np.unique(stats["obj_id"], return_counts=True)
    lines = [
        f"dataset: {dataset_dir.resolve()}",
        f"split: {split}",
        f"shards: {len(scenes)}" + (f" ({scenes[0]:06d} .. {scenes[-1]:06d})" if scenes else ""),
        f"images: {len(samples)}",
        f"instances: {len(stats['obj_id'])}",
        f"objects: {len(ids)} (ids {', '.join(str(i) for i in ids)})",
        *[f"  obj_id {i}: {c} instances" for i, c in zip(ids, counts)],
        f"image size: {size[0]}x{size[1]} (width x height)" if size else "image size: unknown",
        f"distance [mm]: {_range(stats['distance'])}",
        f"elevation [deg]: {_range(stats['elevation'])}",
        f"azimuth [deg]: {_range(stats['azimuth'])}",
        f"in-plane [deg]: {_range(stats['inplane'])}",
        f"visib_fract: {_range(stats['visib_fract'])}",
    ]
    n_aspect = int((stats["aspect_id"] >= 0).sum())
    if n_aspect:
        lines.append(f"aspect ids: {len(np.unique(stats['aspect_id'][stats['aspect_id'] >= 0]))} distinct "
                     f"on {n_aspect} instances")
    groups = stats["pose_group"][stats["pose_group"] >= 0]
    if groups.size:
        lines.append(f"pose groups: {len(np.unique(groups))} (holding {groups.size} instances)")
    if keypoint_note:
        lines.append(keypoint_note)
    lines.append(f"contact sheet: {len(shown)} images: " + ", ".join(f"{a:06d}/{b:06d}" for a, b in shown))
    return "\n".join(lines) + "\n"


def inspect_dataset(dataset_dir, out_dir=None, n_images: int = 16, seed: int = 0, split: str = DEFAULT_SPLIT,
                    keypoint_set: str | None = None) -> dict:
    """Write ``contact_sheet.png``, ``distributions.png`` and ``summary.txt`` for a BOP dataset split.

    ``out_dir`` defaults to ``dataset_dir/inspect``. ``n_images`` images (all when fewer) are drawn
    without replacement with ``numpy.random.default_rng(seed)`` and shown in (scene, im_id) order;
    ``keypoint_set`` names the sidecar keypoint set drawn (default: ``thesis`` when present).
    Returns ``{"contact_sheet", "distributions", "summary" (paths), "summary_text", "images",
    "instances", "objects" ({obj_id: count}), "shards", "image_size" ((W, H) or None), "shown"
    ([(scene_id, im_id)]), "seconds"}``. Raises ``ValueError`` (one line) for a missing or invalid
    dataset.

    Example: ``inspect_dataset("out/lm", n_images=25)["contact_sheet"]  # out/lm/inspect/contact_sheet.png``.
    """
    t0 = time.perf_counter()
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise bop_io.DatasetError(f"{dataset_dir}: no such dataset folder")
    if isinstance(n_images, bool) or not isinstance(n_images, (int, np.integer)) or n_images < 1:
        raise bop_io.DatasetError(f"n_images must be a positive integer, got {n_images!r}")
    samples = read_split(dataset_dir, split)
    if not samples:
        raise bop_io.DatasetError(f"{dataset_dir / split}: holds no annotated images")
    out_dir = Path(out_dir) if out_dir is not None else dataset_dir / "inspect"
    if out_dir.exists() and not out_dir.is_dir():
        raise bop_io.DatasetError(f"{out_dir}: exists and is not a folder")
    stats = _statistics(samples)
    models_info = _models_info(dataset_dir)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(samples), size=min(int(n_images), len(samples)), replace=False))
    shown = [samples[i] for i in pick]
    size = _image_size(dataset_dir, samples)
    title = f"{dataset_dir.resolve().name}/{split}: {len(shown)} of {len(samples)} images (seed {seed})"
    sheet = contact_sheet(shown, models_info, title, keypoint_set=keypoint_set)
    out_dir.mkdir(parents=True, exist_ok=True)
    sheet_path = out_dir / "contact_sheet.png"
    if not cv2.imwrite(str(sheet_path), sheet):
        raise bop_io.DatasetError(f"{sheet_path}: could not write")
    dist_path = distributions_figure(stats, out_dir / "distributions.png")
    text = _summary_text(dataset_dir, split, samples, stats, size, [(s.scene_id, s.im_id) for s in shown],
                         _keypoint_note(shown, keypoint_set))
    summary_path = out_dir / "summary.txt"
    summary_path.write_text(text)
    ids, counts = np.unique(stats["obj_id"], return_counts=True)
    return {"contact_sheet": sheet_path, "distributions": dist_path, "summary": summary_path,
            "summary_text": text, "images": len(samples), "instances": int(len(stats["obj_id"])),
            "objects": {int(i): int(c) for i, c in zip(ids, counts)},
            "shards": len({s.scene_id for s in samples}), "image_size": size,
            "shown": [(s.scene_id, s.im_id) for s in shown], "seconds": time.perf_counter() - t0}
