"""Dataset inspection: pose statistics, sidecar label parsing, contact sheet / histograms / summary."""

from __future__ import annotations

import json
import shutil
from collections import Counter

import cv2
import numpy as np
import pytest

from synthgen.geometry import look_at_rotation, rotation_about_axis
from synthgen.dataset.inspection import (
    draw_instance,
    inplane_from_pose,
    inspect_dataset,
    instance_labels,
    pose_statistics,
)
from synthgen.cli.inspect import main


def test_inplane_from_pose_inverts_the_sampler_construction():
    rng = np.random.default_rng(0)
    Rs, angles = [], []
    for _ in range(200):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        cam = rng.uniform(200, 1500) * d
        target = rng.uniform(-20, 20, 3)
        a = rng.uniform(-180, 180)
        Rs.append(rotation_about_axis([0, 0, 1], np.deg2rad(a)) @ look_at_rotation(cam, target))
        angles.append(a)
    # straight down and straight up: the look-at falls back to the model y axis
    for cam, a in (([0, 0, 800.0], 30.0), ([0, 0, -800.0], -120.0)):
        Rs.append(rotation_about_axis([0, 0, 1], np.deg2rad(a)) @ look_at_rotation(np.array(cam), np.zeros(3)))
        angles.append(a)
    got = inplane_from_pose(np.array(Rs))
    diff = (got - np.array(angles) + 180) % 360 - 180
    assert np.abs(diff).max() < 1e-9
    assert np.all((got >= -180) & (got <= 180))
    assert np.isclose(inplane_from_pose(Rs[0]), angles[0])


def test_instance_labels_synthgen_layout():
    entry = {"view": {"inplane": 3.0}, "pose_group": {"id": 4, "member": 2, "size": 3},
             "instances": [{"gt_id": 1, "obj_id": 5, "aspect": 11,
                            "keypoints": {"fps8": {"uv": [[1, 2], [3, 4]], "visible": [True, False]},
                                          "thesis": {"uv": [[5, 6]], "visible": [False]}}},
                           {"gt_id": 0, "obj_id": 2, "aspect": 7, "keypoints": {}}]}
    a = instance_labels(entry, 1)
    assert (a["aspect_id"], a["pose_group"], a["pose_group_member"]) == (11, 4, 2)
    assert a["keypoint_set"] == "thesis" and a["keypoint_sets"] == ["fps8", "thesis"]
    assert a["keypoints_uv"].tolist() == [[5, 6]] and a["keypoints_visible"].tolist() == [False]
    f = instance_labels(entry, 1, keypoint_set="fps8")
    assert f["keypoints_uv"].shape == (2, 2) and f["keypoints_visible"].tolist() == [True, False]
    assert instance_labels(entry, 1, keypoint_set="nope")["keypoints_uv"] is None
    b = instance_labels(entry, 0)  # matched by gt_id, not by list position
    assert b["aspect_id"] == 7 and b["keypoints_uv"] is None and b["pose_group"] == 4


def test_instance_labels_read_only_the_sidecar_schema():
    nothing = {"aspect_id": None, "pose_group": None, "pose_group_member": None, "keypoints_uv": None,
               "keypoints_visible": None, "keypoint_set": None, "keypoint_sets": []}
    assert instance_labels(None, 0) == nothing
    assert instance_labels({"view": {}}, 0) == nothing
    # Keys that synthgen never writes are not read as labels.
    others = [{"instances": [{"aspect_id": 3, "pose_group": 1, "keypoints_2d": [[1, 2]], "keypoints_visible": [1]}]},
              {"instances": [{"aspect": 7}]},  # no gt_id: not matched by list position
              {"aspect_ids": [4, 5]}, {"aspect_id": 9, "pose_group_id": 2}, {"keypoints": [[1, 2, 2]]},
              {"pose_group": 3}]
    for entry in others:
        assert instance_labels(entry, 0) == nothing, entry
    junk = instance_labels({"instances": [{"gt_id": 0, "aspect": "a", "keypoints": {"fps8": {"uv": [[1, "b"]]}}}]}, 0)
    assert junk["aspect_id"] is None and junk["keypoints_uv"] is None and junk["keypoint_set"] == "fps8"


