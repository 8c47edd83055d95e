"""Rendered ground truth against independent geometry (real Blender renders, tiny images)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from synthgen.dataset import bop_io
from synthgen.geometry import as_rotation, invert, project_points, transform_points
from synthgen.models import load_models, sample_texture
from synthgen.raster import rasterize
from synthgen.dataset.validate import validate_dataset

from .conftest import run_cli, tiny_overrides

pytestmark = pytest.mark.bpy


def frames(root: Path):
    """Yield (shard_dir, im_id, K, gt, gt_info) for every annotation of a dataset."""
    for shard in sorted((root / "train_pbr").iterdir()):
        cams = bop_io.load_json(shard / "scene_camera.json")
        gts = bop_io.load_json(shard / "scene_gt.json")
        infos = bop_io.load_json(shard / "scene_gt_info.json")
        for im_id in sorted(gts, key=int):
            K = np.asarray(cams[im_id]["cam_K"]).reshape(3, 3)
            for gt_id, (gt, info) in enumerate(zip(gts[im_id], infos[im_id])):
                yield shard, int(im_id), gt_id, K, gt, info


def load(root: Path):
    models = {m.obj_id: m for m in load_models(root / "models")}
    cam = json.loads((root / "camera.json").read_text())
    return models, cam


def test_layout_and_validate(tiny_dataset):
    assert sorted(p.name for p in (tiny_dataset / "train_pbr").iterdir()) == ["000000", "000001"]
    assert not (tiny_dataset / ".synthgen_tmp").exists()
    assert validate_dataset(tiny_dataset) == []
    result = run_cli("validate", str(tiny_dataset))
    assert result.returncode == 0, result.stdout + result.stderr
    shard0 = bop_io.load_json(tiny_dataset / "train_pbr" / "000000" / "scene_gt.json")
    assert sorted(shard0, key=int) == ["0", "1", "2", "3"]
    shard1 = bop_io.load_json(tiny_dataset / "train_pbr" / "000001" / "scene_gt.json")
    assert sorted(shard1, key=int) == ["0", "1"]
    meta = json.loads((tiny_dataset / "synthgen_dataset.json").read_text())
    assert meta["seed"] == 0 and meta["synthgen_version"]
    assert (tiny_dataset / "synthgen_recipe.yaml").read_text().startswith("name: linemod")


def test_masks_match_independent_zbuffer(tiny_dataset):
    models, cam = load(tiny_dataset)
    W, H = cam["width"], cam["height"]
    for shard, im_id, gt_id, K, gt, info in frames(tiny_dataset):
        m = models[gt["obj_id"]]
        R, t = as_rotation(gt["cam_R_m2c"]), np.asarray(gt["cam_t_m2c"])
        mask = bop_io.load_mask(bop_io.mask_path(shard, im_id, gt_id))
        ras = rasterize(m.vertices, m.faces, K, R, t, W, H)
        sil = ras.depth > 0
        iou = (mask & sil).sum() / (mask | sil).sum()
        assert iou >= 0.95, (shard.name, im_id, iou)
        # Visible vertices (on the z-buffer surface) must project inside the rendered mask.
        uv, z = project_points(m.vertices, K, R, t)
        px = np.rint(uv).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
        px, z = px[inside], z[inside]
        zbuf = ras.depth[px[:, 1], px[:, 0]]
        visible = (zbuf > 0) & (np.abs(z - zbuf) < 1.0)
        hit = mask[px[visible, 1], px[visible, 0]]
        assert visible.sum() > 50 and hit.mean() >= 0.99, (shard.name, im_id, hit.mean())


def test_depth_lies_on_mesh_surface(tiny_dataset):
    models, cam = load(tiny_dataset)
    for shard, im_id, gt_id, K, gt, info in frames(tiny_dataset):
        m = models[gt["obj_id"]]
        depth = bop_io.load_depth(bop_io.depth_path(shard, im_id), cam["depth_scale"])
        mask = bop_io.load_mask(bop_io.mask_path(shard, im_id, gt_id))
        assert ((depth > 0) == mask).all()
        v, u = np.nonzero(depth > 0)
        d = depth[v, u]
        pts_cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=1)
        R, t = as_rotation(gt["cam_R_m2c"]), np.asarray(gt["cam_t_m2c"])
        pts_model = transform_points(pts_cam, *invert(R, t))
        mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts_model)
        tol = 1.0 + 0.01 * d
        assert (dist <= tol).mean() == 1.0, (shard.name, im_id, dist.max())


def test_gt_info_recomputed_from_masks(tiny_dataset):
    _, cam = load(tiny_dataset)
    for shard, im_id, gt_id, K, gt, info in frames(tiny_dataset):
        mask = bop_io.load_mask(bop_io.mask_path(shard, im_id, gt_id))
        visib = bop_io.load_mask(bop_io.mask_visib_path(shard, im_id, gt_id))
        depth = bop_io.load_depth(bop_io.depth_path(shard, im_id), cam["depth_scale"])
        ys, xs = np.nonzero(visib)
        assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        ys, xs = np.nonzero(mask)  # the sampler keeps objects inside the image: nothing truncated
        assert info["bbox_obj"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        assert info["px_count_all"] == mask.sum()
        assert info["px_count_visib"] == visib.sum()
        assert info["px_count_valid"] == (mask & (depth > 0)).sum()
        assert info["visib_fract"] == pytest.approx(visib.sum() / mask.sum())


def test_centroid_matches_opencv_projection_to_a_tenth_of_a_pixel(tmp_path):
    """The half-pixel trap: a large object's rendered mask centroid must equal the OpenCV raster's."""
    out = tmp_path / "big"
    result = run_cli("render", "recipe=linemod", f"out={out}", "camera.width=240", "camera.height=180",
                     "camera.fx=430.1", "camera.fy=431.3", "camera.cx=117.3", "camera.cy=92.6",
                     "views.r_min=300", "views.r_max=330", "views.lookat_jitter_mm=0", "views.margin_px=0",
                     "render.samples=4", "render.denoise=false", "num_images=2", "progress=false", "labels.enabled=false",
                     "objects.obj_ids=[1,2]")
    assert result.returncode == 0, result.stderr
    models, cam = load(out)
    for shard, im_id, gt_id, K, gt, info in frames(out):
        m = models[gt["obj_id"]]
        mask = bop_io.load_mask(bop_io.mask_path(shard, im_id, gt_id))
        sil = rasterize(m.vertices, m.faces, K, as_rotation(gt["cam_R_m2c"]), np.asarray(gt["cam_t_m2c"]),
                        cam["width"], cam["height"]).depth > 0
        assert mask.sum() > 3000
        c_render = np.array(np.nonzero(mask)).mean(axis=1)
        c_raster = np.array(np.nonzero(sil)).mean(axis=1)
        assert np.abs(c_render - c_raster).max() < 0.1, (c_render, c_raster)


@pytest.fixture(scope="module")
def textured_dataset(tmp_path_factory):
    """Two images of the builtin textured model only (obj 4, the can)."""
    out = tmp_path_factory.mktemp("tex") / "ds"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=2", "objects.obj_ids=[4]"))
    assert result.returncode == 0, result.stderr
    return out


@pytest.mark.parametrize("which", ["tiny_dataset", "textured_dataset"])
def test_object_colours_show_in_render(which, request):
    """Vertex colours and UV textures reach the render: rendered pixel colours correlate with the
    model's albedo rasterised independently at the GT pose."""
    root = request.getfixturevalue(which)
    models, cam = load(root)
    for shard, im_id, gt_id, K, gt, info in frames(root):
        m = models[gt["obj_id"]]
        colors = m.vertex_colors if m.vertex_colors is not None else sample_texture(m.texture, m.uv)
        ras = rasterize(m.vertices, m.faces, K, as_rotation(gt["cam_R_m2c"]), np.asarray(gt["cam_t_m2c"]),
                        cam["width"], cam["height"], vertex_colors=colors, shade=False)
        rgb = bop_io.load_rgb(bop_io.rgb_path(shard, im_id)).astype(float)
        mask = bop_io.load_mask(bop_io.mask_path(shard, im_id, gt_id))
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & (ras.depth > 0)
        corr = np.corrcoef(rgb[inner].ravel(), ras.rgb[inner].astype(float).ravel())[0, 1]
        assert corr > 0.5, (gt["obj_id"], corr)


