"""PyTorch dataset over synthgen/BOP shards: object crops, poses, keypoints, pose groups and augmentation.

:class:`BopShards` yields one item per annotation: the image cropped around the instance (``crop="bbox"``:
a square of side ``max(w, h) * bbox_pad``) or the whole image, resized to ``image_size``, with its visible
mask, the crop's intrinsics ``K' = A @ K`` (``A`` the affine map from source to crop pixels, OpenCV pixel
centres), the GT pose and projected keypoints. Augmentation (:class:`AugmentConfig`: background,
occluder, colour jitter) is a pure function of ``(seed, epoch, index)``: call :meth:`BopShards.set_epoch`
before each epoch. Occluders change the image only; their pixels come back as ``occluder_mask``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from omegaconf import OmegaConf
from torch.utils.data import DataLoader, Dataset

from synthgen.dataset import bop_io
from synthgen.dataset.bop_io import shard_ids, split_root
from synthgen.generate.backgrounds import PhotoBackgrounds, paste_object, procedural_background
from synthgen.dataset.bop_reader import Frame, read_shard
from synthgen.labels.keypoints import KEYPOINT_ORDERS, load_keypoints, ordered_keypoints
from synthgen.labels.prepare import KEYPOINTS_FILE, dataset_labels_dir, object_labels_dir
from synthgen.dataset.shards import sidecar_path
from synthgen.dataset.sidecar import instance_aspect, keypoint_sets, pose_group

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "KEYPOINT_SETS", "AugmentConfig", "THESIS_OCCLUDER_FRAC",
           "occluder_sizes_px", "BopShards", "ShardSet", "config_shards", "head_objects", "make_loader",
           "symmetric_keypoints_2d",
           "crop_affine", "jitter_box", "letterbox_affine", "normalize_image", "warp_image", "project", "denormalize"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
KEYPOINT_SETS = ("thesis", "fps8", "random18", "bbox8")

_MEAN = np.asarray(IMAGENET_MEAN, np.float32)
_STD = np.asarray(IMAGENET_STD, np.float32)


@dataclass
class AugmentConfig:
    """Training-time augmentation; sizes are in pixels of the output (crop) image.

    Example: ``BopShards("out/voc", augment=AugmentConfig(background_prob=0.5, occlusion_prob=0.2))``.
    """

    background_prob: float = 0.0
    backgrounds_dir: str = ""
    occlusion_prob: float = 0.2
    occlusion_min_px: float = 10.0
    occlusion_max_px: float = 40.0
    occlusion_patch_prob: float = 0.5
    occlusion_around_keypoints: bool = False
    occlusion_keypoint_scale: float = 1.0
    hue: float = 0.05
    saturation: float = 0.3
    exposure: float = 0.3
    box_shift: float = 0.0
    box_scale: float = 0.0

    def __post_init__(self):
        for name in ("background_prob", "occlusion_prob", "occlusion_patch_prob"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {v}")
        if not 0 < float(self.occlusion_min_px) <= float(self.occlusion_max_px):
            raise ValueError(f"AugmentConfig: need 0 < occlusion_min_px <= occlusion_max_px, got "
                             f"{self.occlusion_min_px}, {self.occlusion_max_px}")
        for name in ("occlusion_keypoint_scale", "hue", "saturation", "exposure", "box_shift"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"AugmentConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= float(self.box_scale) < 1.0:
            raise ValueError(f"AugmentConfig.box_scale must be in [0, 1), got {self.box_scale}")

    @classmethod
    def from_section(cls, section, image_size: int) -> "AugmentConfig | None":
        """A trainer's ``augment`` section (a method's own keys left out) → AugmentConfig for ``image_size`` px inputs
        (None when not ``enabled``).

        Example: ``AugmentConfig.from_section({"occlusion_min_frac": 0.05, "occlusion_max_frac": 0.2}, 64)``.
        """
        d = OmegaConf.to_container(section, resolve=True) if OmegaConf.is_config(section) else dict(section)
        if not d.pop("enabled", True):
            return None
        lo, hi = occluder_sizes_px(d.pop("occlusion_min_frac"), d.pop("occlusion_max_frac"), image_size)
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names}, occlusion_min_px=lo, occlusion_max_px=hi)


# Thesis §3.4.3: occluders of 10 to 40 px on the 224 px network input, as fractions of the input side.
THESIS_OCCLUDER_FRAC = (10.0 / 224.0, 40.0 / 224.0)


def occluder_sizes_px(min_frac: float, max_frac: float, image_size) -> tuple[float, float]:
    """Occluder size range ``(min_px, max_px)`` for inputs of ``image_size`` px (an int or ``(H, W)``).

    Example: ``occluder_sizes_px(*THESIS_OCCLUDER_FRAC, 224)  # (10.0, 40.0); at 64 px (2.86, 11.4)``.
    """
    side = float(image_size if np.isscalar(image_size) else max(image_size))
    return max(1.0, float(min_frac) * side), max(1.0, float(max_frac) * side)


def symmetric_keypoints_2d(keypoints_3d: torch.Tensor, keypoints_2d: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                           t: torch.Tensor, symmetries: torch.Tensor) -> torch.Tensor:
    """Keypoint targets (B, S, N, 2) under each symmetric copy of the GT pose; candidate 0 is ``keypoints_2d``.

    Example: ``uv = symmetric_keypoints_2d(b["keypoints_3d"], b["keypoints_2d"], b["K"], b["R"], b["t"], sym[oi])``.
    """
    from .geometry import project_points_torch

    dt = keypoints_2d.dtype
    sym = symmetries.to(device=keypoints_2d.device, dtype=dt)
    P = keypoints_3d.to(device=keypoints_2d.device, dtype=dt)
    B, S, N = P.shape[0], sym.shape[1], P.shape[1]
    Ps = P[:, None] @ sym[..., :3, :3].transpose(-1, -2) + sym[:, :, None, :3, 3]  # (B, S, N, 3)
    uv = project_points_torch(Ps.reshape(B, S * N, 3), K.to(Ps), R.to(Ps), t.to(Ps)).view(B, S, N, 2)
    return torch.cat([keypoints_2d[:, None], uv[:, 1:]], 1)  # the identity: the GT exactly


def jitter_box(rng: np.random.Generator, bbox, shift: float, scale: float) -> list[float]:
    """``bbox`` ``[x, y, w, h]`` with its centre moved by uniform ``[-shift, shift]`` of ``w`` and ``h`` and both
    sides multiplied by one factor uniform in ``[1 - scale, 1 + scale]``.

    Example: ``jitter_box(np.random.default_rng(0), [40, 50, 80, 30], 0.1, 0.15)``.
    """
    x, y, w, h = (float(v) for v in bbox)
    dx, dy = rng.uniform(-shift, shift, 2) if shift else (0.0, 0.0)
    s = float(rng.uniform(1.0 - scale, 1.0 + scale)) if scale else 1.0
    cx, cy = x + w / 2.0 + dx * w, y + h / 2.0 + dy * h
    return [cx - s * w / 2.0, cy - s * h / 2.0, s * w, s * h]


def normalize_image(rgb: np.ndarray) -> torch.Tensor:
    """uint8 RGB (H, W, 3) → ImageNet-normalised float32 tensor (3, H, W), as :class:`BopShards` items.

    Example: ``x = normalize_image(warp_image(rgb, A, (128, 128)))[None]``.
    """
    f = (np.asarray(rgb, np.float32) / 255.0 - _MEAN) / _STD
    return torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1)))


def letterbox_affine(src_hw, side: int) -> np.ndarray:
    """3x3 affine from source pixels to a ``side x side`` letterbox (scale ``side / max(H, W)``, centred bars).

    Example: ``A = letterbox_affine((480, 640), 128); A @ [319.5, 239.5, 1]  # [63.5, 63.5, 1]``.
    """
    H, W = int(src_hw[0]), int(src_hw[1])
    s = float(side) / max(H, W)
    ox, oy = (side - s * W) / 2.0, (side - s * H) / 2.0
    return np.array([[s, 0.0, s * 0.5 - 0.5 + ox], [0.0, s, s * 0.5 - 0.5 + oy], [0.0, 0.0, 1.0]])


def crop_affine(bbox, src_size, out_size, crop: str = "bbox", pad: float = 1.3) -> np.ndarray:
    """3x3 affine map from source pixels to output pixels (OpenCV pixel-centre convention).

    Example: ``A = crop_affine([40, 51, 80, 29], (120, 160), (128, 128)); K_crop = A @ K``.
    """
    Ho, Wo = int(out_size[0]), int(out_size[1])
    if crop == "full":
        Hs, Ws = int(src_size[0]), int(src_size[1])
        sx, sy = Wo / Ws, Ho / Hs
        return np.array([[sx, 0.0, (sx - 1.0) / 2.0], [0.0, sy, (sy - 1.0) / 2.0], [0.0, 0.0, 1.0]])
    if crop != "bbox":
        raise ValueError(f"crop must be 'bbox' or 'full', got {crop!r}")
    x, y, w, h = (float(v) for v in bbox)
    cx, cy = x + w / 2.0, y + h / 2.0
    side = max(max(w, h) * float(pad), 1.0)
    T = np.array([[1.0, 0.0, -(cx - side / 2.0)], [0.0, 1.0, -(cy - side / 2.0)], [0.0, 0.0, 1.0]])
    S = np.array([[Wo / side, 0.0, -0.5], [0.0, Ho / side, -0.5], [0.0, 0.0, 1.0]])
    return S @ T


def project(points, K, R, t) -> np.ndarray:
    """Pinhole projection of (N, 3) model points with pose ``(R, t)`` (model→camera, mm): (N, 2) pixels.

    Example: ``uv = project(item["keypoints_3d"], item["K"], item["R"], item["t"])``.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3) @ np.asarray(R, np.float64).reshape(3, 3).T
    P = P + np.asarray(t, np.float64).reshape(1, 3)
    hom = P @ np.asarray(K, np.float64).reshape(3, 3).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return hom[:, :2] / hom[:, 2:3]


