"""Export a scenewise BOP split as COCO instance annotations, for 2D detectors (pure Python/numpy, no bpy).

One JSON file in COCO's detection format, as pycocotools, detectron2 and mmdetection read it:

* ``images``: ``id`` (1, 2, ... in key order), ``file_name`` relative to the dataset folder
  (``train_pbr/000000/rgb/000000.jpg``: pass the dataset folder as the image root), ``width``,
  ``height`` (from ``camera.json``), and BOP's ``scene_id`` and ``im_id``.
* ``categories``: one per obj_id (``id`` = obj_id), ``name`` the model's name
  (:func:`synthgen.models.model_names`), ``supercategory`` ``"object"``.
* ``annotations``: one per visible instance (an instance with an empty ``mask_visib`` is left out):
  ``id`` (1, 2, ...), ``image_id``, ``category_id``, ``bbox`` = gt_info's ``bbox_visib``,
  ``segmentation`` = uncompressed COCO RLE of ``mask_visib`` (:func:`synthgen.dataset.wds.rle_encode`),
  ``area`` (its pixel count), ``iscrowd`` 0, and the extra fields ``bbox_obj`` (gt_info's box of the
  whole silhouette, unclipped), ``visib_fract`` and ``gt_id`` (the instance's index in
  ``scene_gt.json``, which holds its pose).

Boxes are ``[x, y, w, h]`` in COCO's convention, where ``w`` and ``h`` count pixels (what
pycocotools' ``toBbox`` gives for the mask): BOP's gt_info boxes have ``w = xmax - xmin``, so both
are written with ``w + 1`` and ``h + 1`` (:func:`coco_box`).

The images and annotations are read with :func:`synthgen.dataset.bop_reader.read_split`; the same dataset
gives a byte-identical file, written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from synthgen import __version__

from synthgen.dataset import bop_io
from synthgen.models import model_names
from synthgen.dataset.bop_reader import Frame, read_split
from synthgen.dataset.wds import rle_encode

__all__ = ["coco_box", "coco_annotations", "export_coco"]


def coco_box(bop_box) -> list[int]:
    """A BOP gt_info box (``w = xmax - xmin``) as a COCO box (``w`` counts pixels, ``xmax - xmin + 1``).

    Example: ``coco_box([40, 51, 80, 29])  # [40, 51, 81, 30]``.
    """
    x, y, w, h = (int(v) for v in bop_box)
    return [x, y, w + 1, h + 1]


def _image_size(dataset_dir: Path) -> tuple[int, int]:
    path = bop_io.camera_path(dataset_dir)
    try:
        cam = bop_io.load_json(path)
        return int(cam["width"]), int(cam["height"])
    except FileNotFoundError:
        raise bop_io.DatasetError(f"{path}: missing (is {dataset_dir} a BOP dataset?)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise bop_io.DatasetError(f"{path}: no width/height ({type(exc).__name__}: {exc})") from None


def _instances(frame: Frame, width: int, height: int) -> list[dict]:
    """The visible instances of one image, without ids: category, boxes, RLE of mask_visib, area."""
    infos = frame.gt_info
    if infos is None or len(infos) != len(frame.gt):
        raise bop_io.DatasetError(f"{bop_io.scene_gt_info_path(frame.shard_dir)}: im_id {frame.im_id} needs one entry "
                         "per scene_gt instance")
    out = []
    for gt_id, (gt, info) in enumerate(zip(frame.gt, infos)):
        path = frame.mask_visib_path(gt_id)
        try:
            rle = rle_encode(bop_io.load_mask(path))
        except FileNotFoundError:
            raise bop_io.DatasetError(f"{path}: missing") from None
        if rle["size"] != [height, width]:
            raise bop_io.DatasetError(f"{path}: {rle['size'][1]}x{rle['size'][0]} px, camera.json says {width}x{height}")
        area = int(sum(rle["counts"][1::2]))
        if area == 0:
            continue
        try:
            out.append({"category_id": int(gt["obj_id"]), "gt_id": gt_id,
                        "bbox": coco_box(info["bbox_visib"]), "bbox_obj": coco_box(info["bbox_obj"]),
                        "visib_fract": float(info["visib_fract"]), "segmentation": rle, "area": area, "iscrowd": 0})
        except (KeyError, TypeError, ValueError) as exc:
            raise bop_io.DatasetError(f"{bop_io.scene_gt_info_path(frame.shard_dir)}: im_id {frame.im_id} gt {gt_id}: "
                             f"bad or missing {exc}") from None
    return out


def coco_annotations(dataset_dir, split: str = "train_pbr") -> dict:
    """The COCO instance annotations of ``split`` of a scenewise BOP dataset, as a JSON-ready dict.

    See the module docstring for the fields. Raises ``ValueError`` (one line) for a missing split,
    ``camera.json``, scene file, mask or gt_info key.

    Example: ``len(coco_annotations("out/lm")["annotations"])``.
    """
    return _annotations_and_instance_count(Path(dataset_dir), split)[0]


def _annotations_and_instance_count(dataset_dir: Path, split: str) -> tuple[dict, int]:
    if not dataset_dir.is_dir():
        raise bop_io.DatasetError(f"{dataset_dir}: no such dataset folder")
    width, height = _image_size(dataset_dir)
    samples = read_split(dataset_dir, split)
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:  # OpenCV decodes without the GIL
        per_image = list(pool.map(lambda s: _instances(s, width, height), samples))
    images, annotations = [], []
    for image_id, (sample, instances) in enumerate(zip(samples, per_image), start=1):
        file_name = sample.rgb_file().relative_to(dataset_dir).as_posix()
        images.append({"id": image_id, "file_name": file_name, "width": width, "height": height,
                       "scene_id": sample.scene_id, "im_id": sample.im_id})
        for inst in instances:
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, **inst})
    names = model_names(dataset_dir / "models")
    obj_ids = sorted(set(names) | {int(o) for s in samples for o in s.obj_ids})
    categories = [{"id": oid, "name": names.get(oid, f"obj_{oid:06d}"), "supercategory": "object"}
                  for oid in obj_ids]
    info = {"description": f"split {split} of the BOP dataset {dataset_dir.name}",
            "version": f"synthgen {__version__}"}
    coco = {"info": info, "images": images, "annotations": annotations, "categories": categories}
    return coco, sum(len(s.gt) for s in samples)


def export_coco(dataset_dir, out_json, split: str = "train_pbr") -> dict:
    """Write :func:`coco_annotations` of ``split`` to the file ``out_json`` (replaced if it exists).

    Returns ``{"out", "split", "num_images", "num_annotations", "num_categories", "left_out" (instances
    with nothing visible), "seconds"}``. Raises ``ValueError`` (one line) for bad input, or when
    ``out_json`` is a folder.

    Example: ``export_coco("out/lm", "out/lm_coco.json")["num_annotations"]``.
    """
    t0 = time.perf_counter()
    out = Path(out_json)
    if out.is_dir():
        raise bop_io.DatasetError(f"{out}: is a folder; name the JSON file to write, e.g. {out / 'coco.json'}")
    coco, n_instances = _annotations_and_instance_count(Path(dataset_dir), split)
    out.parent.mkdir(parents=True, exist_ok=True)
    with bop_io.atomic_path(out) as tmp:
        tmp.write_text(json.dumps(coco, separators=(",", ":")) + "\n")
    return {"out": out, "split": split, "num_images": len(coco["images"]),
            "num_annotations": len(coco["annotations"]), "num_categories": len(coco["categories"]),
            "left_out": n_instances - len(coco["annotations"]), "seconds": time.perf_counter() - t0}