def test_pose_group_members_differ_by_bounded_motion(tmp_path):
    out = tmp_path / "groups"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=6", "pose_groups.size=3"))
    assert result.returncode == 0, result.stderr
    shard = out / "train_pbr" / "000000"
    gts = bop_io.load_json(shard / "scene_gt.json")
    cams = bop_io.load_json(shard / "scene_camera.json")
    labels = bop_io.load_json(shard / "synthgen_labels.json")
    for group in range(2):
        ids = [str(3 * group + m) for m in range(3)]
        assert [labels[i]["pose_group"]["member"] for i in ids] == [0, 1, 2]
        assert {labels[i]["pose_group"]["id"] for i in ids} == {group}
        base = gts[ids[0]][0]
        for i in ids[1:]:
            assert cams[i]["cam_R_w2c"] == cams[ids[0]]["cam_R_w2c"]  # the camera does not move
            R_w2c = as_rotation(cams[i]["cam_R_w2c"])
            # Object motion in the world frame, recovered from the two GT poses.
            dR = R_w2c.T @ as_rotation(gts[i][0]["cam_R_m2c"]) @ as_rotation(base["cam_R_m2c"]).T @ R_w2c
            angle = np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            dt = R_w2c.T @ (np.asarray(gts[i][0]["cam_t_m2c"]) - np.asarray(base["cam_t_m2c"]))
            assert 0 < angle <= 3 + 1e-6 and 0 < np.linalg.norm(dt) <= 30 + 1e-6
    assert validate_dataset(out) == []


