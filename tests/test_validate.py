"""Tests of synthgen.dataset.validate on a tiny hand-built BOP dataset."""

import shutil

import cv2
import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.dataset.gt_info import gt_info_entry
from synthgen.dataset.validate import validate_dataset
from synthgen.cli.validate import main

W, H = 32, 24
K9 = [30.0, 0.0, 15.5, 0.0, 30.0, 11.5, 0.0, 0.0, 1.0]
PLY = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n" \
      "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"


def _build(root):
    """Two images in shard 000000; image 0 has a truncated object occluded by a second one."""
    root.mkdir(parents=True, exist_ok=True)
    bop_io.save_json(bop_io.camera_path(root), {"cx": 15.5, "cy": 11.5, "depth_scale": 0.1, "fx": 30.0,
                                                 "fy": 30.0, "height": H, "width": W})
    info = {"diameter": 100.0, "min_x": -50.0, "min_y": -50.0, "min_z": -50.0, "size_x": 100.0,
            "size_y": 100.0, "size_z": 100.0}
    bop_io.save_json(bop_io.models_info_path(root), {1: info, 2: info})
    for oid in (1, 2):
        bop_io.model_path(root, oid).write_text(PLY)
    shard = bop_io.shard_dir(root, "train_pbr", 0)
    R = np.eye(3).ravel().tolist()
    scene_cam, scene_gt, scene_info = {}, {}, {}
    for im_id in (0, 1):
        # Object A: canvas rectangle, truncated at the left image border; at 800 mm.
        canvas_a = np.zeros((3 * H, 3 * W), bool)
        canvas_a[H + 4 : H + 14, W - 5 : W + 12] = True
        # Object B: fully inside, in front (500 mm), overlapping A's right part.
        canvas_b = np.zeros((3 * H, 3 * W), bool)
        canvas_b[H + 8 : H + 20, W + 8 + im_id : W + 20] = True
        sil_a, sil_b = canvas_a[H : 2 * H, W : 2 * W], canvas_b[H : 2 * H, W : 2 * W]
        depth = np.zeros((H, W))
        depth[sil_a] = 800.0
        depth[sil_b] = 500.0
        depth[20:, :3] = 1000.0  # background patch
        depth[5, 0] = 0.0  # a hole in the depth of A
        vis_a, vis_b = sil_a & ~sil_b, sil_b
        gts, infos = [], []
        for gt_id, (canvas, sil, vis, oid, z) in enumerate(
            ((canvas_a, sil_a, vis_a, 1, 800.0), (canvas_b, sil_b, vis_b, 2, 500.0))
        ):
            gts.append({"cam_R_m2c": R, "cam_t_m2c": [0.0, 0.0, z], "obj_id": oid})
            infos.append(gt_info_entry(canvas, vis, depth > 0))
            bop_io.save_mask(bop_io.mask_path(shard, im_id, gt_id), sil)
            bop_io.save_mask(bop_io.mask_visib_path(shard, im_id, gt_id), vis)
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[sil_a] = (200, 50, 50)
        bop_io.save_rgb(bop_io.rgb_path(shard, im_id), rgb)
        bop_io.save_depth(bop_io.depth_path(shard, im_id), depth, 0.1)
        scene_cam[im_id] = {"cam_K": K9, "depth_scale": 0.1}
        scene_gt[im_id] = gts
        scene_info[im_id] = infos
    bop_io.save_json(bop_io.scene_camera_path(shard), scene_cam)
    bop_io.save_json(bop_io.scene_gt_path(shard), scene_gt)
    bop_io.save_json(bop_io.scene_gt_info_path(shard), scene_info)
    return shard


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    root = tmp_path_factory.mktemp("tpl") / "ds"
    _build(root)
    return root


