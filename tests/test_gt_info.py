"""Tests of synthgen.dataset.gt_info against hand-computed bop_toolkit semantics."""

import json

import numpy as np
import pytest

from synthgen.dataset.gt_info import (
    bbox_from_mask,
    crop_canvas,
    depth_to_distance,
    embed_in_canvas,
    gt_info_entry,
    visib_mask,
)

H, W = 24, 32


def test_bbox_from_mask_w_is_xmax_minus_xmin():
    m = np.zeros((H, W), bool)
    m[5:9, 10:20] = True  # rows 5..8, cols 10..19
    assert bbox_from_mask(m) == [10, 5, 9, 3]
    m2 = np.zeros((H, W), bool)
    m2[7, 3] = True
    assert bbox_from_mask(m2) == [3, 7, 0, 0]  # single pixel: w = h = 0
    assert bbox_from_mask(np.zeros((H, W), bool)) == [-1, -1, -1, -1]
    assert all(type(v) is int for v in bbox_from_mask(m))


def test_embed_and_crop_canvas():
    m = np.zeros((H, W), bool)
    m[0, 0] = m[H - 1, W - 1] = True
    c = embed_in_canvas(m)
    assert c.shape == (3 * H, 3 * W) and c.sum() == 2
    assert c[H, W] and c[2 * H - 1, 2 * W - 1]
    np.testing.assert_array_equal(crop_canvas(c), m)


def test_truncated_object():
    # Silhouette on the canvas: canvas rows 20..29 (image rows -4..5), canvas cols 26..45 (image -6..13).
    canvas = np.zeros((3 * H, 3 * W), bool)
    canvas[H - 4 : H + 6, W - 6 : W + 14] = True
    in_image = canvas[H : 2 * H, W : 2 * W]
    assert in_image.sum() == 6 * 14
    visib = in_image.copy()
    visib[:, :4] = False  # occluded on the left: image cols 4..13 visible
    depth_valid = np.ones((H, W), bool)
    depth_valid[0, :] = False  # one row without depth
    info = gt_info_entry(canvas, visib, depth_valid)
    assert info["px_count_all"] == 10 * 20
    assert info["px_count_all"] > in_image.sum()
    assert info["bbox_obj"] == [-6, -4, 19, 9]  # not clipped, negative x / y
    assert info["bbox_visib"] == [4, 0, 9, 5]
    assert info["px_count_valid"] == 5 * 14
    assert info["px_count_visib"] == 6 * 10
    assert info["visib_fract"] == pytest.approx(60 / 200)
    assert type(info["visib_fract"]) is float
    assert all(type(info[k]) is int for k in ("px_count_all", "px_count_valid", "px_count_visib"))
    json.dumps(info)  # JSON-ready


def test_empty_visib_gives_minus_one_boxes():
    canvas = np.zeros((3 * H, 3 * W), bool)
    canvas[H + 2 : H + 8, W + 3 : W + 9] = True
    info = gt_info_entry(canvas, np.zeros((H, W), bool), np.ones((H, W), bool))
    assert info["bbox_obj"] == [-1, -1, -1, -1]  # bop_toolkit: -1 whenever nothing is visible
    assert info["bbox_visib"] == [-1, -1, -1, -1]
    assert info["px_count_visib"] == 0 and info["visib_fract"] == 0.0
    assert info["px_count_all"] == 36 and info["px_count_valid"] == 36
    # Entirely empty silhouette.
    info = gt_info_entry(np.zeros((3 * H, 3 * W), bool), np.zeros((H, W), bool), np.ones((H, W), bool))
    assert info["px_count_all"] == 0 and info["visib_fract"] == 0.0 and info["bbox_obj"] == [-1] * 4


def test_shape_checks():
    with pytest.raises(ValueError):
        gt_info_entry(np.zeros((H, W), bool), np.zeros((H, W), bool), np.zeros((H, W), bool))


def test_visib_delta_rule():
    d_model = np.array([[0.0, 100.0, 100.0, 100.0, 100.0, 130.0]])
    d_scene = np.array([[50.0, 100.0, 85.0, 84.9, 0.0, 200.0]])
    v = visib_mask(d_model, d_scene, delta_mm=15.0)
    # col0: not in silhouette; col1: equal; col2: diff = 15 <= 15; col3: diff 15.1 occluded;
    # col4: no scene depth -> visible; col5: model in front of scene -> visible.
    np.testing.assert_array_equal(v, [[False, True, True, False, True, True]])
    v5 = visib_mask(d_model, d_scene, delta_mm=5.0)
    np.testing.assert_array_equal(v5, [[False, True, False, False, True, True]])
    assert v.dtype == bool


def test_visib_with_K_uses_distance():
    K = np.array([[100.0, 0, 0.0], [0, 100.0, 0.0], [0, 0, 1]])
    # Pixel (0, 100) is at 45 deg from the axis: distance = depth * sqrt(2).
    d_model = np.zeros((1, 101))
    d_scene = np.zeros((1, 101))
    d_model[0, 100], d_scene[0, 100] = 100.0, 88.0  # depth diff 12 <= 15, distance diff 16.97 > 15
    d_model[0, 0], d_scene[0, 0] = 100.0, 88.0  # on the axis: distance == depth
    np.testing.assert_allclose(depth_to_distance(d_model, K)[0, 100], 100 * np.sqrt(2))
    assert visib_mask(d_model, d_scene, 15.0)[0, 100]
    v = visib_mask(d_model, d_scene, 15.0, K=K)
    assert v[0, 0] and not v[0, 100]