def test_sidecar_labels_match_scene_gt(tiny_dataset):
    from synthgen.labels.aspects import Aspects, aspect_of
    from synthgen.labels.keypoints import load_keypoints

    n = 0
    for shard, im_id, gt_id, K, gt, info in frames(tiny_dataset):
        labels = bop_io.load_json(shard / "synthgen_labels.json")[str(im_id)]
        inst = labels["instances"][gt_id]
        assert inst["gt_id"] == gt_id and inst["obj_id"] == gt["obj_id"]
        folder = tiny_dataset / "labels" / f"obj_{gt['obj_id']:06d}"
        aspects = Aspects.from_json(folder / "aspects.json")
        kps = load_keypoints(folder / "keypoints.json")
        R, t = as_rotation(gt["cam_R_m2c"]), np.asarray(gt["cam_t_m2c"])
        assert inst["aspect"] == aspect_of(aspects, R, t)
        visib = bop_io.load_mask(bop_io.mask_visib_path(shard, im_id, gt_id))
        assert set(inst["keypoints"]) == {"thesis", "fps8", "random18", "bbox8"}
        for name, entry in inst["keypoints"].items():
            pts = kps[name][inst["aspect"]] if name == "thesis" else kps[name]
            uv, _ = project_points(pts, K, R, t)
            assert np.abs(np.asarray(entry["uv"]) - uv).max() < 2e-3
            px = np.rint(uv).astype(int)
            expected = [bool(visib[y, x]) if 0 <= x < visib.shape[1] and 0 <= y < visib.shape[0] else False
                        for x, y in px]
            assert entry["visible"] == expected
        assert len(inst["keypoints"]["thesis"]["uv"]) == 13
        n += 1
    assert n == 6
    assert (tiny_dataset / "labels" / "obj_000001" / "aspects.png").is_file()


def test_cropped_region_render_reads_back_as_the_uncropped_frame(tmp_path):
    """A region render writes only its border to the EXR; read back, the frame's passes are the same arrays as
    an uncropped render of the same frame (denoised, so OIDN's input is the border in both)."""
    import bpy

    from synthgen.blender.scene import BlenderScene, read_passes
    from synthgen.generate.config import load_recipe
    from synthgen.generate.render import hull_vertices, split_jobs
    from synthgen.models import rescale_to_diameter

    cfg = load_recipe("linemod", [*tiny_overrides(tmp_path / "ds"), "render.denoise=true", "labels.enabled=false"])
    models = rescale_to_diameter(load_models(cfg.objects.source, unit=cfg.objects.unit), cfg.objects.diameter_mm)
    planner = split_jobs(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models})[0].planner
    scene = BlenderScene(cfg, models, threads=2)
    try:
        # At 120 rows a border ending at row 57 is one of those float32 truncates to another row.
        for index, region in ((0, None), (1, None), (1, [0, 0, 160, 57])):
            spec = planner.plan(index)
            spec.region = region or spec.region
            cropped = scene.render(spec)
            x0, y0, x1, y1 = scene.border_pixels()
            assert region is None or [x0, y0, x1, y1] != region  # a row off: the planned box would not fit
            # The EXR holds the border only.
            assert read_passes(scene.exr_path, x1 - x0, y1 - y0)[0].shape == (y1 - y0, x1 - x0, 4)
            scene.apply(spec)
            scene.scene.render.use_crop_to_border = False
            bpy.ops.render.render(write_still=True)
            full = read_passes(scene.exr_path, spec.width, spec.height)
            assert (x1 - x0, y1 - y0) != (spec.width, spec.height)
            for a, b in zip(cropped, full):
                np.testing.assert_array_equal(a, b)
    finally:
        scene.close()