def test_draw_instance_box_hugs_a_cube():
    # A 40 mm cube 400 mm in front of the camera: the drawn box must span its projection.
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    gt = {"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 400.0], "obj_id": 1}
    info = {"min_x": -20, "min_y": -20, "min_z": -20, "size_x": 40, "size_y": 40, "size_z": 40}
    img = np.zeros((240, 320, 3), np.uint8)  # the 160x120 image at scale 2
    draw_instance(img, 2.0, gt, K, info, labels={"keypoints_uv": np.array([[79.5, 59.5]]),
                                                  "keypoints_visible": np.array([False])})
    # Rows through the box centre (tile y ~ 119): box edges are the cyan (B, G, no R) pixels; the x
    # axis is red, the y axis green, the z axis points at the camera and the label sits above the box.
    band = img[112:127]
    cyan = (band[..., 0] > 60) & (band[..., 1] > 60) & (band[..., 2] < 60)
    xs = np.nonzero(cyan.any(axis=0))[0]
    # front face (z = 380 mm): half width 200 * 20 / 380 px; tile coordinate (u + 0.5) * 2 - 0.5
    u_lo, u_hi = 79.5 - 200 * 20 / 380, 79.5 + 200 * 20 / 380
    assert abs(xs.min() - ((u_lo + 0.5) * 2 - 0.5)) <= 1.0
    assert abs(xs.max() - ((u_hi + 0.5) * 2 - 0.5)) <= 1.0
    # the label box is drawn above the bounding box, not over it
    assert (img[:95].sum(axis=2) > 0).any()
    # the hidden keypoint is hollow: its centre pixel stays black
    assert img[119:121, 159:161].max() < 40 and img[116:124, 156:164].max() > 200


def test_inspect_rejects_missing_dataset(tmp_path, capsys):
    with pytest.raises(ValueError, match="no such dataset"):
        inspect_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="train_pbr"):
        inspect_dataset(tmp_path / "empty")
    assert main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("synthgen: error: inspect:") and err.count("\n") == 1
    assert main([str(tmp_path / "empty"), "--images", "x"]) == 2


# ---------------------------------------------------------------------------- the real tiny dataset


def _independent_counts(ds):
    images, instances, objects, shards = 0, 0, Counter(), 0
    for sd in sorted((ds / "train_pbr").iterdir()):
        shards += 1
        gt = json.loads((sd / "scene_gt.json").read_text())
        images += len(gt)
        for lst in gt.values():
            instances += len(lst)
            objects.update(int(g["obj_id"]) for g in lst)
    return images, instances, dict(objects), shards


