"""Validate a scenewise BOP dataset written by synthgen (or anyone else).

:func:`validate_dataset` returns every problem found as one line ``"<path relative to root>: <what>"``;
an empty list means the dataset is valid. :func:`main` is the command-line entry point
(``synthgen validate DIR``). Checks:

* ``camera.json`` exists with ``cx, cy, depth_scale, fx, fy, height, width`` (sane values).
* ``models/models_info.json`` exists; every ``obj_id`` used in any ``scene_gt.json`` has an entry
  (with ``diameter`` and the bbox keys) and a ``models/obj_XXXXXX.ply`` file.
* ``<split>/`` holds only 6-digit shard folders. In each shard, ``scene_camera.json``,
  ``scene_gt.json`` and ``scene_gt_info.json`` exist, parse, and have identical im_id key sets;
  ``cam_K`` has 9 finite values and ``depth_scale`` > 0; each gt has an orthonormal ``cam_R_m2c``
  (det +1, tolerance 1e-4), a finite ``cam_t_m2c`` with z > 0 and an integer ``obj_id``;
  ``scene_gt_info`` lists match the gt lists in length and have all keys.
* Per image: ``rgb/{im_id:06d}.jpg|.png`` and ``depth/{im_id:06d}.png`` (uint16) exist with the
  ``camera.json`` size; ``mask`` / ``mask_visib`` files exist for every gt_id, with the right size
  and only values {0, 255}; ``mask_visib`` is a subset of ``mask``; ``bbox_visib``,
  ``px_count_visib`` (from ``mask_visib``) and ``px_count_valid`` (from ``mask & depth > 0``) match
  ``scene_gt_info`` exactly; ``visib_fract`` agrees with the counts; ``px_count_all`` is at least
  the in-image silhouette; ``bbox_obj`` contains the in-image silhouette's box (both boxes are -1
  when nothing is visible). Image files with no matching annotation are reported too.

Each PNG is read once; images are checked in a thread pool (OpenCV decodes without the GIL).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from synthgen.dataset.bop_io import (
    IMAGE_NAME_RE,
    MASK_NAME_RE,
    camera_path,
    depth_path,
    image_folder,
    is_shard_dir,
    mask_path,
    mask_visib_path,
    model_path,
    models_info_path,
    rgb_path,
    scene_camera_path,
    scene_gt_info_path,
    scene_gt_path,
)
from synthgen.dataset.bop_reader import BopFileError, load_json_object
from synthgen.geometry import as_rotation
from synthgen.dataset.gt_info import EMPTY_BBOX, GT_INFO_KEYS, bbox_from_mask

__all__ = ["validate_dataset"]

CAMERA_KEYS = ("cx", "cy", "depth_scale", "fx", "fy", "height", "width")
MODEL_INFO_KEYS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
ROT_TOL = 1e-4
FRACT_TOL = 1e-6


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _num_list(x, n: int) -> bool:
    return isinstance(x, list) and len(x) == n and all(_is_num(v) for v in x)


def _fmt_ids(ids, limit: int = 10) -> str:
    ids = sorted(ids)
    s = ", ".join(str(i) for i in ids[:limit])
    return f"[{s}{', ...' if len(ids) > limit else ''}] ({len(ids)})"


class _Report:
    """Collects problems as ``relative/path: message`` lines."""

    def __init__(self, root: Path):
        self.root = root
        self.problems: list[str] = []

    def rel(self, path) -> str:
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def line(self, path, msg: str) -> str:
        return f"{self.rel(path)}: {msg}"

    def add(self, path, msg: str) -> None:
        self.problems.append(self.line(path, msg))


#: How validate words each kind of :class:`synthgen.dataset.bop_reader.BopFileError` of a JSON object file.
_LOAD_PROBLEMS = {"missing": "missing", "json": "invalid JSON ({})", "type": "top level is {}, expected dict"}


def _load(rep: _Report, path: Path):
    """Load a JSON object file as written (the reader's raw layer); report and return None when missing or malformed."""
    try:
        return load_json_object(path)
    except BopFileError as e:
        rep.add(path, _LOAD_PROBLEMS[e.kind].format(e.detail))
        return None


def _int_keys(rep: _Report, path: Path, data: dict) -> dict:
    """Map integer-string keys to ints; report keys that are not canonical non-negative integers."""
    out = {}
    for k, v in data.items():
        if isinstance(k, str) and k.isdigit() and str(int(k)) == k:
            out[int(k)] = v
        else:
            rep.add(path, f"key {k!r} is not an integer id")
    return out


def _check_camera(rep: _Report, root: Path):
    path = camera_path(root)
    cam = _load(rep, path)
    if cam is None:
        return None
    missing = [k for k in CAMERA_KEYS if k not in cam]
    if missing:
        rep.add(path, f"missing keys {missing}")
    for k in ("cx", "cy", "fx", "fy", "depth_scale"):
        if k in cam and not _is_num(cam[k]):
            rep.add(path, f"{k} is not a finite number: {cam[k]!r}")
    for k in ("fx", "fy", "depth_scale"):
        if k in cam and _is_num(cam[k]) and cam[k] <= 0:
            rep.add(path, f"{k} must be > 0, got {cam[k]}")
    size_ok = True
    for k in ("width", "height"):
        if k in cam and not (_is_int(cam[k]) and cam[k] > 0):
            rep.add(path, f"{k} must be a positive integer, got {cam[k]!r}")
            size_ok = False
    if size_ok and "width" in cam and "height" in cam:
        return int(cam["width"]), int(cam["height"])
    return None


def _check_rotation(R9) -> str | None:
    if not _num_list(R9, 9):
        return "cam_R_m2c must be 9 finite numbers"
    R = as_rotation(R9)
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > ROT_TOL:
        return f"cam_R_m2c is not orthonormal (max |R R^T - I| = {err:.2e})"
    det = np.linalg.det(R)
    if abs(det - 1.0) > ROT_TOL:
        return f"cam_R_m2c has det {det:.6f}, expected +1"
    return None


def _check_scene_json(rep, shard, cams, gts, infos, obj_uses):
    """Per-entry checks of the three scene JSON files; returns per-image usable (gts, infos)."""
    cam_p, gt_p, info_p = scene_camera_path(shard), scene_gt_path(shard), scene_gt_info_path(shard)
    loaded = [(n, p, d) for n, p, d in (("scene_camera.json", cam_p, cams), ("scene_gt.json", gt_p, gts),
                                          ("scene_gt_info.json", info_p, infos)) if d is not None]
    # Identical key sets.
    for i in range(len(loaded)):
        for j in range(i + 1, len(loaded)):
            (_, pa, da), (nb, _, db) = loaded[i], loaded[j]
            only_a, only_b = set(da) - set(db), set(db) - set(da)
            if only_a:
                rep.add(pa, f"im_ids {_fmt_ids(only_a)} missing from {nb}")
            if only_b:
                rep.add(pa, f"im_ids {_fmt_ids(only_b)} present in {nb} but not here")
    if cams is not None:
        for im_id in sorted(cams):
            c = cams[im_id]
            if not isinstance(c, dict):
                rep.add(cam_p, f"im_id {im_id}: entry is not an object")
                continue
            if not _num_list(c.get("cam_K"), 9):
                rep.add(cam_p, f"im_id {im_id}: cam_K must be 9 finite numbers")
            ds = c.get("depth_scale")
            if not (_is_num(ds) and ds > 0):
                rep.add(cam_p, f"im_id {im_id}: depth_scale must be a number > 0, got {ds!r}")
            if "cam_R_w2c" in c and not _num_list(c["cam_R_w2c"], 9):
                rep.add(cam_p, f"im_id {im_id}: cam_R_w2c must be 9 finite numbers")
            if "cam_t_w2c" in c and not _num_list(c["cam_t_w2c"], 3):
                rep.add(cam_p, f"im_id {im_id}: cam_t_w2c must be 3 finite numbers")
    good_gts, good_infos = {}, {}
    if gts is not None:
        for im_id in sorted(gts):
            lst = gts[im_id]
            if not isinstance(lst, list):
                rep.add(gt_p, f"im_id {im_id}: entry is not a list")
                continue
            good_gts[im_id] = lst
            for gt_id, gt in enumerate(lst):
                where = f"im_id {im_id} gt_id {gt_id}"
                if not isinstance(gt, dict):
                    rep.add(gt_p, f"{where}: annotation is not an object")
                    continue
                msg = _check_rotation(gt.get("cam_R_m2c"))
                if msg:
                    rep.add(gt_p, f"{where}: {msg}")
                t = gt.get("cam_t_m2c")
                if not _num_list(t, 3):
                    rep.add(gt_p, f"{where}: cam_t_m2c must be 3 finite numbers")
                elif t[2] <= 0:
                    rep.add(gt_p, f"{where}: cam_t_m2c z = {t[2]} is not > 0 (object behind the camera)")
                oid = gt.get("obj_id")
                if not _is_int(oid):
                    rep.add(gt_p, f"{where}: obj_id must be an integer, got {oid!r}")
                else:
                    obj_uses.setdefault(oid, rep.rel(gt_p) + f" im_id {im_id}")
    if infos is not None:
        for im_id in sorted(infos):
            lst = infos[im_id]
            if not isinstance(lst, list):
                rep.add(info_p, f"im_id {im_id}: entry is not a list")
                continue
            if im_id in good_gts and len(lst) != len(good_gts[im_id]):
                rep.add(info_p, f"im_id {im_id}: {len(lst)} entries but scene_gt.json has {len(good_gts[im_id])}")
            ok = []
            for gt_id, info in enumerate(lst):
                where = f"im_id {im_id} gt_id {gt_id}"
                if not isinstance(info, dict):
                    rep.add(info_p, f"{where}: entry is not an object")
                    ok.append(None)
                    continue
                missing = [k for k in GT_INFO_KEYS if k not in info]
                if missing:
                    rep.add(info_p, f"{where}: missing keys {missing}")
                    ok.append(None)
                    continue
                bad = [k for k in ("bbox_obj", "bbox_visib") if not (isinstance(info[k], list) and len(info[k]) == 4
                                                                     and all(_is_int(v) for v in info[k]))]
                bad += [k for k in ("px_count_all", "px_count_valid", "px_count_visib") if not _is_int(info[k])]
                if not _is_num(info["visib_fract"]):
                    bad.append("visib_fract")
                if bad:
                    rep.add(info_p, f"{where}: malformed values for {bad}")
                    ok.append(None)
                    continue
                ok.append(info)
            good_infos[im_id] = ok
    return good_gts, good_infos


def _read_png(rep, path, problems, size, dtype, what):
    """Read one image once; append problems; return the array or None."""
    if not path.is_file():
        problems.append(rep.line(path, f"missing {what}"))
        return None
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        problems.append(rep.line(path, f"unreadable {what}"))
        return None
    if dtype is not None and im.dtype != dtype:
        problems.append(rep.line(path, f"{what} has dtype {im.dtype}, expected {np.dtype(dtype).name}"))
        return None
    if dtype is not None and im.ndim != 2:
        problems.append(rep.line(path, f"{what} has {im.shape[2]} channels, expected 1"))
        return None
    if size is not None and (im.shape[1], im.shape[0]) != size:
        problems.append(rep.line(path, f"{what} is {im.shape[1]}x{im.shape[0]}, camera.json says {size[0]}x{size[1]}"))
        return None
    return im


def _check_image(rep: _Report, shard: Path, im_id: int, gts, infos, size):
    """All file checks of one image; returns its problem lines (in a fixed order)."""
    out: list[str] = []
    # RGB (any of .jpg / .png).
    cands = [p for p in (rgb_path(shard, im_id, "jpg"), rgb_path(shard, im_id, "png")) if p.is_file()]
    if not cands:
        out.append(rep.line(rgb_path(shard, im_id, "jpg"), "missing RGB image (.jpg or .png)"))
    else:
        _read_png(rep, cands[0], out, size, None, "RGB image")
    dp = depth_path(shard, im_id)
    depth = _read_png(rep, dp, out, size, np.uint16, "depth image")
    if gts is None:
        return out
    for gt_id in range(len(gts)):
        mp, vp = mask_path(shard, im_id, gt_id), mask_visib_path(shard, im_id, gt_id)
        masks = []
        for p, what in ((mp, "mask"), (vp, "visible mask")):
            m = _read_png(rep, p, out, size, np.uint8, what)
            if m is not None and ((m != 0) & (m != 255)).any():
                bad = np.unique(m[(m != 0) & (m != 255)])[:5].tolist()
                out.append(rep.line(p, f"{what} has values other than 0/255 (e.g. {bad})"))
                m = None
            masks.append(None if m is None else m > 0)
        mask, visib = masks
        info = infos[gt_id] if infos is not None and gt_id < len(infos) else None
        ip = scene_gt_info_path(shard)
        where = f"im_id {im_id} gt_id {gt_id}"
        if mask is not None and visib is not None and (visib & ~mask).any():
            out.append(rep.line(vp, f"mask_visib is not a subset of mask ({int((visib & ~mask).sum())} px outside)"))
        if info is None:
            continue
        n_all, n_valid, n_visib = info["px_count_all"], info["px_count_valid"], info["px_count_visib"]
        if visib is not None:
            bb = bbox_from_mask(visib)
            if bb != info["bbox_visib"]:
                out.append(rep.line(ip, f"{where}: bbox_visib {info['bbox_visib']} != {bb} from {rep.rel(vp)}"))
            cnt = int(np.count_nonzero(visib))
            if cnt != n_visib:
                out.append(rep.line(ip, f"{where}: px_count_visib {n_visib} != {cnt} from {rep.rel(vp)}"))
        if mask is not None:
            n_mask = int(np.count_nonzero(mask))
            if n_all < n_mask:
                out.append(rep.line(ip, f"{where}: px_count_all {n_all} < {n_mask} silhouette pixels in {rep.rel(mp)}"))
            if depth is not None:
                cnt = int(np.count_nonzero(mask & (depth > 0)))
                if cnt != n_valid:
                    out.append(rep.line(ip, f"{where}: px_count_valid {n_valid} != {cnt} from mask & depth > 0"))
            if n_visib > 0 and n_mask > 0 and info["bbox_obj"] != EMPTY_BBOX:
                x, y, w, h = info["bbox_obj"]
                mx, my, mw, mh = bbox_from_mask(mask)
                if mx < x or my < y or mx + mw > x + w or my + mh > y + h:
                    out.append(rep.line(ip, f"{where}: bbox_obj {info['bbox_obj']} does not contain the silhouette "
                                            f"box {[mx, my, mw, mh]} of {rep.rel(mp)}"))
        if n_visib == 0 and (info["bbox_obj"] != EMPTY_BBOX or info["bbox_visib"] != EMPTY_BBOX):
            out.append(rep.line(ip, f"{where}: nothing visible but bboxes are not [-1, -1, -1, -1]"))
        if n_visib > 0 and info["bbox_obj"] == EMPTY_BBOX:
            out.append(rep.line(ip, f"{where}: px_count_visib > 0 but bbox_obj is [-1, -1, -1, -1]"))
        expect = n_visib / n_all if n_all > 0 else 0.0
        if abs(info["visib_fract"] - expect) > FRACT_TOL:
            out.append(rep.line(ip, f"{where}: visib_fract {info['visib_fract']} != px_count_visib / px_count_all "
                                    f"= {expect:.6f}"))
    return out


def _check_orphans(rep: _Report, shard: Path, gts_by_im: dict, im_ids: set):
    """Image files whose im_id / gt_id has no annotation."""
    for sub, rx in (("rgb", IMAGE_NAME_RE), ("depth", IMAGE_NAME_RE), ("mask", MASK_NAME_RE),
                    ("mask_visib", MASK_NAME_RE)):
        d = image_folder(shard, sub)
        if not d.is_dir():
            continue
        for name in sorted(os.listdir(d)):
            m = rx.match(name)
            if not m:
                rep.add(d / name, "unexpected file name")
                continue
            im_id = int(m.group(1))
            if im_id not in im_ids:
                rep.add(d / name, f"im_id {im_id} is not in the scene JSON files")
            elif rx is MASK_NAME_RE and im_id in gts_by_im and int(m.group(2)) >= len(gts_by_im[im_id]):
                rep.add(d / name, f"gt_id {int(m.group(2))} has no annotation in scene_gt.json")


def validate_split(root, split: str = "train_pbr", workers: int | None = None):
    """``(problems, counts)`` of one split: every problem found, one line each (as
    :func:`validate_dataset`), and the ``{"shards", "images", "annotations"}`` it counted.

    Example: ``problems, counts = validate_split("out/lm", "train_pbr")``.
    """
    root = Path(root)
    rep = _Report(root)
    stats = {"shards": 0, "images": 0, "annotations": 0}
    if not root.is_dir():
        rep.add(root, "dataset folder does not exist")
        return rep.problems, stats
    size = _check_camera(rep, root)
    models_info = _load(rep, models_info_path(root))
    obj_uses: dict[int, str] = {}
    split_dir = root / split
    if not split_dir.is_dir():
        rep.add(split_dir, "split folder missing")
        shards = []
    else:
        shards = []
        for name in sorted(os.listdir(split_dir)):
            p = split_dir / name
            if is_shard_dir(p):
                shards.append(p)
            else:
                rep.add(p, "unexpected entry (shard folders are named with 6 digits)")
        if not shards:
            rep.add(split_dir, "no shard folders")
    workers = workers or min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for shard in shards:
            stats["shards"] += 1
            paths = (scene_camera_path(shard), scene_gt_path(shard), scene_gt_info_path(shard))
            raw = [_load(rep, p) for p in paths]
            cams, gts, infos = (None if d is None else _int_keys(rep, p, d) for d, p in zip(raw, paths))
            good_gts, good_infos = _check_scene_json(rep, shard, cams, gts, infos, obj_uses)
            im_ids = set().union(*(set(d) for d in (cams, gts, infos) if d is not None))
            stats["images"] += len(im_ids)
            stats["annotations"] += sum(len(v) for v in good_gts.values())
            ids = sorted(im_ids)
            results = pool.map(
                lambda i: _check_image(rep, shard, i, good_gts.get(i), good_infos.get(i), size), ids
            )
            for lines in results:
                rep.problems.extend(lines)
            _check_orphans(rep, shard, good_gts, im_ids)
    # Models.
    mi_path = models_info_path(root)
    if models_info is not None:
        info_ids = _int_keys(rep, mi_path, models_info)
    for oid in sorted(obj_uses):
        if models_info is not None:
            entry = info_ids.get(oid)
            if entry is None:
                rep.add(mi_path, f"no entry for obj_id {oid} (used in {obj_uses[oid]})")
            elif not isinstance(entry, dict):
                rep.add(mi_path, f"obj_id {oid}: entry is not an object")
            else:
                missing = [k for k in MODEL_INFO_KEYS if k not in entry]
                if missing:
                    rep.add(mi_path, f"obj_id {oid}: missing keys {missing}")
                d = entry.get("diameter")
                if "diameter" in entry and not (_is_num(d) and d > 0):
                    rep.add(mi_path, f"obj_id {oid}: diameter must be a number > 0, got {d!r}")
        mp = model_path(root, oid)
        if not mp.is_file():
            rep.add(mp, f"missing model for obj_id {oid} (used in {obj_uses[oid]})")
    return rep.problems, stats


def validate_dataset(root, split: str = "train_pbr") -> list[str]:
    """Every problem found in the BOP dataset at ``root`` (one line each); empty list = valid.

    Example: ``assert validate_dataset("out/lm_pbr") == []``.
    """
    return validate_split(root, split)[0]