def denormalize(image: torch.Tensor) -> np.ndarray:
    """Undo the ImageNet normalisation of an item's ``image`` (3, H, W): uint8 RGB (H, W, 3), for display.

    Example: ``cv2.imwrite("x.png", denormalize(item["image"])[..., ::-1])``.
    """
    x = image.detach().cpu().numpy().transpose(1, 2, 0) * _STD + _MEAN
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)


def warp_image(img: np.ndarray, A: np.ndarray, out_size, nearest: bool = False) -> np.ndarray:
    """Warp ``img`` with the 3x3 affine ``A`` (source → output) onto ``out_size`` (H, W), black outside the source.

    Example: ``crop = warp_image(rgb, crop_affine(bbox, None, (128, 128)), (128, 128))``.
    """
    Ho, Wo = int(out_size[0]), int(out_size[1])
    if not nearest:
        shrink = 1.0 / max(min(abs(A[0, 0]), abs(A[1, 1])), 1e-9)
        if shrink > 1.25:
            # Blur only the source region that the crop covers (plus a margin), then warp.
            sigma = (shrink - 1.0) / 2.0
            inv = np.linalg.inv(A)
            corners = np.array([[-0.5, -0.5, 1], [Wo - 0.5, -0.5, 1], [-0.5, Ho - 0.5, 1], [Wo - 0.5, Ho - 0.5, 1]]) @ inv.T
            m = int(math.ceil(3 * sigma)) + 2
            H, W = img.shape[:2]
            x0 = int(np.clip(math.floor(corners[:, 0].min()) - m, 0, W))
            x1 = int(np.clip(math.ceil(corners[:, 0].max()) + m + 1, 0, W))
            y0 = int(np.clip(math.floor(corners[:, 1].min()) - m, 0, H))
            y1 = int(np.clip(math.ceil(corners[:, 1].max()) + m + 1, 0, H))
            if x1 > x0 and y1 > y0:
                roi = cv2.GaussianBlur(np.ascontiguousarray(img[y0:y1, x0:x1]), (0, 0), sigma)
                A = A @ np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
                img = roi
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(img, np.ascontiguousarray(A[:2]).astype(np.float64), (Wo, Ho), flags=flags,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _warp_rgba(rgba: np.ndarray, A: np.ndarray, out_size) -> np.ndarray:
    """Warp straight-alpha RGBA uint8 via premultiplied colour, so edges get no dark fringe."""
    f = rgba.astype(np.float32)
    a = f[..., 3:4] / 255.0
    pre = np.concatenate([f[..., :3] * a, f[..., 3:4]], axis=-1)
    w = warp_image(pre, A, out_size)
    alpha = w[..., 3:4]
    rgb = np.divide(w[..., :3] * 255.0, alpha, out=np.zeros_like(w[..., :3]), where=alpha > 1e-3)
    out = np.concatenate([rgb, alpha], axis=-1)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


class BopShards(Dataset):
    """One item per annotation of a BOP dataset's split (see the module docstring for the geometry); several
    datasets are a :class:`ShardSet` of one each.

    Example::

        ds = BopShards("out/lm", shards=[0, 1], image_size=(128, 128), keypoint_set="random18",
                       augment=AugmentConfig())
        ds.set_epoch(0)
        item = ds[0]; item["image"].shape  # (3, 128, 128)
    """

    def __init__(self, root, split: str = "train_pbr", shards=None, obj_ids=None, image_size=(128, 128),
                 crop: str = "bbox", bbox_pad: float = 1.3, keypoint_set: str | None = "thesis", augment=None,
                 seed: int = 0, min_visib_fract: float = 0.0, context_size: int = 0, context_window: int = 0,
                 keypoint_order: str = "stored"):
        super().__init__()
        self.root, self.split = split_root(Path(root), split)  # a split folder (out/lm/train_pbr) works as a root
        if crop not in ("bbox", "full"):
            raise ValueError(f"BopShards: crop must be 'bbox' or 'full', got {crop!r}")
        if keypoint_set is not None and keypoint_set not in KEYPOINT_SETS:
            raise ValueError(f"BopShards: keypoint_set must be one of {KEYPOINT_SETS} or None, got {keypoint_set!r}")
        if keypoint_order not in KEYPOINT_ORDERS:
            raise ValueError(f"BopShards: keypoint_order must be one of {KEYPOINT_ORDERS}, got {keypoint_order!r}")
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        if min(self.image_size) < 1:
            raise ValueError(f"BopShards: image_size must be positive, got {image_size}")
        if bbox_pad <= 0:
            raise ValueError(f"BopShards: bbox_pad must be positive, got {bbox_pad}")
        self.crop = crop
        self.bbox_pad = float(bbox_pad)
        self.keypoint_set = keypoint_set
        self.keypoint_order = keypoint_order
        self.augment = augment
        self.seed = int(seed)
        self.min_visib_fract = float(min_visib_fract)
        self.context_size = int(context_size)
        self.context_window = min(int(context_window), self.context_size)
        self.obj_ids = None if obj_ids is None else sorted({int(i) for i in obj_ids})
        self._epoch = torch.zeros(1, dtype=torch.int64).share_memory_()
        self._photos = None
        if self.augment is not None and self.augment.backgrounds_dir:
            self._photos = PhotoBackgrounds(self.augment.backgrounds_dir)

        if not (self.root / self.split).is_dir():
            raise FileNotFoundError(f"BopShards: no '{self.split}' folder in {self.root}")
        info_path = bop_io.models_info_path(self.root)
        self.models_info: dict[int, dict] = bop_io.load_json(info_path, keys_to_int=True) if info_path.is_file() else {}

        self._kp_cache: dict[int, dict] = {}
        self._kp_perms: dict[int, dict] = {}  # per aspect: thesis channel k = stored point perm[k]
        self._kp_stored_n: dict[int, dict] = {}  # per aspect: the number of stored thesis points
        self._points_cache: dict[tuple[int, int], np.ndarray] = {}
        self.records: list[dict] = []
        self._groups: dict[int, list[int]] = {}
        frames = None
        if isinstance(shards, Mapping):
            frames = {int(s): {int(i) for i in ims} for s, ims in shards.items()}
        wanted = None if shards is None else sorted({int(s) for s in shards})
        available = shard_ids(self.root / self.split)
        missing = [s for s in wanted or [] if s not in available]
        if missing:
            raise FileNotFoundError(f"BopShards: shard(s) {missing} not found in {self.root / self.split}")
        for sid in available if wanted is None else wanted:
            self._index_shard(sid, None if frames is None else frames.get(sid, set()))
        if not self.records:
            raise ValueError(f"BopShards: no annotations selected in {self.root} (split {self.split}, "
                             f"shards {wanted}, obj_ids {self.obj_ids}, min_visib_fract {self.min_visib_fract})")
        for i, rec in enumerate(self.records):
            if rec["pose_group"] >= 0:
                self._groups.setdefault(rec["pose_group"], []).append(i)

    def _keypoints(self, obj_id: int) -> dict:
        if obj_id not in self._kp_cache:
            path = object_labels_dir(dataset_labels_dir(self.root), obj_id) / KEYPOINTS_FILE
            if not path.is_file():
                raise FileNotFoundError(f"BopShards: keypoint_set={self.keypoint_set!r} needs {path} (render with "
                                        "labels.enabled=true, or use keypoint_set=None)")
            stored = load_keypoints(path)
            self._kp_cache[obj_id], self._kp_perms[obj_id] = ordered_keypoints(stored, self.keypoint_order)
            self._kp_stored_n[obj_id] = {a: len(v) for a, v in stored.get("thesis", {}).items()}
        return self._kp_cache[obj_id]

    def _keypoints_3d(self, obj_id: int, aspect: int) -> np.ndarray:
        if self.keypoint_set is None:
            return np.zeros((0, 3), np.float32)
        kps = self._keypoints(obj_id)
        if self.keypoint_set not in kps:
            raise KeyError(f"BopShards: keypoint set {self.keypoint_set!r} missing for obj {obj_id} in "
                           f"{self.root}/labels (has {sorted(kps)})")
        pts = kps[self.keypoint_set]
        if self.keypoint_set == "thesis":
            if aspect not in pts:
                raise KeyError(f"BopShards: obj {obj_id} in {self.root} has no thesis keypoints for aspect "
                               f"{aspect} (the sidecar must give every annotation an aspect)")
            pts = pts[aspect]
        return np.asarray(pts, np.float32).reshape(-1, 3)

    def _index_shard(self, sid: int, keep=None) -> None:
        shard = bop_io.shard_dir(self.root, self.split, sid)
        for frame in read_shard(shard, require_gt_info=True):
            if keep is not None and frame.im_id not in keep:
                continue
            if frame.rgb is None:
                raise FileNotFoundError(f"BopShards: no rgb image for im_id {frame.im_id} in "
                                        f"{bop_io.image_folder(shard, 'rgb')}")
            self._index_frame(frame)

    def _index_frame(self, frame: Frame) -> None:
        group = pose_group(frame.labels)
        if group is not None:
            gid, member, gsize = int(group["id"]), int(group.get("member", 0)), int(group.get("size", 1))
        else:
            gid, member, gsize = -1, 0, 1
        K = frame.K
        for inst in frame.instances():
            if self.obj_ids is not None and inst.obj_id not in self.obj_ids:
                continue
            info = inst.info or {}
            visib = inst.visib_fract()
            if visib < self.min_visib_fract:
                continue
            bbox = [float(v) for v in info.get("bbox_obj", [-1, -1, -1, -1])]
            if self.crop == "bbox" and (bbox[2] <= 0 or bbox[3] <= 0):
                continue
            aspect = instance_aspect(inst.labels)
            uv, vis = self._sidecar_keypoints(frame, inst, aspect)
            self.records.append({
                "root": str(self.root), "scene_id": frame.scene_id, "im_id": frame.im_id,
                "gt_id": inst.gt_id, "obj_id": inst.obj_id, "visib_fract": visib, "bbox_obj": bbox,
                "bbox_visib": [float(v) for v in info.get("bbox_visib", bbox)],
                "K": K, "R": inst.R, "t": inst.t,
                "aspect": aspect, "pose_group": gid,
                "group_member": member, "group_size": gsize,
                "keypoints_uv": uv, "keypoints_visible": vis,
                "rgb": str(frame.rgb), "mask_visib": str(frame.mask_visib_path(inst.gt_id)),
                "rgba": str(frame.rgba) if frame.rgba is not None else None,
            })

    def _sidecar_keypoints(self, frame: Frame, inst, aspect: int):
        """``(uv (N, 2) or None, visible (N,))`` of the instance's sidecar keypoints of ``keypoint_set``."""
        n = len(self._keypoints_3d(inst.obj_id, aspect))
        kp_lab = keypoint_sets(inst.labels).get(self.keypoint_set) if self.keypoint_set else None
        if not kp_lab:
            return None, np.zeros(n, bool)
        uv = np.asarray(kp_lab["uv"], np.float64).reshape(-1, 2)
        vis = np.asarray(kp_lab["visible"], bool).reshape(-1)
        perm = self._kp_perms.get(inst.obj_id, {}).get(aspect) if self.keypoint_set == "thesis" else None
        stored = n if perm is None else self._kp_stored_n[inst.obj_id][aspect]  # the sidecar lists all stored points
        if len(uv) != stored or len(vis) != stored:
            raise ValueError(f"BopShards: {sidecar_path(frame.shard_dir)} im {frame.im_id} gt {inst.gt_id}: "
                             f"{len(uv)} sidecar {self.keypoint_set} keypoints but {stored} in labels/obj_{inst.obj_id:06d}")
        return (uv, vis) if perm is None else (uv[perm], vis[perm])  # keypoint_order's channels

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch that, with ``seed`` and the index, determines the augmentation (shared with workers)."""
        self._epoch.fill_(int(epoch))

    @property
    def epoch(self) -> int:
        """The current augmentation epoch. Example: ``ds.epoch``."""
        return int(self._epoch.item())

    def group_indices(self) -> dict[int, list[int]]:
        """Pose group id (the sidecar's) → item indices (ascending), only for items in a pose group.

        Example: ``for gid, idx in ds.group_indices().items(): batch = [ds[i] for i in idx]``.
        """
        return {g: list(v) for g, v in self._groups.items()}

    def diameter(self, obj_id: int) -> float:
        """Model diameter in mm from ``models_info.json``. Example: ``ds.diameter(1)``."""
        obj_id = int(obj_id)
        if obj_id not in self.models_info:
            raise KeyError(f"BopShards: obj_id {obj_id} not in models_info.json of {self.root}")
        return float(self.models_info[obj_id]["diameter"])

    def symmetry_tensor(self, obj_ids) -> torch.Tensor:
        """Discrete symmetries of ``obj_ids`` (identity first, from models_info) as a float32 tensor (n_obj, S, 4, 4),
        for symmetry-aware losses.

        Example: ``sym = ds.symmetry_tensor([1, 6]); sym.shape  # (2, 2, 4, 4): eggbox has 2``.
        """
        from synthgen.pose.metrics import symmetry_transformations

        rows = []
        for o in obj_ids:
            info = dict(self.models_info.get(int(o), {}))
            info.pop("symmetries_continuous", None)
            syms = symmetry_transformations(info)
            M = np.tile(np.eye(4), (len(syms), 1, 1))
            M[:, :3, :3] = np.stack([s["R"] for s in syms])
            M[:, :3, 3] = np.stack([s["t"] for s in syms])
            rows.append(M)
        return _padded_symmetries(rows)

    def keypoints_3d(self, obj_id: int, aspect: int = -1) -> np.ndarray:
        """(N, 3) mm model keypoints of this dataset's ``keypoint_set`` for ``obj_id`` (``aspect`` for ``thesis``)."""
        return self._keypoints_3d(int(obj_id), int(aspect))

    def metric_model(self, obj_id: int, n: int = 1000) -> dict:
        """``{"pts", "diameter", "symmetric", "syms"}`` of an object for :func:`synthgen.pose.metrics.evaluate_poses`.

        Example: ``models = {o: ds.metric_model(o) for o in (1, 6)}; evaluate_poses(records, models)``.
        """
        from synthgen.pose.metrics import metric_model

        obj_id = int(obj_id)
        return metric_model(self.model_points(obj_id, n), {**self.models_info.get(obj_id, {}),
                                                           "diameter": self.diameter(obj_id)})

    def model_points(self, obj_id: int, n: int = 1000) -> np.ndarray:
        """(n, 3) float32 model points in mm for metrics (ADD): :func:`synthgen.pose.metrics.metric_points` of the
        object's PLY with the obj_id as seed (a fixed random subset of its vertices, completed with
        area-weighted surface samples on a mesh with fewer). Cached.

        Example: ``pts = ds.model_points(1, n=500)``.
        """
        obj_id, n = int(obj_id), int(n)
        key = (obj_id, n)
        if key not in self._points_cache:
            from synthgen.pose.metrics import metric_points
            from synthgen.models import load_models

            model = load_models(self.root / "models", obj_ids=[obj_id])[0]
            self._points_cache[key] = metric_points(model.vertices, model.faces, n, seed=obj_id)
        return self._points_cache[key].copy()

    def _seeds(self, index: int, *stream: int) -> np.random.SeedSequence:
        return np.random.SeedSequence([self.seed & 0xFFFFFFFF, self.epoch & 0xFFFFFFFF, int(index), *stream])

    def _rngs(self, index: int):
        """The background, occluder and colour streams of ``(seed, epoch, index)``."""
        return [np.random.default_rng(s) for s in self._seeds(index).spawn(3)]

    def _stream_rng(self, index: int, stream: int) -> np.random.Generator:
        """An augmentation's own stream of ``(seed, epoch, index)``: 4 the crop-box jitter, 5 the context window
        (the other augmentations keep theirs, so datasets without these are unchanged)."""
        return np.random.default_rng(self._seeds(index, int(stream)))

    def _background(self, rng: np.random.Generator, W: int, H: int) -> np.ndarray:
        if self._photos is not None:
            return self._photos.background(rng, W, H)
        return procedural_background(rng, W, H)

    def _occlude(self, rng, image, mask, kp2d, kp_vis, bg):
        aug = self.augment
        H, W = mask.shape
        shape = int(rng.integers(3))  # 0 rectangle, 1 circle, 2 triangle
        scale = aug.occlusion_keypoint_scale if aug.occlusion_around_keypoints else 1.0
        lo, hi = aug.occlusion_min_px * scale, aug.occlusion_max_px * scale
        size = rng.uniform(lo, hi, 2)
        u_centre = rng.random(3)
        if aug.occlusion_around_keypoints and len(kp2d):
            inside = (kp2d[:, 0] >= 0) & (kp2d[:, 0] <= W - 1) & (kp2d[:, 1] >= 0) & (kp2d[:, 1] <= H - 1)
            pool = np.flatnonzero(kp_vis & inside)
            if not len(pool):
                pool = np.flatnonzero(inside) if inside.any() else np.arange(len(kp2d))
            k = pool[min(int(u_centre[0] * len(pool)), len(pool) - 1)]
            jitter = (u_centre[1:] - 0.5) * 0.5 * size.mean()
            centre = kp2d[k] + jitter
        else:
            ys, xs = np.nonzero(mask)
            if len(xs):
                k = min(int(u_centre[0] * len(xs)), len(xs) - 1)
                centre = np.array([xs[k], ys[k]], float)
            else:
                centre = u_centre[1:] * [W - 1, H - 1]
        occ = np.zeros((H, W), np.uint8)
        c = tuple(int(round(v)) for v in centre)
        if shape == 0:
            w, h = size
            p0 = (int(round(centre[0] - w / 2)), int(round(centre[1] - h / 2)))
            p1 = (int(round(centre[0] + w / 2)), int(round(centre[1] + h / 2)))
            cv2.rectangle(occ, p0, p1, 1, thickness=-1)
        elif shape == 1:
            cv2.circle(occ, c, max(1, int(round(size[0]))), 1, thickness=-1)
        else:
            ang = rng.uniform(0, 2 * np.pi, 3)
            rad = size[0] * rng.uniform(0.5, 1.0, 3)
            pts = np.stack([centre[0] + rad * np.cos(ang), centre[1] + rad * np.sin(ang)], 1)
            cv2.fillPoly(occ, [np.round(pts).astype(np.int32)], 1)
        use_patch = rng.random() < aug.occlusion_patch_prob
        colour = rng.integers(0, 256, 3)
        sel = occ.astype(bool)
        if use_patch:
            patch = bg if bg is not None else self._background(rng, W, H)
            image[sel] = patch[sel]
        else:
            image[sel] = colour.astype(np.uint8)
        return sel

    @staticmethod
    def _jitter(rng, image: np.ndarray, aug: AugmentConfig) -> np.ndarray:
        dh = rng.uniform(-aug.hue, aug.hue)
        fs = rng.uniform(1 - aug.saturation, 1 + aug.saturation)
        fv = rng.uniform(1 - aug.exposure, 1 + aug.exposure)
        hsv = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = np.mod(hsv[..., 0] + dh * 360.0, 360.0)
        hsv[..., 1] = np.clip(hsv[..., 1] * fs, 0.0, 1.0)
        hsv[..., 2] = np.clip(hsv[..., 2] * fv, 0.0, 1.0)
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)

    def crop_transform(self, index: int, box=None) -> np.ndarray:
        """3x3 affine from the source image's pixels to item ``index``'s image pixels (``K_item = A @ K``); ``box``:
        crop around that box instead of the object's (``crop="bbox"``).

        Example: ``uv_crop = (ds.crop_transform(i) @ np.r_[uv, 1])[:2]``.
        """
        rec = self.records[index]
        if self.crop == "full":
            return crop_affine(None, self._image_size(rec), self.image_size, "full")
        return crop_affine(rec["bbox_obj"] if box is None else box, None, self.image_size, "bbox", self.bbox_pad)

    def _image_size(self, rec) -> tuple[int, int]:
        if "image_hw" not in rec:
            rec["image_hw"] = tuple(bop_io.load_rgb(rec["rgb"]).shape[:2])
        return rec["image_hw"]

    def record(self, index: int) -> dict:
        """The annotation record of item ``index`` (``scene_id``, ``im_id``, ``gt_id``, ``obj_id``, ``R``, ``t``, ``K``...).

        Example: ``ds.record(0)["obj_id"]``.
        """
        return self.records[int(index)]

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if index < 0:
            index += len(self)
        rec = self.records[index]
        H, W = self.image_size
        rgb = bop_io.load_rgb(rec["rgb"])
        rec["image_hw"] = tuple(rgb.shape[:2])
        aug = self.augment
        box = None
        if self.crop == "bbox" and aug is not None and (aug.box_shift or aug.box_scale):
            box = jitter_box(self._stream_rng(index, 4), rec["bbox_obj"], float(aug.box_shift), float(aug.box_scale))
        A = self.crop_transform(index, box)
        image = warp_image(rgb, A, self.image_size)
        visible = bop_io.load_mask(rec["mask_visib"]).astype(np.uint8)
        mask = warp_image(visible, A, self.image_size, nearest=True) > 0

        K = A @ rec["K"]
        R, t = rec["R"], rec["t"]
        kp3d = self._keypoints_3d(rec["obj_id"], rec["aspect"])
        kp2d = project(kp3d, K, R, t) if len(kp3d) else np.zeros((0, 2))
        occluder = np.zeros((H, W), bool)

        if aug is not None:
            rng_bg, rng_occ, rng_col = self._rngs(index)
            bg = None
            if rng_bg.random() < aug.background_prob and rec["rgba"] is not None:
                rgba = _warp_rgba(bop_io.load_rgba(rec["rgba"]), A, self.image_size)
                bg = self._background(rng_bg, W, H)
                image = paste_object(rgba, bg)
            if rng_occ.random() < aug.occlusion_prob:
                image = np.ascontiguousarray(image)
                occluder = self._occlude(rng_occ, image, mask, kp2d, rec["keypoints_visible"], bg)
            imf = self._jitter(rng_col, image, aug)
        else:
            imf = image.astype(np.float32) / 255.0
        imf = (imf - _MEAN) / _STD

        diameter = float(self.models_info.get(rec["obj_id"], {}).get("diameter", float("nan")))
        return {
            "image": torch.from_numpy(np.ascontiguousarray(imf.transpose(2, 0, 1), dtype=np.float32)),
            "mask": torch.from_numpy(mask.astype(np.float32)),
            "occluder_mask": torch.from_numpy(occluder.astype(np.float32)),
            "K": torch.from_numpy(K.astype(np.float32)),
            "A": torch.from_numpy(A.astype(np.float32)),
            "R": torch.from_numpy(R.astype(np.float32)),
            "t": torch.from_numpy(t.astype(np.float32)),
            "obj_id": torch.tensor(rec["obj_id"], dtype=torch.int64),
            "scene_id": torch.tensor(rec["scene_id"], dtype=torch.int64),
            "im_id": torch.tensor(rec["im_id"], dtype=torch.int64),
            "gt_id": torch.tensor(rec["gt_id"], dtype=torch.int64),
            "aspect": torch.tensor(rec["aspect"], dtype=torch.int64),
            "keypoints_2d": torch.from_numpy(np.asarray(kp2d, np.float32).reshape(-1, 2)),
            "keypoints_visible": torch.from_numpy(np.asarray(rec["keypoints_visible"], bool).copy()),
            "keypoints_3d": torch.from_numpy(np.asarray(kp3d, np.float32).reshape(-1, 3)),
            "pose_group": torch.tensor(rec["pose_group"], dtype=torch.int64),
            "group_member": torch.tensor(rec["group_member"], dtype=torch.int64),
            "diameter": torch.tensor(diameter, dtype=torch.float32),
            "index": torch.tensor(index, dtype=torch.int64),
            **self._context(rgb, visible, index),
        }

    def _context(self, rgb: np.ndarray, visible: np.ndarray, index: int) -> dict:
        """The whole image ``rgb`` and its visible mask ``visible`` (uint8, source pixels) letterboxed to
        ``context_size`` (``{}`` when ``context_size`` is 0). With ``context_window``, only a window of that side
        at a random place in the letterbox (its own stream of ``(seed, epoch, index)``): the object's scale and
        the background of the detection pass, at the cost of a crop.
        """
        if self.context_size <= 0:
            return {}
        side = self.context_size
        A = letterbox_affine(rgb.shape[:2], side)
        if self.context_window > 0:
            ox, oy = self._stream_rng(index, 5).integers(0, side - self.context_window + 1, 2)
            A = np.array([[1.0, 0.0, -float(ox)], [0.0, 1.0, -float(oy)], [0.0, 0.0, 1.0]]) @ A
            side = self.context_window
        mask = warp_image(visible, A, (side, side), nearest=True) > 0
        return {"context_image": normalize_image(warp_image(rgb, A, (side, side))),
                "context_mask": torch.from_numpy(mask.astype(np.float32))}


def _padded_symmetries(rows) -> torch.Tensor:
    """(n_obj, S, 4, 4) float32 of each object's (S_i, 4, 4) symmetries, padded with the identity to the most S_i."""
    out = torch.eye(4).repeat(len(rows), max((len(r) for r in rows), default=1), 1, 1)
    for i, r in enumerate(rows):
        out[i, :len(r)] = torch.as_tensor(r, dtype=torch.float32)
    return out


class ShardSet(Dataset):
    """One data source over several roots (e.g. curriculum's chapter-1 data): one :class:`BopShards` per root.

    Example: ``src = ShardSet([BopShards("out/lm", shards=[0, 1])]); len(src), src.group_indices()``.
    """

    def __init__(self, datasets: list):
        self.datasets = list(datasets)
        self.offsets = np.cumsum([0] + [len(d) for d in self.datasets]).tolist()

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, index: int):
        index = int(index)
        j = int(np.searchsorted(self.offsets, index, side="right") - 1)
        if not 0 <= j < len(self.datasets):
            raise IndexError(index)
        return self.datasets[j], index - self.offsets[j]

    def __getitem__(self, index: int) -> dict:
        ds, i = self._locate(index)
        return {**ds[i], "index": torch.tensor(int(index), dtype=torch.int64)}  # the flat index, as record() takes

    def record(self, index: int) -> dict:
        """The BopShards metadata record of flat ``index``. Example: ``src.record(0)["K"]``."""
        ds, i = self._locate(index)
        return ds.records[i]

    def set_epoch(self, epoch: int) -> None:
        """Set the augmentation epoch of every root. Example: ``src.set_epoch(3)``."""
        for d in self.datasets:
            d.set_epoch(epoch)

    def group_indices(self) -> dict:
        """``{(dataset number, group id): [flat indices]}``. Example: ``list(src.group_indices().values())``."""
        out = {}
        for j, d in enumerate(self.datasets):
            for g, idx in d.group_indices().items():
                out[(j, g)] = [self.offsets[j] + i for i in idx]
        return out

    def obj_ids(self) -> set:
        """Objects with at least one annotation. Example: ``src.obj_ids()  # {1, 5}``."""
        return {int(r["obj_id"]) for d in self.datasets for r in d.records}

    def _first_with(self, obj_id):
        for d in self.datasets:
            if int(obj_id) in d.models_info:
                return d
        return self.datasets[0]

    def metric_model(self, obj_id: int, n: int = 1000) -> dict:
        """:meth:`BopShards.metric_model` of the first root that knows the object. Example: ``src.metric_model(1)``."""
        return self._first_with(obj_id).metric_model(obj_id, n)

    def symmetry_tensor(self, obj_ids) -> torch.Tensor:
        """Discrete symmetries (n_obj, S, 4, 4) of ``obj_ids``, each from the first dataset that knows the object.

        Example: ``src.symmetry_tensor(net.obj_ids).shape  # (n_obj, S, 4, 4)``.
        """
        return _padded_symmetries([self._first_with(o).symmetry_tensor([o])[0] for o in obj_ids])

    def with_augment(self, augment, seed: int | None = None) -> "ShardSet":
        """Shallow copy with another augmentation (and seed). Example: ``src.with_augment(AugmentConfig(), seed=1)``."""
        dss = []
        for d in self.datasets:
            c = copy.copy(d)
            c.augment = augment
            if seed is not None:
                c.seed = int(seed)
            dss.append(c)
        return ShardSet(dss)

    def without_augment(self) -> "ShardSet":
        """Shallow copy without augmentation (prediction). Example: ``src.without_augment()[0]``."""
        return self.with_augment(None)