@pytest.mark.bpy
def test_inspect_tiny_dataset_writes_readable_files(tiny_dataset, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    res = inspect_dataset(ds, n_images=16, seed=0)
    out = ds / "inspect"
    assert res["contact_sheet"] == out / "contact_sheet.png"
    for name in ("contact_sheet.png", "distributions.png", "summary.txt"):
        assert (out / name).is_file()
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.ndim == 3
    # 6 images -> 3 x 2 tiles of 400 px width (160x120 images scaled by 2.5)
    assert sheet.shape[1] >= 3 * 400 and sheet.shape[0] >= 2 * 300
    assert sheet.std() > 10  # not blank
    dist = cv2.imread(str(out / "distributions.png"))
    assert dist is not None and dist.shape[0] >= 600 and dist.shape[1] >= 1200

    images, instances, objects, shards = _independent_counts(ds)
    assert (res["images"], res["instances"], res["objects"], res["shards"]) == (images, instances, objects, shards)
    assert res["image_size"] == (160, 120)
    assert len(res["shown"]) == min(16, images)
    text = (out / "summary.txt").read_text()
    assert f"images: {images}\n" in text and f"instances: {instances}\n" in text
    assert f"shards: {shards}" in text and "image size: 160x120" in text
    for oid, n in objects.items():
        assert f"obj_id {oid}: {n} instances" in text

    assert main([str(ds), "--out", str(tmp_path / "insp"), "--images", "4", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"images: {images}" in printed and str(tmp_path / "insp" / "contact_sheet.png") in printed
    small = cv2.imread(str(tmp_path / "insp" / "contact_sheet.png"))
    assert small.shape[1] >= 2 * 400 and small.shape[1] < sheet.shape[1] + 1


@pytest.mark.bpy
def test_pose_statistics_match_sidecar_views(tiny_dataset):
    all_st = pose_statistics(tiny_dataset)
    n = _independent_counts(tiny_dataset)[1]
    for key in ("distance", "elevation", "azimuth", "inplane", "inplane_pose", "visib_fract", "obj_id",
                "aspect_id", "pose_group", "camera_center"):
        assert len(all_st[key]) == n
    entries = []
    for s, im in zip(all_st["scene_id"], all_st["im_id"]):
        labels = json.loads((tiny_dataset / "train_pbr" / f"{s:06d}" / "synthgen_labels.json").read_text())
        entries.append(labels[str(im)])
    # aspect ids as the sidecar states them (-1 where it has none)
    expected_aspects = [next((i.get("aspect", -1) for i in e.get("instances", []) if i.get("gt_id") == g), -1)
                        for e, g in zip(entries, all_st["gt_idx"])]
    assert all_st["aspect_id"].tolist() == expected_aspects
    # Where the object sits at the world origin unmoved (every image unless pose groups move it), the
    # sidecar's sampled view is the instance's view.
    keep = all_st["inplane_from_sidecar"]
    assert keep.sum() >= 1
    st = {k: v[keep] for k, v in all_st.items()}
    views = [e["view"] for e, k in zip(entries, keep) if k]
    # The object sits at the world origin, so |camera centre| is the sampled shell radius.
    assert np.allclose(st["distance"], np.linalg.norm(st["camera_center"], axis=1))
    assert np.allclose(st["distance"], [v["distance"] for v in views], rtol=1e-9)
    assert np.allclose(st["elevation"], [v["elevation"] for v in views], atol=1e-7)
    assert np.all((st["elevation"] >= 0) & (st["elevation"] <= 90))
    az = (st["azimuth"] - np.array([v["azimuth"] for v in views]) + 180) % 360 - 180
    assert np.abs(az).max() < 1e-7
    ip = (st["inplane_pose"] - np.array([v["inplane"] for v in views]) + 180) % 360 - 180
    assert np.abs(ip).max() < 1e-6
    assert st["inplane_from_sidecar"].all()
    assert np.allclose(st["inplane"], [v["inplane"] for v in views])
    assert np.all((all_st["visib_fract"] >= 0) & (all_st["visib_fract"] <= 1))
    assert np.all((all_st["elevation"] >= 0) & (all_st["elevation"] <= 90))


def _json_only_dataset(root):
    """Two single-instance images of one camera view (no pixels): image 0 unmoved, image 1 moved."""
    from synthgen.dataset import bop_io

    cam = np.array([0.0, -500.0, 500.0])
    R_w2c = rotation_about_axis([0, 0, 1], np.deg2rad(30.0)) @ look_at_rotation(cam, np.zeros(3))
    t_w2c = -R_w2c @ cam
    R_m2w = rotation_about_axis([1, 0, 0], np.deg2rad(2.0))  # a pose-group member: object moved
    sd = bop_io.shard_dir(root, "train_pbr", 0)
    cams = {i: {"cam_K": [100.0, 0, 50, 0, 100, 50, 0, 0, 1], "depth_scale": 0.1,
                "cam_R_w2c": R_w2c.ravel().tolist(), "cam_t_w2c": t_w2c.tolist()} for i in (0, 1)}
    gts = {0: [{"cam_R_m2c": R_w2c.ravel().tolist(), "cam_t_m2c": t_w2c.tolist(), "obj_id": 3}],
           1: [{"cam_R_m2c": (R_w2c @ R_m2w).ravel().tolist(), "cam_t_m2c": t_w2c.tolist(), "obj_id": 3}]}
    view = {"distance": 707.1, "elevation": 45.0, "azimuth": 270.0, "inplane": 30.5}  # 30.5: proves it is read
    bop_io.save_json(bop_io.scene_camera_path(sd), cams)
    bop_io.save_json(bop_io.scene_gt_path(sd), gts)
    bop_io.save_json(bop_io.scene_gt_info_path(sd), {i: [{"visib_fract": 0.25 * (i + 1)}] for i in (0, 1)})
    bop_io.save_json(sd / "synthgen_labels.json", {i: {"view": view, "pose_group": {"id": 0, "member": i},
                                                       "instances": [{"gt_id": 0, "aspect": 5 + i}]} for i in (0, 1)})
    return root


def test_pose_statistics_geometry_and_inplane_source(tmp_path):
    st = pose_statistics(_json_only_dataset(tmp_path / "ds"))
    assert np.allclose(st["distance"][0], 500 * np.sqrt(2))
    assert np.allclose(st["elevation"][0], 45.0) and np.allclose(st["azimuth"][0], 270.0)
    assert np.allclose(st["inplane_pose"][0], 30.0)
    assert st["inplane_from_sidecar"].tolist() == [True, False]
    assert st["inplane"][0] == 30.5 and st["inplane"][1] == st["inplane_pose"][1]
    assert st["aspect_id"].tolist() == [5, 6] and st["pose_group"].tolist() == [0, 0]
    assert st["visib_fract"].tolist() == [0.25, 0.5]
    assert abs(st["elevation"][1] - 45.0) > 0.5  # the moved object sees the camera elsewhere


def test_inspect_fake_dataset_without_blender(tmp_path):
    from tests.test_wds import _fake_dataset

    ds = _fake_dataset(tmp_path / "ds")
    res = inspect_dataset(ds, out_dir=tmp_path / "out", n_images=4, seed=1)
    assert (res["images"], res["instances"], res["shards"]) == (5, 7, 2)
    assert len(res["shown"]) == 4 and res["shown"] == sorted(res["shown"])
    assert res["objects"] == {1: 5, 2: 2} and res["image_size"] == (16, 12)
    assert cv2.imread(str(res["contact_sheet"])).shape[1] == 4 + 2 * (400 + 4)
    assert cv2.imread(str(res["distributions"])) is not None


@pytest.mark.bpy
def test_models_info_box_hugs_the_rendered_object(tiny_dataset):
    """What the contact sheet draws: the projected models_info box contains the mask and is tight."""
    from synthgen.dataset import bop_io
    from synthgen.geometry import project_points
    from synthgen.models import load_models

    info = {int(k): v for k, v in bop_io.load_json(bop_io.models_info_path(tiny_dataset)).items()}
    verts = {m.obj_id: m.vertices for m in load_models(tiny_dataset / "models")}
    bits = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], float)
    for sd in sorted((tiny_dataset / "train_pbr").iterdir()):
        cams, gts = bop_io.load_json(sd / "scene_camera.json"), bop_io.load_json(sd / "scene_gt.json")
        for im, lst in gts.items():
            K = np.reshape(cams[im]["cam_K"], (3, 3))
            for g, gt in enumerate(lst):
                e = info[gt["obj_id"]]
                size = [e["size_x"], e["size_y"], e["size_z"]]
                corners = np.array([e["min_x"], e["min_y"], e["min_z"]]) + bits * size
                R, t = np.reshape(gt["cam_R_m2c"], (3, 3)), np.asarray(gt["cam_t_m2c"])
                box_uv, _ = project_points(corners, K, R, t)
                v_uv, _ = project_points(verts[gt["obj_id"]], K, R, t)
                mask = bop_io.load_mask(bop_io.mask_path(sd, int(im), g))
                ys, xs = np.nonzero(mask)
                # the box encloses the model (and so its mask) ...
                assert np.all(v_uv.min(0) >= box_uv.min(0) - 1e-6) and np.all(v_uv.max(0) <= box_uv.max(0) + 1e-6)
                assert xs.min() >= box_uv[:, 0].min() - 1 and xs.max() <= box_uv[:, 0].max() + 1
                assert ys.min() >= box_uv[:, 1].min() - 1 and ys.max() <= box_uv[:, 1].max() + 1
                # ... and the mask spans the model's projection (to pixel coverage at sharp tips): overlays line up
                assert np.allclose([xs.min(), ys.min()], v_uv.min(0), atol=1.5)
                assert np.allclose([xs.max(), ys.max()], v_uv.max(0), atol=1.5)
