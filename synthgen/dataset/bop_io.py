"""BOP dataset file I/O: JSON in bop_toolkit's layout, depth/mask/RGB images and scenewise paths.

All writers create missing parent folders and write atomically (a temporary file in the same
folder, then ``os.replace``), so a crashed or killed writer never leaves a truncated file behind
under the final name.

Image conventions:

* depth: uint16 PNG holding ``round(depth_mm / depth_scale)``; ``depth_mm = value * depth_scale``;
  0 means "no depth".
* masks: uint8 PNG with values 0 / 255, read back as ``value > 0``.
* RGB: arrays are RGB in memory (OpenCV's BGR order is handled here), JPEG or PNG by extension.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from synthgen.errors import SynthgenError

class DatasetError(SynthgenError, ValueError):
    """A dataset on disk (or a reader's or exporter's argument) is not usable; the message is one line naming the
    file or folder. Still a ``ValueError``.

    Example: ``raise DatasetError(f"{root}: no such dataset folder")``.
    """


__all__ = [
    "DatasetError",
    "save_json",
    "json_safe",
    "load_json",
    "save_depth",
    "load_depth",
    "save_mask",
    "load_mask",
    "save_rgb",
    "load_rgb",
    "shard_dir",
    "IMAGE_FOLDERS",
    "image_folder",
    "rgb_path",
    "rgba_path",
    "depth_path",
    "mask_path",
    "mask_visib_path",
    "scene_camera_path",
    "scene_gt_path",
    "scene_gt_info_path",
    "camera_path",
    "MODELS_DIR",
    "MODELS_EVAL_DIR",
    "models_dir",
    "models_eval_dir",
    "models_info_path",
    "model_path",
    "TARGETS_FILE",
    "targets_path",
]

UINT16_MAX = 65535


# ----------------------------------------------------------------------------------------- atomic


@contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    Readers never see a half-written file. Used for every file synthgen writes whole (images, JSON,
    tar shards, checkpoints).

    Example::

        with atomic_path("out/ckpt.pt") as tmp:
            torch.save(state, tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # ATOMIC_TEMPORARY_GLOB
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


ATOMIC_TEMPORARY_GLOB = ".*.tmp"  # what atomic_path names its temporary: ".<name>.<random>.tmp"


def remove_atomic_temporaries(folder, recursive: bool = False) -> int:
    """Delete the temporaries a killed :func:`atomic_path` left in ``folder`` (in its subfolders too when ``recursive``).

    Only call this where no writer can be active (the caller owns the folder). Returns how many were removed.

    Example: ``remove_atomic_temporaries(tmp_shard_dir(root, "train_pbr", 0), recursive=True)``.
    """
    folder = Path(folder)
    found = folder.rglob(ATOMIC_TEMPORARY_GLOB) if recursive else folder.glob(ATOMIC_TEMPORARY_GLOB)
    removed = 0
    for path in list(found):
        if path.is_file():
            path.unlink(missing_ok=True)
            removed += 1
    return removed


def _atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


# ------------------------------------------------------------------------------------------- JSON


def json_safe(obj, nan_to_null: bool = True):
    """``obj`` with numpy scalars and arrays turned into Python numbers and lists, recursively, for ``json.dumps``.

    Dicts and lists (tuples become lists) are converted item by item; a numpy dict key becomes its
    Python value. ``nan_to_null`` writes NaN and infinities as ``None`` (``null``: valid JSON, as in
    the trainers' summaries); ``False`` leaves them, for ``json.dumps(..., allow_nan=False)`` to refuse.
    Anything else is returned as it is.

    Example: ``json.dumps(json_safe({"re": np.float32(1.5), "te": float("nan"), "t": np.zeros(3)}))``
    ``# '{"re": 1.5, "te": null, "t": [0.0, 0.0, 0.0]}'``.
    """
    if isinstance(obj, dict):
        return {(k.item() if isinstance(k, np.generic) else k): json_safe(v, nan_to_null) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v, nan_to_null) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist(), nan_to_null)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if nan_to_null and isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _dumps(value) -> str:
    return json.dumps(json_safe(value, nan_to_null=False), sort_keys=True, allow_nan=False)


def _key_order(key):
    """Sort integer-like keys numerically before any other keys (sorted as strings)."""
    s = str(key)
    try:
        return (0, int(s), "")
    except ValueError:
        return (1, 0, s)


def _format_json(data) -> str:
    """bop_toolkit ``inout.save_json`` text: one top-level entry per line, compact values."""
    if isinstance(data, dict):
        items = sorted(((str(k), v) for k, v in data.items()), key=lambda kv: _key_order(kv[0]))
        lines = [f"  {json.dumps(k)}: {_dumps(v)}" for k, v in items]
        return "{\n" + ",\n".join(lines) + ("\n" if lines else "") + "}"
    if isinstance(data, (list, tuple)):
        lines = [f"  {_dumps(v)}" for v in data]
        return "[\n" + ",\n".join(lines) + ("\n" if lines else "") + "]"
    return _dumps(data)


def save_json(path, data) -> None:
    """Save ``data`` as JSON in the BOP layout (as bop_toolkit's ``inout.save_json``).

    A top-level dict is written with its keys sorted (numerically for integer keys / integer
    strings), one ``"key": value`` entry per line, each value on one line with sorted nested keys;
    a top-level list gets one element per line. Numpy scalars and arrays are converted; NaN/inf
    raise ``ValueError``. The write is atomic.

    Example: ``save_json(shard / "scene_gt.json", {0: [{"obj_id": 1, "cam_R_m2c": R9, "cam_t_m2c": t3}]})``.
    """
    _atomic_write_bytes(path, _format_json(data).encode("utf-8"))


def _keys_to_int(pairs):
    return {(int(k) if k.lstrip("-").isdigit() else k): v for k, v in pairs}


def load_json(path, keys_to_int: bool = False):
    """Load a JSON file; with ``keys_to_int`` integer-string dict keys (at any depth) become ints.

    Example: ``scene_gt = load_json(shard / "scene_gt.json", keys_to_int=True)[0]``.
    """
    with open(path, "r", encoding="utf-8") as f:
        if keys_to_int:
            return json.load(f, object_pairs_hook=_keys_to_int)
        return json.load(f)


# ----------------------------------------------------------------------------------------- images


def _encode(path, im: np.ndarray, params=()) -> bytes:
    ext = Path(path).suffix.lower()
    if not ext:
        raise ValueError(f"{path}: no file extension to choose an image format")
    ok, buf = cv2.imencode(ext, im, list(params))
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a {im.dtype} {im.shape} image as {ext}")
    return buf.tobytes()


def _read(path, flags) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image")
    im = cv2.imread(str(path), flags)
    if im is None:
        raise ValueError(f"{path}: OpenCV could not decode the image")
    return im


def save_depth(path, depth_mm: np.ndarray, depth_scale: float) -> None:
    """Save a depth map in mm as a uint16 PNG of ``round(depth_mm / depth_scale)`` (0 stays 0).

    Raises ``ValueError`` for a non-positive ``depth_scale``, negative or non-finite depths, or a
    maximum depth that would overflow 65535 (the message names the max depth and the limit).

    Example: ``save_depth(depth_path(shard, 0), depth_mm, depth_scale=0.1)``.
    """
    depth_scale = float(depth_scale)
    if not (depth_scale > 0 and np.isfinite(depth_scale)):
        raise ValueError(f"{path}: depth_scale must be a positive number, got {depth_scale}")
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{path}: depth must be a 2-D (H, W) array, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{path}: depth contains NaN or inf; set missing depth to 0")
    if d.size and d.min() < 0:
        raise ValueError(f"{path}: depth contains negative values (min {d.min()} mm)")
    q = np.round(d / depth_scale)
    if q.size and q.max() > UINT16_MAX:
        raise ValueError(
            f"{path}: max depth {d.max():.3f} mm overflows uint16 at depth_scale {depth_scale} "
            f"(largest storable depth {UINT16_MAX * depth_scale:.3f} mm); use a larger depth_scale"
        )
    _atomic_write_bytes(path, _encode(path, q.astype(np.uint16)))


def load_depth(path, depth_scale: float) -> np.ndarray:
    """Load a BOP depth PNG as float64 millimetres (``value * depth_scale``; 0 = no depth).

    Example: ``depth_mm = load_depth(depth_path(shard, 0), scene_camera[0]["depth_scale"])``.
    """
    im = _read(path, cv2.IMREAD_UNCHANGED)
    if im.ndim != 2:
        raise ValueError(f"{path}: depth image has {im.shape[2]} channels, expected 1")
    return im.astype(np.float64) * float(depth_scale)


def save_mask(path, mask: np.ndarray) -> None:
    """Save a boolean mask as a 0/255 uint8 PNG.

    Example: ``save_mask(mask_visib_path(shard, im_id, gt_id), visib)``.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"{path}: mask must be 2-D (H, W), got shape {m.shape}")
    _atomic_write_bytes(path, _encode(path, np.where(m > 0, 255, 0).astype(np.uint8)))


def load_mask(path) -> np.ndarray:
    """Load a mask PNG as a bool (H, W) array (``value > 0``).

    Example: ``visib = load_mask(mask_visib_path(shard, 0, 0))``.
    """
    im = _read(path, cv2.IMREAD_UNCHANGED)
    if im.ndim == 3:
        im = im.max(axis=2)
    return im > 0


def save_rgb(path, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Save an RGB uint8 (H, W, 3) image (or a gray (H, W) one) as JPEG or PNG by extension.

    Example: ``save_rgb(rgb_path(shard, 0), image_rgb, jpeg_quality=95)``.
    """
    im = np.asarray(rgb)
    if im.dtype != np.uint8:
        raise ValueError(f"{path}: RGB image must be uint8, got {im.dtype}")
    if im.ndim == 3 and im.shape[2] == 3:
        im = cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2BGR)
    elif im.ndim != 2:
        raise ValueError(f"{path}: RGB image must be (H, W, 3) or (H, W), got shape {im.shape}")
    ext = Path(path).suffix.lower()
    if ext in (".jpg", ".jpeg"):
        params = (cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality))
    elif ext == ".png":
        params = ()
    else:
        raise ValueError(f"{path}: unsupported RGB extension {ext!r} (use .jpg, .jpeg or .png)")
    _atomic_write_bytes(path, _encode(path, im, params))


def save_rgba(path, rgba: np.ndarray) -> None:
    """Save a straight-alpha RGBA uint8 (H, W, 4) image as PNG (e.g. the object alone for re-pasting).

    Example: ``save_rgba(rgba_path(shard, 0), object_rgba(render))``.
    """
    im = np.asarray(rgba)
    if im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 4:
        raise ValueError(f"{path}: RGBA image must be uint8 (H, W, 4), got {im.dtype} {im.shape}")
    _atomic_write_bytes(path, _encode(path, cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGBA2BGRA)))


def load_rgba(path) -> np.ndarray:
    """Load an RGBA PNG written by :func:`save_rgba` as RGBA uint8. Example: ``load_rgba(p)[..., 3]``."""
    return cv2.cvtColor(_read(path, cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)


def load_rgb(path) -> np.ndarray:
    """Load an image as RGB uint8 (H, W, 3).

    Example: ``rgb = load_rgb(rgb_path(shard, 0))``.
    """
    return cv2.cvtColor(_read(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ------------------------------------------------------------------------------------------ paths


def split_root(path, split: str = "train_pbr") -> tuple[Path, str]:
    """``(dataset root, split)`` for a path that is a dataset folder (``split`` is used) or one of its
    split folders (``out/curriculum/train_junkshop`` -> ``(out/curriculum, "train_junkshop")``).

    Example: ``split_root("out/cars/val")  # (Path("out/cars"), "val")``.
    """
    path = Path(path)
    if not (path / split).is_dir() and (path.parent / "models").is_dir() and path.is_dir() and any(
            is_shard_dir(p) for p in path.iterdir()):
        return path.parent, path.name
    return path, split


def is_shard_dir(path) -> bool:
    """Whether ``path`` is a scenewise shard folder: a directory named with 6 digits.

    Example: ``is_shard_dir("out/lm/train_pbr/000000")  # True``.
    """
    path = Path(path)
    return path.is_dir() and path.name.isdigit() and len(path.name) == 6


def shard_ids(folder) -> list[int]:
    """Shard ids of a split folder (its 6-digit sub-folders), ascending; [] when the folder is missing.

    Example: ``shard_ids("out/lm/train_pbr")  # [0, 1]``.
    """
    folder = Path(folder)
    return sorted(int(p.name) for p in folder.iterdir() if is_shard_dir(p)) if folder.is_dir() else []


def shard_dir(root, split: str, shard_id: int) -> Path:
    """Folder of one scenewise shard: ``root/split/{shard_id:06d}``.

    Example: ``shard_dir("out/lm", "train_pbr", 3)  # out/lm/train_pbr/000003``.
    """
    return Path(root) / split / f"{int(shard_id):06d}"


#: The image folders of a shard: BOP's four and synthgen's ``rgba`` (the object alone, for re-pasting).
IMAGE_FOLDERS = ("rgb", "depth", "mask", "mask_visib", "rgba")


def image_folder(shard_dir, kind: str) -> Path:
    """``shard_dir/kind`` for one of :data:`IMAGE_FOLDERS`; ``ValueError`` for another name.

    Example: ``image_folder(shard, "mask_visib").is_dir()``.
    """
    if kind not in IMAGE_FOLDERS:
        raise ValueError(f"image folder must be one of {IMAGE_FOLDERS}, got {kind!r}")
    return Path(shard_dir) / kind


def rgb_path(shard_dir, im_id: int, ext: str = "jpg") -> Path:
    """``shard_dir/rgb/{im_id:06d}.{ext}`` (``ext`` with or without the dot).

    Example: ``rgb_path(shard, 7)  # .../rgb/000007.jpg``.
    """
    return image_folder(shard_dir, "rgb") / f"{int(im_id):06d}.{ext.lstrip('.')}"


def rgba_path(shard_dir, im_id: int) -> Path:
    """``shard_dir/rgba/{im_id:06d}.png``: the object alone, straight alpha (:func:`save_rgba`).

    Example: ``rgba_path(shard, 7)  # .../rgba/000007.png``.
    """
    return image_folder(shard_dir, "rgba") / f"{int(im_id):06d}.png"


def depth_path(shard_dir, im_id: int) -> Path:
    """``shard_dir/depth/{im_id:06d}.png``.

    Example: ``depth_path(shard, 7)  # .../depth/000007.png``.
    """
    return image_folder(shard_dir, "depth") / f"{int(im_id):06d}.png"


def mask_path(shard_dir, im_id: int, gt_id: int) -> Path:
    """``shard_dir/mask/{im_id:06d}_{gt_id:06d}.png`` (full silhouette).

    Example: ``mask_path(shard, 7, 0)  # .../mask/000007_000000.png``.
    """
    return image_folder(shard_dir, "mask") / f"{int(im_id):06d}_{int(gt_id):06d}.png"


def mask_visib_path(shard_dir, im_id: int, gt_id: int) -> Path:
    """``shard_dir/mask_visib/{im_id:06d}_{gt_id:06d}.png`` (visible part).

    Example: ``mask_visib_path(shard, 7, 1)  # .../mask_visib/000007_000001.png``.
    """
    return image_folder(shard_dir, "mask_visib") / f"{int(im_id):06d}_{int(gt_id):06d}.png"


def scene_camera_path(shard_dir) -> Path:
    """``shard_dir/scene_camera.json``.

    Example: ``load_json(scene_camera_path(shard), keys_to_int=True)``.
    """
    return Path(shard_dir) / "scene_camera.json"


def scene_gt_path(shard_dir) -> Path:
    """``shard_dir/scene_gt.json``.

    Example: ``load_json(scene_gt_path(shard), keys_to_int=True)``.
    """
    return Path(shard_dir) / "scene_gt.json"


def scene_gt_info_path(shard_dir) -> Path:
    """``shard_dir/scene_gt_info.json``.

    Example: ``load_json(scene_gt_info_path(shard), keys_to_int=True)``.
    """
    return Path(shard_dir) / "scene_gt_info.json"


def camera_path(root) -> Path:
    """``root/camera.json``.

    Example: ``cam = load_json(camera_path("out/lm"))``.
    """
    return Path(root) / "camera.json"


MODELS_DIR = "models"  # the meshes the images were rendered from (mm)
MODELS_EVAL_DIR = "models_eval"  # the meshes bop_toolkit's evaluation reads (same layout as models/)
TARGETS_FILE = "test_targets_bop19.json"  # bop_toolkit's targets_filename, at the dataset root


def models_dir(root) -> Path:
    """``root/models``: ``obj_{obj_id:06d}.ply`` and ``models_info.json``.

    Example: ``write_bop_models(models, models_dir("out/lm"))``.
    """
    return Path(root) / MODELS_DIR


def models_eval_dir(root) -> Path:
    """``root/models_eval``: the models bop_toolkit evaluates with (its ``get_model_params(..., "eval")``),
    laid out as ``models/``.

    Example: ``models_eval_dir("out/lm") / "models_info.json"``.
    """
    return Path(root) / MODELS_EVAL_DIR


def models_info_path(root) -> Path:
    """``root/models/models_info.json``.

    Example: ``info = load_json(models_info_path("out/lm"), keys_to_int=True)``.
    """
    return models_dir(root) / "models_info.json"


def targets_path(root) -> Path:
    """``root/test_targets_bop19.json``: the BOP test targets, ``[{"im_id", "inst_count", "obj_id", "scene_id"}]``.

    Example: ``load_targets(targets_path("out/lm"))``.
    """
    return Path(root) / TARGETS_FILE


IMAGE_NAME_RE = re.compile(r"^(\d{6})\.(jpg|png)$")  # an rgb/ or depth/ file: im_id, extension
MASK_NAME_RE = re.compile(r"^(\d{6})_(\d{6})\.png$")  # a mask/ or mask_visib/ file: im_id, gt_id
MODEL_NAME_RE = re.compile(r"^obj_(\d+)\.ply$")  # a models/ mesh: obj_id


def model_stem(obj_id: int) -> str:
    """The file stem of object ``obj_id`` in ``models/`` (its mesh ``.ply``, its texture ``.png``).

    Example: ``model_stem(1)  # 'obj_000001'``.
    """
    return f"obj_{int(obj_id):06d}"


def model_path(root, obj_id: int) -> Path:
    """``root/models/obj_{obj_id:06d}.ply``.

    Example: ``model_path("out/lm", 1)  # out/lm/models/obj_000001.ply``.
    """
    return models_dir(root) / f"{model_stem(obj_id)}.ply"