def config_shards(cfg, root, shards, **kw) -> BopShards:
    """:class:`BopShards` of ``root``'s ``shards`` with a trainer config's shared keys (``obj_ids``, ``image_size``,
    ``crop`` (bbox when it has none), ``bbox_pad``, ``min_visib_fract``, ``seed``, ``split`` (train_pbr when it has none));
    ``kw`` overrides or adds others.

    Example: ``held = config_shards(cfg, "out/lm", [3], keypoint_set=None, seed=0)``.
    """
    args = dict(obj_ids=cfg.obj_ids, image_size=int(cfg.image_size), crop=str(cfg.get("crop", "bbox")),
                bbox_pad=float(cfg.bbox_pad), min_visib_fract=float(cfg.min_visib_fract), seed=int(cfg.seed),
                split=str(cfg.get("split", "train_pbr")))
    return BopShards(root, shards=shards, **{**args, **kw})


def head_objects(obj_ids, datasets) -> list[int]:
    """The objects a network's head knows: ``obj_ids`` when given, else every object of the datasets'
    models_info and annotations (so objects only in held-out shards are covered too).

    Example: ``head_objects(None, [train_ds, held_ds])  # [1, 5]``.
    """
    if obj_ids is not None:
        return sorted({int(o) for o in obj_ids})
    return sorted({int(o) for ds in datasets if ds is not None
                   for o in [*ds.models_info, *(r["obj_id"] for r in ds.records)]})


def _worker_init(worker_id: int) -> None:
    """Seed NumPy and ``random`` from torch's per-worker seed."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    import random

    random.seed(seed)


def make_loader(dataset, batch_size: int, shuffle: bool = True, num_workers: int | None = None, seed: int = 0,
                drop_last: bool = False, **kwargs) -> DataLoader:
    """A DataLoader with a seeded shuffle, persistent workers and per-worker NumPy seeding.

    Example: ``loader = make_loader(ds, batch_size=8, seed=cfg.seed)``.
    """
    if num_workers is None:
        num_workers = min(2, os.cpu_count() or 1)
    gen = torch.Generator()
    gen.manual_seed(int(seed))
    if "sampler" in kwargs or "batch_sampler" in kwargs:
        shuffle = False
    opts = dict(batch_size=int(batch_size), shuffle=shuffle, num_workers=int(num_workers), generator=gen,
                worker_init_fn=_worker_init, drop_last=drop_last)
    if "batch_sampler" in kwargs:
        opts.pop("batch_size")
        opts.pop("shuffle")
        opts.pop("drop_last")
    if num_workers > 0:
        opts["persistent_workers"] = True
    opts.update(kwargs)
    return DataLoader(dataset, **opts)
