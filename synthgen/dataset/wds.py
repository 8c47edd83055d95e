"""Export a scenewise BOP split as BOP "imagewise" webdataset tar shards (pure Python/numpy, no bpy).

Layout written into ``out_dir`` (the format bop_toolkit's ``convert_imagewise_to_webdataset`` makes):

* ``shard-{n:06d}.tar``: up to ``max_samples_per_shard`` samples each. A sample's key is
  ``{scene_id:06d}_{im_id:06d}`` and its members are ``KEY.camera.json`` (the image's
  ``scene_camera`` entry), ``KEY.depth.png`` (raw bytes), ``KEY.gt.json`` and ``KEY.gt_info.json``
  (lists in gt order), ``KEY.mask.json`` and ``KEY.mask_visib.json`` (``{"<gt_idx>": {"counts":
  [...], "size": [H, W]}}``, uncompressed COCO RLE), ``KEY.rgb.jpg`` or ``KEY.rgb.png`` (raw bytes,
  never re-encoded) and ``KEY.synthgen.json`` (the image's entry of our ``synthgen_labels.json``
  sidecar, when the shard has one).
* ``key_to_shard.json``: ``{"KEY": shard_index}``.
* ``synthgen_wds.json``: which dataset and split the folder is an export of. It lets a later export
  of the same dataset replace the folder's shards, and makes any other non-empty folder a refusal.

Exports are deterministic: samples in sorted key order, members in sorted name order, fixed tar
metadata (mtime, uid/gid, owner names, mode) and JSON with sorted keys, so the same dataset gives
byte-identical tar files. Each tar is written under a temporary name in ``out_dir`` and renamed when
complete, so a ``shard-*.tar`` is never truncated.

RLE follows COCO's uncompressed form (what ``pycocotools.mask.frPyObjects`` accepts and
bop_toolkit's ``pycoco_utils.binary_mask_to_rle`` writes): pixels in column-major (Fortran) order,
alternating run lengths starting with a run of zeros (0 when pixel (0, 0) is foreground).
"""

from __future__ import annotations

import io
import itertools
import json
import os
import re
import tarfile
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from synthgen.dataset.bop_io import atomic_path
from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import Frame, read_split

__all__ = ["rle_encode", "rle_decode", "export_wds"]

MARKER_FILE = "synthgen_wds.json"
KEY_TO_SHARD_FILE = "key_to_shard.json"
TAR_MTIME = 0
TAR_MODE = 0o644
_SHARD_RE = re.compile(r"^shard-\d{6}\.tar$")


# ---------------------------------------------------------------------------------------------- RLE


def rle_encode(mask_bool) -> dict:
    """Uncompressed COCO RLE of a 2-D mask: ``{"counts": [int, ...], "size": [H, W]}``.

    Pixels are taken in column-major (Fortran) order; ``counts`` alternate zero-runs and one-runs and
    always start with a zero-run (0 when pixel (0, 0) is foreground). Any non-zero value counts as
    foreground (``mask != 0``), so a 0/255 mask cannot be inverted by mistake. Vectorised with numpy.

    Example: ``rle_encode(load_mask(mask_visib_path(shard, 0, 0)))  # {"counts": [..], "size": [120, 160]}``.
    """
    m = np.asarray(mask_bool)
    if m.ndim != 2:
        raise bop_io.DatasetError(f"rle_encode: mask must be 2-D (H, W), got shape {m.shape}")
    h, w = (int(s) for s in m.shape)
    flat = (m != 0).ravel(order="F")
    if flat.size == 0:
        return {"counts": [], "size": [h, w]}
    change = np.flatnonzero(np.diff(flat.view(np.int8))) + 1
    bounds = np.concatenate(([0], change, [flat.size]))
    counts = np.diff(bounds)
    if flat[0]:
        counts = np.concatenate(([0], counts))
    return {"counts": counts.tolist(), "size": [h, w]}


