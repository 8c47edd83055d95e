"""Per-object aspects and keypoints for the shards' sidecar labels (pure numpy; no bpy).

``synthgen render`` computes (or reuses from the cache) the aspects and keypoint sets of every
object, stores them in ``DIR/labels/obj_XXXXXX/{aspects.json, aspects.png, keypoints.json}``, and
the render workers label every annotation with its aspect id and the 2D projections and visibility
(inside ``mask_visib``) of every keypoint set.

The cache (``$SYNTHGEN_CACHE`` or ``~/.cache/synthgen``) is keyed by the model's content hash and the
label parameters, so a model is processed once per machine.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from synthgen.labels.aspects import Aspects, aspect_of, compute_aspects, save_aspect_figure
from synthgen.labels.keypoints import compute_keypoints, keypoint_labels, load_keypoints, save_keypoints
from synthgen.dataset import bop_io
from synthgen.models import ObjectModel, model_fingerprint
from synthgen.dataset.sidecar import KeypointLabels

KEYPOINTS_FILE = "keypoints.json"
LABEL_FILES = ("aspects.json", "aspects.png", KEYPOINTS_FILE)


def dataset_labels_dir(root) -> Path:
    """A dataset's per-object label folders: ``root/labels``. Example: ``dataset_labels_dir("out/lm")``."""
    return Path(root) / "labels"


def object_labels_dir(labels_dir, obj_id: int) -> Path:
    """Object ``obj_id``'s labels in ``labels_dir``: ``labels_dir/obj_XXXXXX`` (:data:`LABEL_FILES`).

    Example: ``object_labels_dir(dataset_labels_dir("out/lm"), 1) / KEYPOINTS_FILE``.
    """
    return Path(labels_dir) / bop_io.model_stem(obj_id)


def cache_root() -> Path:
    """Where computed labels are cached. Example: ``cache_root() / "labels"``."""
    return Path(os.environ.get("SYNTHGEN_CACHE") or Path.home() / ".cache" / "synthgen")


def label_params(labels_cfg) -> dict:
    """The parameters that determine an object's labels. Example: ``label_params(cfg.labels)``."""
    return {"n_aspects": int(labels_cfg.n_aspects), "theta": float(labels_cfg.theta), "views": int(labels_cfg.views),
            "polyhedron": str(labels_cfg.polyhedron), "image_size": int(labels_cfg.image_size)}


def compute_object_labels(model: ObjectModel, params: dict, folder: Path) -> Path:
    """Compute aspects (+ figure) and keypoints of ``model`` into ``folder``; returns ``folder``.

    Example: ``compute_object_labels(model, label_params(cfg.labels), Path("labels/obj_000001"))``.
    """
    folder = Path(folder)
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    asp = compute_aspects(model.vertices, model.faces, n_aspects=params["n_aspects"], theta=params["theta"],
                          n_views=params["views"], polyhedron=params["polyhedron"])
    asp.to_json(tmp / "aspects.json")
    save_aspect_figure(asp, None, None, tmp / "aspects.png")
    kps = compute_keypoints(model.vertices, model.faces, model.surface_colors(), asp, image_size=params["image_size"])
    save_keypoints(tmp / KEYPOINTS_FILE, kps)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


def _cached(model: ObjectModel, params: dict) -> Path:
    key = hashlib.sha256((model_fingerprint(model) + json.dumps(params, sort_keys=True)).encode()).hexdigest()[:24]
    folder = cache_root() / "labels" / key
    if not all((folder / f).is_file() for f in LABEL_FILES):
        compute_object_labels(model, params, folder)
    return folder


def prepare_labels(models: list, labels_cfg, labels_dir: Path, processes: int = 1) -> None:
    """Fill ``labels_dir/obj_XXXXXX/`` for every model (from the cache, computing what is missing).

    Objects are processed in parallel over ``processes`` processes.

    Example: ``prepare_labels(models, cfg.labels, dataset_labels_dir(cfg.out), processes=2)``.
    """
    params = label_params(labels_cfg)
    todo = [m for m in models if not all((object_labels_dir(labels_dir, m.obj_id) / f).is_file() for f in LABEL_FILES)]
    if not todo:
        return
    if processes > 1 and len(todo) > 1:
        with ProcessPoolExecutor(max_workers=min(processes, len(todo))) as pool:
            folders = list(pool.map(_cached, todo, [params] * len(todo)))
    else:
        folders = [_cached(m, params) for m in todo]
    for model, folder in zip(todo, folders):
        dst = object_labels_dir(labels_dir, model.obj_id)
        tmp = dst.with_name(dst.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        shutil.copytree(folder, tmp)
        if dst.exists():
            shutil.rmtree(dst)
        tmp.rename(dst)


def load_labels(labels_dir: Path, obj_ids) -> dict:
    """``{obj_id: (Aspects, keypoint sets)}`` from ``labels_dir``. Example: ``load_labels(dataset_labels_dir(root), [1, 2])``."""
    out = {}
    for obj_id in obj_ids:
        folder = object_labels_dir(labels_dir, obj_id)
        out[obj_id] = (Aspects.from_json(folder / "aspects.json"), load_keypoints(folder / KEYPOINTS_FILE))
    return out


def instance_labels(aspects: Aspects, keypoint_sets: dict, K, R, t, mask_visib: np.ndarray) -> dict:
    """Sidecar entry of one annotation: aspect id and, per keypoint set, 2D projections and visibility.

    The ``thesis`` set is per aspect: the annotation gets the 13 keypoints of its own aspect.

    Example: ``instance_labels(asp, kps, K, R_m2c, t_m2c, mask_visib)["aspect"]``.
    """
    aspect = int(aspect_of(aspects, R, t))
    sets = {}
    for name, pts in keypoint_sets.items():
        pts3d = np.asarray(pts[aspect] if name == "thesis" else pts, float)
        uv, visible = keypoint_labels(pts3d, K, R, t, mask_visib)
        sets[name] = KeypointLabels(uv=np.round(uv, 3).tolist(), visible=[bool(v) for v in visible])
    return {"aspect": aspect, "keypoints": sets}
