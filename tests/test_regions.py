"""Targets-first regions (pure numpy): the visible targets' boxes, their merging and the feathered blend."""

from __future__ import annotations

import numpy as np

from synthgen.generate.regions import blend_region, merge_boxes, region_weight, target_regions, visible_boxes


def _index(height: int = 80, width: int = 80) -> np.ndarray:
    index = np.zeros((height, width), np.float32)
    index[10:20, 5:15] = 1  # target 0
    index[12:30, 40:50] = 3  # target 2; target 1 is hidden
    index[66:68, 70:80] = 2.0001  # target 1 (index pass values are floats), at the right border
    return index


def test_visible_boxes_are_each_targets_pixel_box():
    assert visible_boxes(_index()) == [[5, 10, 15, 20], [70, 66, 80, 68], [40, 12, 50, 30]]
    assert visible_boxes(np.zeros((4, 4))) == []


def test_overlapping_boxes_merge_into_their_union_and_separate_ones_stay():
    assert merge_boxes([[0, 0, 4, 4], [3, 3, 6, 6], [10, 10, 12, 12]]) == [[0, 0, 6, 6], [10, 10, 12, 12]]
    # A chain: the union of the first two then overlaps the third.
    assert merge_boxes([[0, 0, 2, 2], [5, 5, 7, 7], [1, 1, 6, 6]]) == [[0, 0, 7, 7]]


def test_target_regions_grow_by_the_margin_clip_to_the_image_and_merge():
    assert target_regions(_index(), margin=4) == [[1, 6, 19, 24], [36, 8, 54, 34], [66, 62, 80, 72]]
    # With a larger margin the first two overlap and become one region.
    assert target_regions(_index(), margin=13) == [[0, 0, 63, 43], [57, 53, 80, 80]]


def test_region_weight_is_one_in_the_core_zero_outside_and_ramps_inside_inner_edges():
    w = region_weight((60, 80), [20, 10, 60, 50], feather=8)
    assert w[30, 40] == 1.0 and w[18:42, 28:52].min() == 1.0
    assert w[:10].max() == 0 and w[50:].max() == 0 and w[:, :20].max() == 0 and w[:, 60:].max() == 0
    row = w[30, 20:28]
    assert np.all(np.diff(row) > 0) and 0 < row[0] < 0.1 and row[-1] < 1
    # An edge on the image border is no seam: full weight up to it.
    w = region_weight((60, 80), [0, 0, 30, 60], feather=8)
    assert w[0, 0] == 1.0 and w[59, 21] == 1.0 and w[30, 29] < 0.1


def test_blend_takes_the_region_render_in_the_core_and_the_frame_outside():
    rng = np.random.default_rng(0)
    low, high = rng.random((60, 80, 4), np.float32), rng.random((60, 80, 4), np.float32)
    region = [20, 10, 60, 50]
    out = blend_region(low, high, region, feather=8)
    w = region_weight((60, 80), region, 8)
    assert np.array_equal(out[w == 1], high[w == 1])
    assert np.array_equal(out[w == 0], low[w == 0])
    ramp = (w > 0) & (w < 1)
    lo, hi = np.minimum(low, high)[ramp], np.maximum(low, high)[ramp]
    assert np.all((out[ramp] >= lo - 1e-6) & (out[ramp] <= hi + 1e-6))