def rle_decode(rle: dict) -> np.ndarray:
    """Decode an uncompressed COCO RLE (``{"counts": [...], "size": [H, W]}``) into a bool (H, W) mask.

    Raises ``ValueError`` for compressed (string) counts, negative runs, or counts that do not add up
    to ``H * W``. Vectorised with ``np.repeat``.

    Example: ``mask = rle_decode(json.loads(sample["mask_visib.json"])["0"])``.
    """
    try:
        h, w = (int(s) for s in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as exc:
        raise bop_io.DatasetError(f"rle_decode: expected {{'counts': [...], 'size': [H, W]}}, got {rle!r:.80}") from exc
    if isinstance(counts, (str, bytes)):
        raise bop_io.DatasetError("rle_decode: compressed COCO RLE (string counts) is not supported; "
                         "decode it with pycocotools.mask.decode")
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    if counts.size and counts.min() < 0:
        raise bop_io.DatasetError("rle_decode: negative run length")
    if int(counts.sum()) != h * w:
        raise bop_io.DatasetError(f"rle_decode: run lengths sum to {int(counts.sum())}, expected {h}*{w}={h * w}")
    values = (np.arange(counts.size) % 2).astype(bool)
    return np.repeat(values, counts).reshape((h, w), order="F")


# ------------------------------------------------------------------------------------------ reading


def _json_bytes(value) -> bytes:
    return json.dumps(value, sort_keys=True, allow_nan=False).encode("utf-8")


def _masks_json(frame: Frame, sub: str) -> bytes:
    path_fn = frame.mask_path if sub == "mask" else frame.mask_visib_path
    return _json_bytes({str(g): rle_encode(bop_io.load_mask(path_fn(g))) for g in range(len(frame.gt))})


def _sample_members(frame: Frame) -> dict[str, bytes]:
    """``{member name: bytes}`` of one sample (rgb and depth copied, masks RLE-encoded)."""
    scene, im_id, n_gt = frame.shard_dir, frame.im_id, len(frame.gt)
    rgb = frame.rgb_file()
    ext = "jpg" if rgb.suffix.lower() in (".jpg", ".jpeg") else "png"
    members = {f"rgb.{ext}": rgb.read_bytes(), "camera.json": _json_bytes(frame.camera),
               "gt.json": _json_bytes(frame.gt)}
    if frame.gt_info is not None:
        if len(frame.gt_info) != n_gt:
            raise bop_io.DatasetError(f"{bop_io.scene_gt_info_path(scene)}: im_id {im_id} has {len(frame.gt_info)} "
                             f"entries, scene_gt.json {n_gt}")
        members["gt_info.json"] = _json_bytes(frame.gt_info)
    depth = frame.depth_path()
    if depth.is_file():
        members["depth.png"] = depth.read_bytes()
    elif bop_io.image_folder(scene, "depth").is_dir():
        raise bop_io.DatasetError(f"{depth}: missing")
    for sub in ("mask", "mask_visib"):
        if bop_io.image_folder(scene, sub).is_dir():
            try:
                members[f"{sub}.json"] = _masks_json(frame, sub)
            except FileNotFoundError as exc:
                raise bop_io.DatasetError(str(exc)) from exc
    if frame.labels is not None:
        members["synthgen.json"] = _json_bytes(frame.labels)
    return {f"{frame.key}.{name}": data for name, data in members.items()}


# ------------------------------------------------------------------------------------------ writing


def _tar_info(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = TAR_MTIME
    info.mode = TAR_MODE
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info


def _ordered_map(pool: ThreadPoolExecutor, fn, items: list, window: int):
    """``pool.map`` in order, but with at most ``window`` results held in memory."""
    pending: deque = deque()
    it = iter(items)
    for item in itertools.islice(it, window):
        pending.append(pool.submit(fn, item))
    while pending:
        result = pending.popleft().result()
        for item in itertools.islice(it, 1):
            pending.append(pool.submit(fn, item))
        yield result


def _write_shard(path: Path, samples: list[Frame], pool: ThreadPoolExecutor, window: int) -> None:
    """Stream ``samples`` (sorted by key) into a deterministic USTAR tar at ``path`` (temp + rename).

    Keys have a fixed width, so sorting each sample's members and writing samples in key order gives
    the members in globally sorted order, each sample's members contiguous (as webdataset needs).
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        with tarfile.open(fileobj=f, mode="w", format=tarfile.USTAR_FORMAT) as tar:
            for members in _ordered_map(pool, _sample_members, samples, window):
                for name in sorted(members):
                    data = members[name]
                    tar.addfile(_tar_info(name, len(data)), io.BytesIO(data))
        f.flush()
        os.fsync(f.fileno())


def _write_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _identity(dataset_dir: Path, split: str) -> dict:
    meta_path = dataset_dir / "synthgen_dataset.json"
    fingerprint = None
    if meta_path.is_file():
        try:
            fingerprint = json.loads(meta_path.read_text()).get("fingerprint")
        except (OSError, ValueError, AttributeError):
            fingerprint = None
    return {"dataset": str(dataset_dir.resolve()), "split": split, "fingerprint": fingerprint}


def _same_export(marker: dict, ident: dict) -> bool:
    if not isinstance(marker, dict) or marker.get("split") != ident["split"]:
        return False
    if marker.get("fingerprint") and ident["fingerprint"]:
        return marker["fingerprint"] == ident["fingerprint"]
    return marker.get("dataset") == ident["dataset"]


def _claim_out_dir(out_dir: Path, ident: dict) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise bop_io.DatasetError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        marker_path = out_dir / MARKER_FILE
        try:
            marker = json.loads(marker_path.read_text()) if marker_path.is_file() else None
        except (OSError, ValueError):
            marker = None
        if marker is None:
            raise bop_io.DatasetError(f"{out_dir}: folder is not empty and is not a synthgen webdataset export; "
                             "choose an empty or new folder")
        if not _same_export(marker, ident):
            raise bop_io.DatasetError(f"{out_dir}: holds an export of another dataset ({marker.get('dataset')}, split "
                             f"{marker.get('split')}); choose another folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    # The marker goes first, so an interrupted export is still recognised and can be redone.
    _write_atomic(out_dir / MARKER_FILE, json.dumps(ident, indent=2, sort_keys=True).encode() + b"\n")


def export_wds(dataset_dir, out_dir, split: str = "train_pbr", max_samples_per_shard: int = 1000) -> dict:
    """Write the ``split`` of a scenewise BOP dataset as BOP imagewise webdataset shards in ``out_dir``.

    Returns ``{"out_dir", "split", "num_samples", "num_shards", "shards" (paths), "key_to_shard"
    (path), "seconds"}``. Raises ``ValueError`` (one line) for a missing/invalid dataset, a bad
    ``max_samples_per_shard``, or a non-empty ``out_dir`` that is not an earlier export of the same
    dataset and split; such an earlier export is replaced (stale shards removed). Output is
    byte-identical for identical input. See the module docstring for the layout.

    Example: ``export_wds("out/lm", "out/lm_wds", max_samples_per_shard=1000)["num_shards"]``.
    """
    t0 = time.perf_counter()
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    if isinstance(max_samples_per_shard, bool) or not isinstance(max_samples_per_shard, (int, np.integer)) \
            or max_samples_per_shard < 1:
        raise bop_io.DatasetError(f"max_samples_per_shard must be a positive integer, got {max_samples_per_shard!r}")
    if not dataset_dir.is_dir():
        raise bop_io.DatasetError(f"{dataset_dir}: no such dataset folder")
    split_dir = (dataset_dir / split).resolve()
    if out_dir.resolve() == split_dir or split_dir in out_dir.resolve().parents:
        raise bop_io.DatasetError(f"{out_dir}: must not lie inside the split folder it exports")
    samples = read_split(dataset_dir, split)
    _claim_out_dir(out_dir, _identity(dataset_dir, split))
    bop_io.remove_atomic_temporaries(out_dir)  # left by an interrupted export

    n = int(max_samples_per_shard)
    chunks = [samples[i:i + n] for i in range(0, len(samples), n)]
    shard_paths, key_to_shard = [], {}
    workers = min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for shard_idx, chunk in enumerate(chunks):
            path = out_dir / f"shard-{shard_idx:06d}.tar"
            _write_shard(path, chunk, pool, window=4 * workers)
            shard_paths.append(path)
            key_to_shard.update({s.key: shard_idx for s in chunk})
    keep = {p.name for p in shard_paths}
    for p in out_dir.iterdir():
        if _SHARD_RE.match(p.name) and p.name not in keep:
            p.unlink()
    k2s_path = out_dir / KEY_TO_SHARD_FILE
    _write_atomic(k2s_path, json.dumps(key_to_shard, sort_keys=True).encode() + b"\n")
    return {"out_dir": out_dir, "split": split, "num_samples": len(samples), "num_shards": len(shard_paths),
            "shards": shard_paths, "key_to_shard": k2s_path, "seconds": time.perf_counter() - t0}
