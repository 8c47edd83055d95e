"""The BOP reader (synthgen.dataset.bop_reader) on a hand-written scenewise split."""

import json

import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import (BopFileError, BopFileMissing, Frame, load_json_object, load_targets, read_shard,
                                 read_split, split_scene_ids)
from synthgen.dataset.shards import sidecar_path


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _write_scene(root, scene_id, n_images, ext="jpg", with_info=True, with_labels=True):
    """Scene ``scene_id`` with ``n_images`` images of 1 or 2 instances (poses rotated by 10 deg per gt_id)."""
    sd = bop_io.shard_dir(root, "train_pbr", scene_id)
    cams, gts, infos, labels = {}, {}, {}, {}
    for im in range(n_images):
        bop_io.save_rgb(bop_io.rgb_path(sd, im, ext), np.zeros((4, 6, 3), np.uint8))
        n_gt = 1 + im % 2
        gts[im] = [{"cam_R_m2c": _rot_z(10 * g).ravel().tolist(), "cam_t_m2c": [g, 2.0, 300.0 + im],
                    "obj_id": 1 + g} for g in range(n_gt)]
        infos[im] = [{"visib_fract": 0.5 + 0.25 * g, "bbox_obj": [0, 0, 2, 2]} for g in range(n_gt)]
        cams[im] = {"cam_K": [100.0, 0, 3.0, 0, 110.0, 2.0, 0, 0, 1], "depth_scale": 0.1}
        labels[im] = {"instances": [{"gt_id": 0, "obj_id": 1, "aspect": 7, "keypoints": {}}]}
    bop_io.save_json(bop_io.scene_camera_path(sd), cams)
    bop_io.save_json(bop_io.scene_gt_path(sd), gts)
    if with_info:
        bop_io.save_json(bop_io.scene_gt_info_path(sd), infos)
    if with_labels:
        bop_io.save_json(sidecar_path(sd), labels)
    return sd


def test_read_split_lists_frames_with_camera_poses_paths_and_labels(tmp_path):
    _write_scene(tmp_path, 0, 3)
    _write_scene(tmp_path, 2, 2, ext="png", with_labels=False)
    frames = read_split(tmp_path)
    assert [f.key for f in frames] == ["000000_000000", "000000_000001", "000000_000002",
                                       "000002_000000", "000002_000001"]
    f = frames[1]
    assert isinstance(f, Frame) and (f.scene_id, f.im_id) == (0, 1)
    assert np.allclose(f.K, [[100, 0, 3], [0, 110, 2], [0, 0, 1]])
    assert f.R.shape == (2, 3, 3) and np.allclose(f.R[1], _rot_z(10)) and np.allclose(f.t[:, 2], 301.0)
    assert f.obj_ids.tolist() == [1, 2]
    assert f.rgb == bop_io.rgb_path(f.shard_dir, 1, "jpg") and f.rgba is None
    assert frames[3].rgb == bop_io.rgb_path(frames[3].shard_dir, 0, "png")
    assert f.depth_path() == bop_io.depth_path(f.shard_dir, 1)
    assert f.mask_visib_path(1) == bop_io.mask_visib_path(f.shard_dir, 1, 1)
    # entries exactly as written (what export-wds copies into its tars)
    written = bop_io.load_json(bop_io.scene_gt_path(f.shard_dir))["1"]
    assert f.gt == written and f.camera["depth_scale"] == 0.1 and len(f.gt_info) == 2
    insts = f.instances()
    assert [(g.gt_id, g.obj_id) for g in insts] == [(0, 1), (1, 2)]
    assert insts[1].visib_fract() == 0.75 and insts[0].labels["aspect"] == 7 and insts[1].labels is None
    assert frames[3].labels is None and frames[3].instances()[0].labels is None


def test_read_shard_without_optional_files(tmp_path):
    sd = _write_scene(tmp_path, 0, 2, with_info=False, with_labels=False)
    frames = read_shard(sd)
    assert [f.gt_info for f in frames] == [None, None]
    assert frames[0].instances()[0].visib_fract() == 1.0 and np.isnan(frames[0].instances()[0].visib_fract(np.nan))
    with pytest.raises(BopFileMissing, match="scene_gt_info.json: missing"):
        read_shard(sd, require_gt_info=True)
    bop_io.scene_gt_path(sd).unlink()  # a test split without GT: the frames of scene_camera
    with pytest.raises(BopFileMissing):
        read_shard(sd)
    frames = read_shard(sd, require_gt=False)
    assert [f.im_id for f in frames] == [0, 1] and frames[0].gt == [] and frames[0].R.shape == (0, 3, 3)


def test_read_split_errors_name_the_file(tmp_path):
    with pytest.raises(BopFileMissing, match="no 'train_pbr' split folder"):
        read_split(tmp_path)
    (tmp_path / "train_pbr").mkdir()
    with pytest.raises(BopFileError, match="holds no scene folders"):
        split_scene_ids(tmp_path)
    sd = _write_scene(tmp_path, 0, 2)
    cams = bop_io.load_json(bop_io.scene_camera_path(sd))
    bop_io.save_json(bop_io.scene_camera_path(sd), {"0": cams["0"]})
    with pytest.raises(BopFileError, match="scene_camera.json: no entry for im_id 1"):
        read_split(tmp_path)
    bop_io.save_json(bop_io.scene_gt_info_path(sd), {"0": []})
    with pytest.raises(BopFileError, match="im_ids differ from scene_gt.json"):
        read_split(tmp_path)
    bop_io.scene_gt_path(sd).write_text("{not json")
    with pytest.raises(BopFileError, match="scene_gt.json: cannot parse JSON") as exc:
        read_split(tmp_path)
    assert exc.value.kind == "json" and "\n" not in str(exc.value)
    with pytest.raises(FileNotFoundError):  # a missing required file is a FileNotFoundError too
        read_shard(tmp_path / "train_pbr" / "000009")


def test_load_json_object_kinds(tmp_path):
    p = tmp_path / "x.json"
    with pytest.raises(BopFileMissing) as exc:
        load_json_object(p)
    assert exc.value.kind == "missing"
    p.write_text("[1, 2]")
    with pytest.raises(BopFileError, match="expected a JSON object") as exc:
        load_json_object(p)
    assert (exc.value.kind, exc.value.detail) == ("type", "list")
    p.write_text('{"0": 1}')
    assert load_json_object(p) == {"0": 1}


def test_rgb_file_names_the_missing_image(tmp_path):
    sd = _write_scene(tmp_path, 0, 1)
    bop_io.rgb_path(sd, 0).unlink()
    frame = read_shard(sd)[0]
    assert frame.rgb is None
    with pytest.raises(BopFileMissing, match=r"rgb/000000.jpg: missing \(no .jpg or .png\)"):
        frame.rgb_file()


def test_load_targets_adds_up_instances(tmp_path):
    p = tmp_path / "test_targets_bop19.json"
    p.write_text(json.dumps([{"im_id": 3, "inst_count": 2, "obj_id": 5, "scene_id": 1},
                             {"im_id": 3, "obj_id": 6, "scene_id": 1},
                             {"im_id": 3, "inst_count": 1, "obj_id": 5, "scene_id": 1}]))
    assert load_targets(p) == {(1, 3, 5): 3, (1, 3, 6): 1}
