"""Every scene recipe renders a few tiny images with real Blender, passes ``synthgen validate``, and its
ground truth agrees with geometry we compute independently (z-buffer, collision checks)."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from synthgen.models import load_models
from synthgen.generate.props import Prop, prop_mesh
from synthgen.raster import silhouette
from synthgen.cli.validate import main as validate_main

from .conftest import TINY, run_cli, write_room_blend

pytestmark = pytest.mark.bpy

SMALL_3D = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
            "camera.cy=60.3", "render.samples=4", "render.denoise=false", "progress=false", "labels.enabled=false"]


def render(tmp_path: Path, recipe: str, *overrides: str) -> Path:
    out = tmp_path / recipe
    result = run_cli("render", f"recipe={recipe}", f"out={out}", *overrides)
    assert result.returncode == 0, result.stderr
    assert validate_main([str(out)]) == 0
    return out


def shard_json(out: Path, split: str, name: str) -> dict:
    return json.loads((out / split / "000000" / name).read_text())


def world_vertices(model, gt: dict, cam: dict) -> np.ndarray:
    """The model's vertices in the world frame, from its GT pose (model to camera) and the camera pose."""
    R_w2c = np.asarray(cam["cam_R_w2c"]).reshape(3, 3)
    R = R_w2c.T @ np.asarray(gt["cam_R_m2c"]).reshape(3, 3)
    t = R_w2c.T @ (np.asarray(gt["cam_t_m2c"]) - np.asarray(cam["cam_t_w2c"]))
    return model.vertices @ R.T + t


def test_occluded_targets_keep_visib_fract_in_range_and_masks_match_geometry(tmp_path):
    out = render(tmp_path, "linemod", *TINY, "num_images=3", "labels.enabled=false", "occluders.count_min=1",
                 "occluders.count_max=2", "occluders.visib_min=0.35", "occluders.visib_max=0.75",
                 "distractors.count_min=1", "distractors.count_max=3", "lights.types=[point,spot,area]",
                 "materials.hue_jitter=0.1")
    infos = shard_json(out, "train_pbr", "scene_gt_info.json")
    gts = shard_json(out, "train_pbr", "scene_gt.json")
    cams = shard_json(out, "train_pbr", "scene_camera.json")
    models = {m.obj_id: m for m in load_models(out / "models")}
    for im, (info,) in infos.items():
        # Edge pixels may differ between Cycles and our z-buffer: allow 3 points of visib_fract.
        assert 0.35 - 0.03 <= info["visib_fract"] <= 0.75 + 0.03, (im, info)
        gt = gts[im][0]
        K = np.asarray(cams[im]["cam_K"]).reshape(3, 3)
        mask = cv2.imread(str(out / "train_pbr/000000/mask" / f"{int(im):06d}_000000.png"), 0) > 0
        visib = cv2.imread(str(out / "train_pbr/000000/mask_visib" / f"{int(im):06d}_000000.png"), 0) > 0
        m = models[gt["obj_id"]]
        expected = silhouette(m.vertices, m.faces, K, np.asarray(gt["cam_R_m2c"]).reshape(3, 3),
                              np.asarray(gt["cam_t_m2c"]), 160, 120)
        iou = (mask & expected).sum() / (mask | expected).sum()
        assert iou > 0.97, iou  # mask = the whole silhouette, occluders ignored
        assert not (visib & ~mask).any() and visib.sum() < mask.sum()
    labels = shard_json(out, "train_pbr", "synthgen_labels.json")
    roles = collections.Counter(p["role"] for entry in labels.values() for p in entry["props"])
    assert roles["occluder"] >= 3 and roles["distractor"] >= 3


def test_clutter_rests_on_the_table_without_interpenetration(tmp_path):
    out = render(tmp_path, "clutter", *SMALL_3D, "num_images=2", "scene.targets_min=3", "scene.targets_max=4",
                 "distractors.count_min=3", "distractors.count_max=4")
    gts = shard_json(out, "train_pbr", "scene_gt.json")
    cams = shard_json(out, "train_pbr", "scene_camera.json")
    labels = shard_json(out, "train_pbr", "synthgen_labels.json")
    models = {m.obj_id: m for m in load_models(out / "models")}
    for im in gts:
        assert len(gts[im]) >= 3
        meshes = [trimesh.Trimesh(world_vertices(models[gt["obj_id"]], gt, cams[im]), models[gt["obj_id"]].faces,
                                  process=False) for gt in gts[im]]
        meshes += [prop_mesh(Prop(**p), models) for p in labels[im]["props"]]
        manager = trimesh.collision.CollisionManager()
        for k, mesh in enumerate(meshes):
            manager.add_object(str(k), mesh)
        _, contacts = manager.in_collision_internal(return_data=True)
        depth = max((c.depth for c in contacts), default=0.0)
        assert depth < 3.0, f"bodies interpenetrate by {depth:.1f} mm"
        # At rest: each body lies on the table top (z = 0) or the floor (z = -760), or on another body.
        lowest = np.array([m.vertices[:, 2].min() for m in meshes])
        assert np.sum(np.abs(lowest) < 3.0) >= 2
        for k, mesh in enumerate(meshes):
            if abs(lowest[k]) < 3.0 or abs(lowest[k] + 760.0) < 3.0:
                continue
            others = trimesh.collision.CollisionManager()
            for j, other in enumerate(meshes):
                if j != k:
                    others.add_object(str(j), other)
            assert others.min_distance_single(mesh) < 3.0, f"body {k} floats at z = {lowest[k]:.0f} mm"


