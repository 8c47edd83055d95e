"""Tests of synthgen.dataset.bop_io (BOP JSON / image I/O and scenewise paths)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from synthgen.dataset import bop_io


def test_json_roundtrip_and_bop_layout(tmp_path):
    data = {
        10: [{"obj_id": 1, "cam_t_m2c": [1.5, -2.0, 800.0], "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}],
        "2": [{"obj_id": np.int64(5), "cam_t_m2c": np.array([0.0, 0.0, 600.0]), "cam_R_m2c": np.eye(3).ravel()}],
        0: [],
    }
    p = tmp_path / "scene_gt.json"
    bop_io.save_json(p, data)
    text = p.read_text()
    lines = text.split("\n")
    # One top-level entry per line, numeric key order (0, 2, 10 — not "0", "10", "2").
    assert lines[0] == "{" and lines[-1] == "}"
    assert [ln.split(":")[0].strip() for ln in lines[1:-1]] == ['"0"', '"2"', '"10"']
    assert lines[1] == '  "0": [],'
    assert lines[3] == (
        '  "10": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [1.5, -2.0, 800.0], "obj_id": 1}]'
    )
    assert not lines[3].endswith(",") and lines[2].endswith(",")
    loaded = bop_io.load_json(p)
    assert set(loaded) == {"0", "2", "10"}
    assert loaded["2"][0]["obj_id"] == 5 and loaded["2"][0]["cam_t_m2c"] == [0.0, 0.0, 600.0]
    as_int = bop_io.load_json(p, keys_to_int=True)
    assert sorted(as_int) == [0, 2, 10]
    assert json.loads(text) == loaded
    # No temporary files left behind.
    assert [q.name for q in tmp_path.iterdir()] == ["scene_gt.json"]


def test_json_nested_int_keys_and_list(tmp_path):
    p = tmp_path / "x.json"
    bop_io.save_json(p, {"a": {"1": 2}, "b": 3})
    assert bop_io.load_json(p, keys_to_int=True) == {"a": {1: 2}, "b": 3}
    bop_io.save_json(p, [1, {"k": 2}])
    assert p.read_text() == '[\n  1,\n  {"k": 2}\n]'
    bop_io.save_json(p, {})
    assert bop_io.load_json(p) == {}
    with pytest.raises(ValueError):
        bop_io.save_json(p, {"x": float("nan")})
    assert bop_io.load_json(p) == {}  # failed write left the old file intact


def test_depth_roundtrip_and_overflow(tmp_path):
    p = tmp_path / "d" / "000000.png"
    depth = np.array([[0.0, 100.04, 250.06], [6553.5, 1.0, 0.0]])
    bop_io.save_depth(p, depth, 0.1)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[0, 1000, 2501], [65535, 10, 0]])
    back = bop_io.load_depth(p, 0.1)
    assert back.dtype == np.float64
    np.testing.assert_allclose(back, depth, atol=0.05 + 1e-9)
    assert back[0, 0] == 0 and back[1, 2] == 0
    with pytest.raises(ValueError, match=r"6553\.6"):
        bop_io.save_depth(tmp_path / "bad.png", np.array([[6553.6]]), 0.1)
    with pytest.raises(ValueError):
        bop_io.save_depth(tmp_path / "bad.png", np.array([[np.inf]]), 1.0)
    with pytest.raises(ValueError):
        bop_io.save_depth(tmp_path / "bad.png", np.array([[1.0]]), 0.0)
    assert not (tmp_path / "bad.png").exists()


def test_mask_roundtrip(tmp_path):
    m = np.zeros((24, 32), bool)
    m[3:9, 5:20] = True
    p = tmp_path / "mask" / "000001_000002.png"
    bop_io.save_mask(p, m)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and set(np.unique(raw)) == {0, 255}
    back = bop_io.load_mask(p)
    assert back.dtype == bool
    np.testing.assert_array_equal(back, m)


def test_rgb_roundtrip_png_and_jpeg(tmp_path):
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[..., 0] = 200  # pure-ish red: catches a BGR/RGB swap
    rgb[..., 1] = np.arange(32, dtype=np.uint8)[None] * 4
    p = tmp_path / "a.png"
    bop_io.save_rgb(p, rgb)
    np.testing.assert_array_equal(bop_io.load_rgb(p), rgb)
    # OpenCV reads BGR: the file's first channel as read by cv2 must be blue = 0.
    assert cv2.imread(str(p))[..., 0].max() == 0
    j = tmp_path / "rgb" / "000000.jpg"
    bop_io.save_rgb(j, rgb, jpeg_quality=95)
    back = bop_io.load_rgb(j)
    assert back.shape == rgb.shape and back.dtype == np.uint8
    assert np.abs(back.astype(int) - rgb).mean() < 3
    assert back[..., 0].mean() > 150 and back[..., 2].mean() < 50
    with pytest.raises(ValueError):
        bop_io.save_rgb(tmp_path / "a.bmpx", rgb)
    with pytest.raises(FileNotFoundError):
        bop_io.load_rgb(tmp_path / "missing.png")


def test_paths():
    sd = bop_io.shard_dir("root", "train_pbr", 3)
    assert sd == Path("root/train_pbr/000003")
    assert bop_io.rgb_path(sd, 7) == sd / "rgb" / "000007.jpg"
    assert bop_io.rgb_path(sd, 7, ext=".png") == sd / "rgb" / "000007.png"
    assert bop_io.depth_path(sd, 12) == sd / "depth" / "000012.png"
    assert bop_io.mask_path(sd, 7, 1) == sd / "mask" / "000007_000001.png"
    assert bop_io.mask_visib_path(sd, 7, 11) == sd / "mask_visib" / "000007_000011.png"
    assert bop_io.scene_gt_info_path(sd) == sd / "scene_gt_info.json"
    assert bop_io.model_path("root", 5) == Path("root/models/obj_000005.ply")
    assert bop_io.models_info_path("root") == Path("root/models/models_info.json")
    assert bop_io.camera_path("root") == Path("root/camera.json")


def test_split_root_accepts_a_dataset_or_one_of_its_split_folders(tmp_path):
    from synthgen.dataset.bop_io import split_root

    (tmp_path / "models").mkdir()
    (tmp_path / "train_pbr" / "000000").mkdir(parents=True)
    (tmp_path / "val" / "000003").mkdir(parents=True)
    assert split_root(tmp_path) == (tmp_path, "train_pbr")
    assert split_root(tmp_path / "val") == (tmp_path, "val")
    assert split_root(tmp_path / "val", "val") == (tmp_path, "val")
    assert split_root(tmp_path / "nothing") == (tmp_path / "nothing", "train_pbr")  # left for the caller's error
