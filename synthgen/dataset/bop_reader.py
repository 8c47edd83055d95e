"""The one reader of a scenewise BOP split: its frames as typed records (pure Python/numpy, no bpy).

Part of the dataset-I/O layer: file names and paths come from :mod:`synthgen.dataset.bop_io` (scene JSON
files, image folders) and :mod:`synthgen.dataset.shards` (the sidecar), the sidecar schema from
:mod:`synthgen.dataset.sidecar`. Every consumer of a split (``export-wds``, ``export-coco``, ``inspect``,
``validate``, the BOP19 score, the geometry check, the trainers' dataset and evaluation) reads it here.

Two layers:

* **raw**: :func:`load_json_object` loads one JSON object file as written and raises
  :class:`BopFileError` (its ``kind`` says what is wrong: ``"missing"``, ``"json"``, ``"type"``), so
  a checker such as ``synthgen validate`` can report the problem in its own words and go on;
* **typed**: :func:`read_shard` / :func:`read_split` give one :class:`Frame` per image (camera, GT
  lists as written, gt_info, sidecar entry, image paths), with the poses as arrays
  (:attr:`Frame.R` (n, 3, 3), :attr:`Frame.t` (n, 3)) and per-annotation :class:`GtInstance` records.
  No pixels are loaded.

The BOP targets file (``test_targets_bop19.json``) is read by :func:`load_targets`.

Example::

    for frame in read_split("out/lm", "train_pbr"):
        print(frame.key, frame.K[0, 0], frame.obj_ids, frame.rgb)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synthgen.dataset import bop_io
from synthgen.dataset.bop_io import DatasetError
from synthgen.dataset.sidecar import FrameLabels, InstanceLabels, instances_by_gt_id, read_sidecar

__all__ = ["RGB_EXTENSIONS", "BopFileError", "BopFileMissing", "load_json_object", "GtInstance", "Frame",
           "read_shard", "read_split", "split_scene_ids", "load_targets"]

#: RGB file extensions a frame may have, in the order they are looked for (BOP pbr: jpg, others: png).
RGB_EXTENSIONS = ("jpg", "png", "jpeg")


# ------------------------------------------------------------------------------------------- errors


class BopFileError(DatasetError):
    """A BOP file is missing or malformed; the message is one line ``"<path>: <what>"``.

    ``path`` the file, ``kind`` ``"missing"``, ``"json"`` (not JSON; ``detail`` the parser's message),
    ``"type"`` (not an object; ``detail`` the type's name) or ``"content"`` (``detail`` what is wrong).

    Example: ``except BopFileError as e: print(e.path, e.kind)``.
    """

    def __init__(self, path, kind: str, detail: str = ""):
        self.path, self.kind, self.detail = Path(path), kind, detail
        what = {"missing": "missing", "json": f"cannot parse JSON: {detail}",
                "type": "expected a JSON object keyed by im_id"}.get(kind, detail)
        super().__init__(f"{path}: {what}")


class BopFileMissing(BopFileError, FileNotFoundError):
    """A required BOP file (or split folder) does not exist; also a ``FileNotFoundError``.

    Example: ``raise BopFileMissing(scene_gt_path(shard), "missing")``.
    """


# ------------------------------------------------------------------------------------------ raw layer


def load_json_object(path) -> dict:
    """A JSON file whose top level is an object, as written (string keys); :class:`BopFileError` otherwise.

    Example: ``load_json_object(camera_path("out/lm"))["width"]``.
    """
    path = Path(path)
    data = _load_json_file(path)
    if not isinstance(data, dict):
        raise BopFileError(path, "type", type(data).__name__)
    return data


def _load_json_file(path: Path):
    """The JSON value of ``path``; :class:`BopFileMissing` without the file, :class:`BopFileError` when not JSON."""
    if not path.is_file():
        raise BopFileMissing(path, "missing")
    try:
        return bop_io.load_json(path)
    except (OSError, ValueError) as exc:
        raise BopFileError(path, "json", str(exc)) from exc


def _by_im_id(path: Path, data: dict) -> dict[int, object]:
    """A scene file's entries keyed by int im_id; a key that is not an integer is an error."""
    bad = [k for k in data if not k.isdigit()]
    if bad:
        raise BopFileError(path, "content", f"key {bad[0]!r} is not an integer id")
    return {int(k): v for k, v in data.items()}


def _scene_file(path: Path, required: bool) -> dict[int, object] | None:
    """A scene JSON file keyed by im_id; None when it is absent and not ``required``."""
    if not required and not path.is_file():
        return None
    return _by_im_id(path, load_json_object(path))


# -------------------------------------------------------------------------------------------- records


@dataclass(frozen=True)
class GtInstance:
    """One annotation of a frame: ``gt_id`` (its index in scene_gt), ``obj_id``, the pose ``R`` (3, 3) and
    ``t`` (3,) mm (model to camera), its ``info`` (scene_gt_info entry, None without one) and ``labels``
    (sidecar instance labels, None without them).

    Example: ``[(g.obj_id, g.t[2]) for g in frame.instances()]``.
    """

    gt_id: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    info: dict | None
    labels: InstanceLabels | None

    def visib_fract(self, missing: float = 1.0) -> float:
        """gt_info's ``visib_fract``, ``missing`` without one. Example: ``g.visib_fract(np.nan)``."""
        v = self.info.get("visib_fract") if isinstance(self.info, dict) else None
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else float(missing)


@dataclass(frozen=True)
class Frame:
    """One image of a scenewise split, as its files say (no pixels loaded).

    ``camera`` its scene_camera entry, ``gt`` its scene_gt list and ``gt_info`` its scene_gt_info list
    (None when the shard has no scene_gt_info.json), all as written (``gt`` is ``[]`` in a split without
    scene_gt.json); ``labels`` its sidecar entry (None without one); ``rgb`` / ``rgba`` the image files
    that exist (None when absent). Paths of the other files: :meth:`depth_path`, :meth:`mask_path`,
    :meth:`mask_visib_path`.

    Example: ``frame.key, frame.K, frame.R.shape  # '000000_000003', (3, 3), (2, 3, 3)``.
    """

    scene_id: int
    im_id: int
    shard_dir: Path
    camera: dict
    gt: list
    gt_info: list | None
    labels: FrameLabels | None
    rgb: Path | None
    rgba: Path | None

    @property
    def key(self) -> str:
        """``{scene_id:06d}_{im_id:06d}``, the webdataset sample key. Example: ``frame.key``."""
        return f"{self.scene_id:06d}_{self.im_id:06d}"

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) float64 intrinsics ``cam_K``. Example: ``frame.K[0, 0]  # fx``."""
        return np.asarray(self.camera["cam_K"], np.float64).reshape(3, 3)

    @property
    def obj_ids(self) -> np.ndarray:
        """(n,) int64 obj_id of each annotation. Example: ``(frame.obj_ids == 5).sum()``."""
        return np.asarray([int(g["obj_id"]) for g in self.gt], np.int64)

    @property
    def R(self) -> np.ndarray:
        """(n, 3, 3) float64 ``cam_R_m2c`` of each annotation. Example: ``frame.R[0]``."""
        return np.asarray([g["cam_R_m2c"] for g in self.gt], np.float64).reshape(-1, 3, 3)

    @property
    def t(self) -> np.ndarray:
        """(n, 3) float64 ``cam_t_m2c`` (mm) of each annotation. Example: ``frame.t[:, 2]  # depths``."""
        return np.asarray([g["cam_t_m2c"] for g in self.gt], np.float64).reshape(-1, 3)

    def instances(self) -> list[GtInstance]:
        """The annotations as :class:`GtInstance` records, in gt_id order.

        Example: ``[g for g in frame.instances() if g.visib_fract() >= 0.1]``.
        """
        infos = self.gt_info or []
        labels = instances_by_gt_id(self.labels)
        return [GtInstance(g, int(o), R, t, infos[g] if g < len(infos) else None, labels.get(g))
                for g, (o, R, t) in enumerate(zip(self.obj_ids, self.R, self.t))]

    def rgb_file(self) -> Path:
        """:attr:`rgb`, or :class:`BopFileMissing` naming the missing file. Example: ``frame.rgb_file().read_bytes()``."""
        if self.rgb is None:
            raise BopFileMissing(bop_io.rgb_path(self.shard_dir, self.im_id), "content", "missing (no .jpg or .png)")
        return self.rgb

    def depth_path(self) -> Path:
        """``depth/{im_id:06d}.png`` of the frame (it may not exist). Example: ``frame.depth_path().is_file()``."""
        return bop_io.depth_path(self.shard_dir, self.im_id)

    def mask_path(self, gt_id: int) -> Path:
        """The full-silhouette mask of annotation ``gt_id``. Example: ``load_mask(frame.mask_path(0))``."""
        return bop_io.mask_path(self.shard_dir, self.im_id, gt_id)

    def mask_visib_path(self, gt_id: int) -> Path:
        """The visible-part mask of annotation ``gt_id``. Example: ``load_mask(frame.mask_visib_path(0))``."""
        return bop_io.mask_visib_path(self.shard_dir, self.im_id, gt_id)


# ---------------------------------------------------------------------------------------------- reading


def _listing(folder: Path) -> set[str]:
    return set(os.listdir(folder)) if folder.is_dir() else set()


def _existing(paths, names: set[str]) -> Path | None:
    """The first of ``paths`` whose name is in the folder listing ``names``."""
    return next((p for p in paths if p.name in names), None)


def read_shard(shard_dir, require_gt: bool = True, require_gt_info: bool = False) -> list[Frame]:
    """The frames of one scenewise shard folder, in im_id order.

    The frames are the im_ids of ``scene_gt.json``, or of ``scene_camera.json`` when the shard has no
    scene_gt (allowed only without ``require_gt``: a test split without GT). ``scene_gt_info.json`` is
    optional unless ``require_gt_info``; when present its im_ids must be those of scene_gt. Raises
    :class:`BopFileError` (one line naming the file; :class:`BopFileMissing` for a missing one) for a
    missing or malformed scene file or sidecar, or a frame without a scene_camera entry.

    Example: ``[f.im_id for f in read_shard("out/lm/train_pbr/000000")]  # [0, 1, ...]``.
    """
    shard_dir = Path(shard_dir)
    cams = _scene_file(bop_io.scene_camera_path(shard_dir), required=True)
    gts = _scene_file(bop_io.scene_gt_path(shard_dir), required=require_gt)
    info_path = bop_io.scene_gt_info_path(shard_dir)
    infos = _scene_file(info_path, required=require_gt_info)
    labels = read_sidecar(shard_dir)
    if infos and gts is not None and set(infos) != set(gts):
        raise BopFileError(info_path, "content", "im_ids differ from scene_gt.json")
    im_ids = sorted(gts if gts is not None else cams)
    missing = [i for i in im_ids if i not in cams]
    if missing:
        raise BopFileError(bop_io.scene_camera_path(shard_dir), "content", f"no entry for im_id {missing[0]}")
    rgb_names = _listing(bop_io.image_folder(shard_dir, "rgb"))
    rgba_names = _listing(bop_io.image_folder(shard_dir, "rgba"))
    scene_id = int(shard_dir.name)
    return [Frame(scene_id, i, shard_dir, cams[i], gts[i] if gts is not None else [],
                  infos.get(i) if infos else None, labels.get(i),
                  _existing((bop_io.rgb_path(shard_dir, i, e) for e in RGB_EXTENSIONS), rgb_names),
                  _existing([bop_io.rgba_path(shard_dir, i)], rgba_names))
            for i in im_ids]


def split_scene_ids(root, split: str = "train_pbr") -> list[int]:
    """The scene ids (6-digit shard folders) of ``root/split``, ascending.

    Raises :class:`BopFileMissing` without the split folder and :class:`BopFileError` when it holds no
    scene folder.

    Example: ``split_scene_ids("out/lm")  # [0, 1]``.
    """
    folder = Path(root) / split
    if not folder.is_dir():
        raise BopFileMissing(root, "content", f"no '{split}' split folder (is it a BOP dataset?)")
    ids = bop_io.shard_ids(folder)
    if not ids:
        raise BopFileError(folder, "content", "holds no scene folders (000000, 000001, ...)")
    return ids


def read_split(root, split: str = "train_pbr", scene_ids=None, require_gt: bool = True,
               require_gt_info: bool = False) -> list[Frame]:
    """Every frame of a scenewise split (or of its scenes ``scene_ids``), sorted by (scene_id, im_id).

    :func:`split_scene_ids` and :func:`read_shard` per scene, with their errors.

    Example: ``[f.key for f in read_split("out/lm")]  # ['000000_000000', ...]``.
    """
    ids = split_scene_ids(root, split) if scene_ids is None else sorted(int(s) for s in scene_ids)
    return [frame for sid in ids
            for frame in read_shard(bop_io.shard_dir(root, split, sid), require_gt, require_gt_info)]


def load_targets(path) -> dict[tuple[int, int, int], int]:
    """``{(scene_id, im_id, obj_id): inst_count}`` of a BOP targets file (``test_targets_bop19.json``, a list of
    ``{"im_id", "inst_count", "obj_id", "scene_id"}``); ``path`` the file or a dataset folder (its
    :func:`synthgen.dataset.bop_io.targets_path`).

    Entries of the same image and object add up; ``inst_count`` defaults to 1. Raises :class:`BopFileMissing`
    for a missing file and :class:`BopFileError` (one line) for one that is not such a list.

    Example: ``load_targets("/data/lm/test_targets_bop19.json")[(2, 0, 2)]  # 1``.
    """
    path = Path(path)
    path = bop_io.targets_path(path) if path.is_dir() else path
    data = _load_json_file(path)
    if not isinstance(data, list):
        raise BopFileError(path, "content", f"expected a JSON list of targets, got {type(data).__name__}")
    out: dict[tuple[int, int, int], int] = {}
    for i, e in enumerate(data):
        try:
            key = (int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"]))
            out[key] = out.get(key, 0) + int(e.get("inst_count", 1))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise BopFileError(path, "content", f"entry {i} is not an object with integer scene_id, im_id, "
                                                "obj_id and inst_count") from None
    return out