def test_cars_splits_have_the_requested_quadrant_counts(tmp_path):
    out = render(tmp_path, "cars", "camera.width=64", "camera.height=64", "camera.fx=56", "camera.fy=56",
                 "camera.cx=31.5", "camera.cy=31.5", "render.samples=2", "render.denoise=false", "progress=false",
                 "labels.enabled=false", "splits.train_pbr.num_images=10", "splits.val.num_images=4",
                 "splits.test.num_images=4")
    counts = {}
    for split in ("train_pbr", "val", "test"):
        labels = shard_json(out, split, "synthgen_labels.json")
        counts[split] = sorted(collections.Counter(v["view"]["quadrant"] for v in labels.values()).items())
        cams = shard_json(out, split, "scene_camera.json")
        for im, label in labels.items():
            R = np.asarray(cams[im]["cam_R_w2c"]).reshape(3, 3)
            cam = -R.T @ np.asarray(cams[im]["cam_t_w2c"])
            assert 4999 <= np.linalg.norm(cam) <= 15001 + 450  # shell radii (+ look-at jitter)
        assert (out / split / "000000" / "mask").is_dir()
    assert counts["train_pbr"] == [(0, 3), (1, 3), (2, 3), (3, 1)]
    assert counts["val"] == counts["test"] == [(0, 1), (1, 1), (2, 1), (3, 1)]
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert list(info) == ["1"] and abs(info["1"]["diameter"] - 4500) < 1e-3
    assert (out / "test" / "000000" / "rgba").is_dir()


def test_junkshop_targets_sit_in_the_interior_and_are_visible(tmp_path):
    out = render(tmp_path, "junkshop", *SMALL_3D, "num_images=2", "scene.targets_max=2")
    infos = shard_json(out, "train_pbr", "scene_gt_info.json")
    for im, entries in infos.items():
        assert entries[0]["visib_fract"] >= 0.2 and entries[0]["px_count_visib"] > 50
    depth = cv2.imread(str(out / "train_pbr/000000/depth/000000.png"), cv2.IMREAD_UNCHANGED)
    assert (depth > 0).mean() > 0.95  # the interior fills the frame: depth everywhere
    labels = shard_json(out, "train_pbr", "synthgen_labels.json")
    assert [labels[str(i)]["layout"] for i in range(2)] == [0, 1]  # recipe: scene.layouts=3, one per frame


def test_user_blend_scene(tmp_path):
    """A .blend written by Blender (floor, table, a wall, a lamp) is used as the scene."""
    blend = write_room_blend(tmp_path / "room.blend")
    out = render(tmp_path, "junkshop", *SMALL_3D, f"scene.blend={blend}", "num_images=2", "views.r_min=500",
                 "views.r_max=900", "output.depth_scale=0.25")
    gts = shard_json(out, "train_pbr", "scene_gt.json")
    cams = shard_json(out, "train_pbr", "scene_camera.json")
    models = {m.obj_id: m for m in load_models(out / "models")}
    for im in gts:
        gt = gts[im][0]
        z = world_vertices(models[gt["obj_id"]], gt, cams[im])[:, 2].min()
        assert min(abs(z - 0.0), abs(z - 720.0)) < 1.0  # standing on the floor or on the table top


def test_curriculum_writes_named_splits_of_pose_groups(tmp_path):
    out = render(tmp_path, "curriculum", *SMALL_3D, "splits.train_uniform.num_images=3",
                 "splits.train_photos.num_images=3", "splits.train_junkshop.num_images=3")
    for split in ("train_uniform", "train_photos", "train_junkshop"):
        labels = shard_json(out, split, "synthgen_labels.json")
        groups = [labels[str(i)]["pose_group"] for i in range(3)]
        assert [g["member"] for g in groups] == [0, 1, 2] and len({g["id"] for g in groups}) == 1
        for g in groups[1:]:
            assert g["rotation_deg"] <= 3.0 and np.linalg.norm(g["translation_mm"]) <= 30.0
    meta = json.loads((out / "synthgen_dataset.json").read_text())
    assert meta["splits"] == ["train_uniform", "train_photos", "train_junkshop"]


def test_material_jitter_changes_colours_but_not_ground_truth(tmp_path):
    plain = render(tmp_path / "a", "linemod", *TINY, "num_images=2", "labels.enabled=false")
    jittered = render(tmp_path / "b", "linemod", *TINY, "num_images=2", "labels.enabled=false",
                      "materials.hue_jitter=0.5", "materials.value_jitter=0.6", "materials.roughness_min=0.1",
                      "materials.roughness_max=0.9")
    for im in (0, 1):
        name = f"{im:06d}_000000.png"
        a = cv2.imread(str(plain / "train_pbr/000000/mask" / name), 0)
        b = cv2.imread(str(jittered / "train_pbr/000000/mask" / name), 0)
        np.testing.assert_array_equal(a, b)
        rgb_a = cv2.imread(str(plain / "train_pbr/000000/rgb" / f"{im:06d}.jpg")).astype(float)
        rgb_b = cv2.imread(str(jittered / "train_pbr/000000/rgb" / f"{im:06d}.jpg")).astype(float)
        inside = a > 0
        assert np.abs(rgb_a[inside] - rgb_b[inside]).mean() > 8.0  # the object's colours moved
        assert np.abs(rgb_a[~inside] - rgb_b[~inside]).mean() < 1.0  # the background did not
    materials = [shard_json(d, "train_pbr", "synthgen_labels.json")["0"]["materials"][0] for d in (plain, jittered)]
    assert materials[0]["hue_shift"] == 0.0 and materials[0]["value"] == 1.0
    assert abs(materials[1]["hue_shift"]) > 0 and materials[1]["value"] != 1.0
