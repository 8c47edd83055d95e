"""The sidecar schema's reader and accessors (no Blender)."""

from __future__ import annotations

import pytest

from synthgen.dataset import bop_io
from synthgen.dataset.shards import sidecar_path
from synthgen.dataset.sidecar import NO_ASPECT, instance_aspect, instances_by_gt_id, keypoint_sets, pose_group, read_sidecar

ENTRY = {"view": {"azimuth": 10.0}, "pose_group": {"id": 2, "member": 1, "size": 3},
         "instances": [{"gt_id": 1, "obj_id": 5, "aspect": 11,
                        "keypoints": {"fps8": {"uv": [[1.0, 2.0]], "visible": [True]}}},
                       {"gt_id": 0, "obj_id": 2, "aspect": 7, "keypoints": {}}]}


def test_read_sidecar_keys_entries_by_im_id(tmp_path):
    assert read_sidecar(tmp_path) == {}  # any BOP shard without synthgen's labels
    bop_io.save_json(sidecar_path(tmp_path), {0: ENTRY, 10: {"view": {}}})
    labels = read_sidecar(tmp_path)
    assert sorted(labels) == [0, 10] and labels[0] == ENTRY


@pytest.mark.parametrize("text", ["{", "[1, 2]", '{"a": {}}'])
def test_read_sidecar_names_a_malformed_file(tmp_path, text):
    sidecar_path(tmp_path).write_text(text)
    with pytest.raises(ValueError, match="synthgen_labels.json"):
        read_sidecar(tmp_path)


def test_accessors_follow_the_schema():
    instances = instances_by_gt_id(ENTRY)
    assert sorted(instances) == [0, 1] and instances[1]["obj_id"] == 5
    assert instance_aspect(instances[1]) == 11 and instance_aspect(None) == NO_ASPECT
    assert keypoint_sets(instances[1])["fps8"]["visible"] == [True] and keypoint_sets(instances[0]) == {}
    assert pose_group(ENTRY)["member"] == 1
    for missing in (None, {}, {"instances": "x", "pose_group": {"member": 0}}):
        assert instances_by_gt_id(missing) == {} and pose_group(missing) is None
