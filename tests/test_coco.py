"""``synthgen export-coco``: COCO instance annotations that pycocotools reads back to the dataset's masks."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

from synthgen.dataset import bop_io
from synthgen.dataset.coco import coco_box, export_coco
from synthgen.cli.export_coco import main
from synthgen.models import load_models, model_names

from .conftest import run_cli

pytestmark = pytest.mark.bpy


def _instances(root):
    """``{(scene_id, im_id, gt_id): (obj_id, gt_info entry, mask_visib PNG as bool)}`` of train_pbr."""
    out = {}
    for sd in sorted((root / "train_pbr").iterdir()):
        gts = bop_io.load_json(bop_io.scene_gt_path(sd))
        infos = bop_io.load_json(bop_io.scene_gt_info_path(sd))
        for im in gts:
            for g, (gt, info) in enumerate(zip(gts[im], infos[im])):
                png = bop_io.load_mask(bop_io.mask_visib_path(sd, int(im), g)) != 0
                out[(int(sd.name), int(im), g)] = (gt["obj_id"], info, png)
    return out


def test_pycocotools_reads_the_export_back_to_the_mask_pngs(tiny_dataset, tmp_path):
    out = tmp_path / "coco.json"
    result = run_cli("export-coco", str(tiny_dataset), str(out))
    assert result.returncode == 0, result.stderr
    assert "images: 6, annotations: 6, categories: 8" in result.stdout
    coco = COCO(str(out))
    expected = _instances(tiny_dataset)
    assert len(coco.getImgIds()) == 6 and len(coco.getAnnIds()) == len(expected) == 6
    names = model_names(tiny_dataset / "models")
    assert sorted(names.values()) == sorted(m.name for m in load_models("builtin"))
    assert {c["id"]: c["name"] for c in coco.loadCats(coco.getCatIds())} == names
    seen = set()
    for img in coco.loadImgs(coco.getImgIds()):
        assert (tiny_dataset / img["file_name"]).is_file() and (img["width"], img["height"]) == (160, 120)
        for ann in coco.loadAnns(coco.getAnnIds(imgIds=[img["id"]])):
            key = (img["scene_id"], img["im_id"], ann["gt_id"])
            obj_id, info, png = expected[key]
            seen.add(key)
            mask = coco.annToMask(ann)
            assert mask.shape == png.shape and np.array_equal(mask.astype(bool), png)
            rle = coco.annToRLE(ann)
            assert ann["area"] == int(mask_utils.area(rle)) == info["px_count_visib"] > 0
            assert ann["bbox"] == mask_utils.toBbox(rle).astype(int).tolist() == coco_box(info["bbox_visib"])
            assert ann["bbox_obj"] == coco_box(info["bbox_obj"]) and ann["visib_fract"] == info["visib_fract"]
            assert ann["category_id"] == obj_id and ann["iscrowd"] == 0
    assert seen == set(expected)
    again = tmp_path / "again.json"
    export_coco(tiny_dataset, again)
    assert again.read_bytes() == out.read_bytes()


def test_instances_with_nothing_visible_are_left_out(tiny_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    sd = bop_io.shard_dir(ds, "train_pbr", 0)
    bop_io.save_mask(bop_io.mask_visib_path(sd, 1, 0), np.zeros((120, 160), bool))
    summary = export_coco(ds, tmp_path / "coco.json")
    assert (summary["num_images"], summary["num_annotations"], summary["left_out"]) == (6, 5, 1)
    coco = json.loads((tmp_path / "coco.json").read_text())
    image = next(i for i in coco["images"] if (i["scene_id"], i["im_id"]) == (0, 1))
    assert not [a for a in coco["annotations"] if a["image_id"] == image["id"]]


def test_bad_input_is_one_line_and_exit_2(tiny_dataset, tmp_path, capsys):
    cases = [([str(tmp_path / "nope"), str(tmp_path / "a.json")], "no such dataset folder"),
             ([str(tiny_dataset), str(tmp_path)], "is a folder"),
             ([str(tiny_dataset), str(tmp_path / "b.json"), "--split", "val"], "no 'val' split folder"),
             ([str(tiny_dataset)], "OUT.json")]
    for argv, needle in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("synthgen: error: export-coco:") and err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "a.json").exists() and not (tmp_path / "b.json").exists()