@pytest.fixture
def ds(template, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(template, root)
    return root, bop_io.shard_dir(root, "train_pbr", 0)


def _edit_json(path, fn):
    data = bop_io.load_json(path)
    fn(data)
    bop_io.save_json(path, data)


def _has(problems, *needles):
    return any(all(n in p for n in needles) for p in problems)


def test_valid_dataset_has_no_problems(ds, capsys):
    root, shard = ds
    info = bop_io.load_json(bop_io.scene_gt_info_path(shard), keys_to_int=True)
    assert info[0][0]["bbox_obj"][0] < 0  # the builder really made a truncated object
    assert info[0][0]["px_count_valid"] < info[0][0]["px_count_all"]
    assert validate_dataset(root) == []
    assert main([str(root)]) == 0
    assert "OK" in capsys.readouterr().out


def test_missing_mask_file(ds, capsys):
    root, shard = ds
    bop_io.mask_path(shard, 1, 0).unlink()
    problems = validate_dataset(root)
    assert _has(problems, "train_pbr/000000/mask/000001_000000.png", "missing")
    assert main([str(root)]) == 1
    out = capsys.readouterr().out
    assert "000001_000000.png" in out and "INVALID" in out


def test_wrong_bbox_and_counts(ds):
    root, shard = ds

    def corrupt(d):
        d["0"][1]["bbox_visib"][2] += 1
        d["1"][0]["px_count_valid"] += 1
        d["1"][1]["visib_fract"] = 0.5

    _edit_json(bop_io.scene_gt_info_path(shard), corrupt)
    problems = validate_dataset(root)
    assert _has(problems, "scene_gt_info.json", "im_id 0 gt_id 1", "bbox_visib")
    assert _has(problems, "scene_gt_info.json", "im_id 1 gt_id 0", "px_count_valid")
    assert _has(problems, "scene_gt_info.json", "im_id 1 gt_id 1", "visib_fract")
    assert len(problems) == 3


def test_bad_rotation_and_translation(ds):
    root, shard = ds

    def corrupt(d):
        d["0"][0]["cam_R_m2c"] = [1.0, 0.1, 0, 0, 1, 0, 0, 0, 1]
        d["0"][1]["cam_R_m2c"] = [-1.0, 0, 0, 0, 1, 0, 0, 0, 1]  # orthogonal, det -1
        d["1"][0]["cam_t_m2c"] = [0.0, 0.0, -5.0]
        d["1"][1]["obj_id"] = "2"

    _edit_json(bop_io.scene_gt_path(shard), corrupt)
    problems = validate_dataset(root)
    assert _has(problems, "scene_gt.json", "im_id 0 gt_id 0", "orthonormal")
    assert _has(problems, "scene_gt.json", "im_id 0 gt_id 1", "det")
    assert _has(problems, "scene_gt.json", "im_id 1 gt_id 0", "z = -5.0")
    assert _has(problems, "scene_gt.json", "im_id 1 gt_id 1", "obj_id")


def test_stray_entries_in_split(ds):
    root, _ = ds
    (root / "train_pbr" / "scene_3").mkdir()
    (root / "train_pbr" / "notes.txt").write_text("x")
    problems = validate_dataset(root)
    assert _has(problems, "train_pbr/scene_3", "unexpected")
    assert _has(problems, "train_pbr/notes.txt", "unexpected")
    assert len(problems) == 2


def test_mismatched_key_sets(ds):
    root, shard = ds
    _edit_json(bop_io.scene_camera_path(shard), lambda d: d.pop("1"))
    problems = validate_dataset(root)
    assert _has(problems, "scene_camera.json", "[1]", "scene_gt.json")
    assert _has(problems, "scene_camera.json", "[1]", "scene_gt_info.json")


def test_image_content_problems(ds):
    root, shard = ds
    # Non-binary mask values; visible mask outside the full mask; 8-bit depth; RGB of the wrong size.
    m = cv2.imread(str(bop_io.mask_path(shard, 0, 1)), cv2.IMREAD_UNCHANGED)
    m[m == 255] = 128
    cv2.imwrite(str(bop_io.mask_path(shard, 0, 1)), m)
    v = bop_io.load_mask(bop_io.mask_visib_path(shard, 1, 0))
    v[0, 0] = True
    bop_io.save_mask(bop_io.mask_visib_path(shard, 1, 0), v)
    cv2.imwrite(str(bop_io.depth_path(shard, 1)), np.zeros((H, W), np.uint8))
    bop_io.save_rgb(bop_io.rgb_path(shard, 0), np.zeros((H, W + 1, 3), np.uint8))
    problems = validate_dataset(root)
    assert _has(problems, "mask/000000_000001.png", "0/255")
    assert _has(problems, "mask_visib/000001_000000.png", "subset")
    assert _has(problems, "mask_visib/000001_000000.png", "px_count_visib") or _has(
        problems, "scene_gt_info.json", "im_id 1 gt_id 0", "px_count_visib"
    )
    assert _has(problems, "depth/000001.png", "uint16")
    assert _has(problems, "rgb/000000.jpg", "33x24")


def test_models_and_camera_problems(ds):
    root, _ = ds
    bop_io.model_path(root, 2).unlink()
    _edit_json(bop_io.models_info_path(root), lambda d: d.pop("1"))
    _edit_json(bop_io.camera_path(root), lambda d: d.pop("fx"))
    problems = validate_dataset(root)
    assert _has(problems, "models/obj_000002.ply", "missing")
    assert _has(problems, "models/models_info.json", "obj_id 1")
    assert _has(problems, "camera.json", "fx")


def test_missing_json_and_orphan_files(ds):
    root, shard = ds
    bop_io.scene_gt_info_path(shard).unlink()
    bop_io.save_mask(bop_io.mask_path(shard, 7, 0), np.zeros((H, W), bool))
    problems = validate_dataset(root)
    assert _has(problems, "train_pbr/000000/scene_gt_info.json", "missing")
    assert _has(problems, "mask/000007_000000.png", "im_id 7")
