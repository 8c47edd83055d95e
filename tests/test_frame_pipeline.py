"""The render worker's per-frame pipeline on synthetic passes (no Blender): masks, gt_info, depth, exposure."""

import dataclasses

import cv2
import numpy as np
import pytest
import trimesh
from omegaconf import OmegaConf

from synthgen.dataset import bop_io
from synthgen.generate.config import load_recipe
from synthgen.generate.frame_pipeline import (FrameSettings, FrameWriter, RenderedPasses, frame_exposure, process_frame,
                                             write_frame)
from synthgen.models import ObjectModel
from synthgen.raster import rasterize
from synthgen.generate.sampling import FrameSpec, ObjectPlacement
from synthgen.dataset.shards import fragment_path, frame_done

W, H = 64, 48
K = [[80.0, 0.0, 32.0], [0.0, 80.0, 24.0], [0.0, 0.0, 1.0]]
EYE = np.eye(3)
BACKGROUND = 1e10  # depth of empty pixels in the renderer's pass, metres
SETTINGS = FrameSettings(exposure=1.0, auto_exposure=False,
                         backgrounds=OmegaConf.create({"kind": "uniform", "color_match": 0.0}),
                         seed=0, depth_scale=0.1, visib_delta_mm=15.0, jpeg_quality=95, keep_object_rgba=False)


def box(obj_id: int, size_mm: float) -> ObjectModel:
    mesh = trimesh.creation.box(extents=[size_mm] * 3)
    return ObjectModel(obj_id, f"box{obj_id}", np.asarray(mesh.vertices), np.asarray(mesh.faces))


def frame_of(*placements) -> FrameSpec:
    objects = [ObjectPlacement(obj_id, EYE.tolist(), list(t)) for obj_id, t in placements]
    return FrameSpec(index=0, shard=0, im_id=0, K=K, width=W, height=H, R_w2c=EYE.tolist(), t_w2c=[0, 0, 0],
                     objects=objects, background_rgb=[0.2, 0.4, 0.6])


def passes_of(models, spec: FrameSpec, grey: float = 0.5) -> RenderedPasses:
    """What a renderer would hand over: the nearest instance per pixel, grey over a transparent background."""
    depth_mm = np.full((H, W), np.inf)
    index = np.zeros((H, W), np.float32)
    for gt_id, placement in enumerate(spec.objects):
        model = models[placement.obj_id]
        own = rasterize(model.vertices, model.faces, K, EYE, placement.t_m2w, W, H).depth
        nearer = (own > 0) & (own < depth_mm)
        depth_mm[nearer] = own[nearer]
        index[nearer] = gt_id + 1
    covered = index > 0
    rgba = np.zeros((H, W, 4), np.float32)
    rgba[covered] = [grey, grey, grey, 1.0]
    depth_m = np.where(covered, depth_mm / 1000.0, BACKGROUND).astype(np.float32)
    return RenderedPasses(rgba, depth_m, index)


def own_silhouette(model, t) -> np.ndarray:
    return rasterize(model.vertices, model.faces, K, EYE, t, W, H).depth > 0


def bbox_of(mask: np.ndarray) -> list:
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def test_a_lone_box_is_its_rendered_pixels():
    models = {1: box(1, 40.0)}
    spec = frame_of((1, (0.0, 0.0, 400.0)))
    passes = passes_of(models, spec)
    ann = process_frame(passes, spec, SETTINGS, models)
    seen = passes.index == 1
    np.testing.assert_array_equal(ann.masks[0], seen)
    np.testing.assert_array_equal(ann.masks_visib[0], seen)
    info = ann.scene_gt_info[0]
    assert info["px_count_all"] == info["px_count_visib"] == info["px_count_valid"] == seen.sum() > 0
    assert info["bbox_obj"] == info["bbox_visib"] == bbox_of(seen)
    assert info["visib_fract"] == 1.0
    np.testing.assert_allclose(ann.depth_mm[seen], passes.depth_m[seen] * 1000.0, rtol=1e-6)
    assert (ann.depth_mm[~seen] == 0).all()
    assert ann.scene_gt == [{"cam_R_m2c": EYE.reshape(-1).tolist(), "cam_t_m2c": [0.0, 0.0, 400.0], "obj_id": 1}]
    assert ann.scene_camera["depth_scale"] == 0.1
    assert (ann.rgb[~seen] == np.round(np.array([0.2, 0.4, 0.6]) * 255)).all()  # the uniform background


def test_a_box_behind_another_is_partly_visible():
    models = {1: box(1, 60.0), 2: box(2, 30.0)}
    back, front = (0.0, 0.0, 500.0), (10.0, 5.0, 300.0)
    spec = frame_of((1, back), (2, front))
    ann = process_frame(passes_of(models, spec), spec, SETTINGS, models)
    back_all, front_all = own_silhouette(models[1], back), own_silhouette(models[2], front)
    back_visible = back_all & ~front_all
    assert 0 < back_visible.sum() < back_all.sum()
    np.testing.assert_array_equal(ann.masks[0], back_all)  # BOP's mask ignores occlusion
    np.testing.assert_array_equal(ann.masks_visib[0], back_visible)
    np.testing.assert_array_equal(ann.masks_visib[1], front_all)
    info = ann.scene_gt_info[0]
    assert info["px_count_all"] == back_all.sum()
    assert info["px_count_visib"] == back_visible.sum()
    assert info["visib_fract"] == pytest.approx(back_visible.sum() / back_all.sum())
    assert info["bbox_obj"] == bbox_of(back_all) and info["bbox_visib"] == bbox_of(back_visible)
    assert ann.scene_gt_info[1]["visib_fract"] == 1.0


def test_a_box_leaving_the_image_counts_its_pixels_outside():
    models = {1: box(1, 80.0)}
    spec = frame_of((1, (150.0, 0.0, 400.0)))  # centre at x = 62 px, half-width about 8 px
    ann = process_frame(passes_of(models, spec), spec, SETTINGS, models)
    info = ann.scene_gt_info[0]
    assert info["px_count_all"] > info["px_count_visib"] == ann.masks_visib[0].sum()
    x, _, w, _ = info["bbox_obj"]
    assert x + w > W - 1  # the object's box reaches past the right border
    assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])


def test_exposure_scales_the_render_and_is_labelled():
    models = {1: box(1, 40.0)}
    spec = frame_of((1, (0.0, 0.0, 400.0)))
    passes = passes_of(models, spec, grey=0.5)
    fixed = process_frame(passes, spec, dataclasses.replace(SETTINGS, exposure=2.0), models)
    assert fixed.labels["exposure"] == 2.0
    auto = dataclasses.replace(SETTINGS, exposure=2.0, auto_exposure=True)
    assert frame_exposure(passes.rgba, auto) == pytest.approx(2.0 * 0.8 / 0.5)  # grey 0.5 brought to 0.8
    ann = process_frame(passes, spec, auto, models)
    assert ann.labels["exposure"] == pytest.approx(3.2)
    assert (passes.rgba[passes.index == 1, :3] == 0.5).all()  # the passes are left as they came
    seen = passes.index == 1
    assert ann.rgb[seen].min() == 255 and fixed.rgb[seen].max() == 255  # linear 1.6 and 1.0 clip to white
    dim = process_frame(passes, spec, dataclasses.replace(SETTINGS, exposure=0.25), models)
    assert dim.rgb[seen].max() < fixed.rgb[seen].min()


def test_written_files_hold_the_scaled_depth_and_masks_and_the_fragment_comes_last(tmp_path):
    models = {1: box(1, 60.0), 2: box(2, 30.0)}
    spec = frame_of((1, (0.0, 0.0, 500.0)), (2, (10.0, 5.0, 300.0)))
    passes = passes_of(models, spec)
    ann = process_frame(passes, spec, SETTINGS, models)
    write_frame(tmp_path, 0, ann, SETTINGS)
    assert frame_done(tmp_path, 0)
    stored = bop_io.load_json(fragment_path(tmp_path, 0))
    assert stored["scene_gt_info"] == ann.scene_gt_info and stored["labels"]["exposure"] == 1.0
    png = cv2.imread(str(bop_io.depth_path(tmp_path, 0)), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    covered = passes.index > 0
    np.testing.assert_array_equal(png[covered], np.round(passes.depth_m[covered] * 1000.0 / 0.1))
    for gt_id in (0, 1):
        np.testing.assert_array_equal(bop_io.load_mask(bop_io.mask_path(tmp_path, 0, gt_id)), ann.masks[gt_id])
        np.testing.assert_array_equal(bop_io.load_mask(bop_io.mask_visib_path(tmp_path, 0, gt_id)),
                                      ann.masks_visib[gt_id])


def test_the_frame_writer_writes_the_same_files_in_order_and_reports_each_after_its_last_file(tmp_path):
    models = {1: box(1, 60.0), 2: box(2, 30.0)}
    specs = [dataclasses.replace(frame_of((1, (0.0, 0.0, 500.0 + 40 * i)), (2, (10.0, 5.0, 300.0))), index=i, im_id=i)
             for i in range(3)]
    for i, spec in enumerate(specs):
        write_frame(tmp_path / "serial", i, process_frame(passes_of(models, spec), spec, SETTINGS, models), SETTINGS)
    done = []

    def report(index):
        assert frame_done(tmp_path / "threaded", index)
        done.append(index)

    with FrameWriter(SETTINGS, models, None, None, done=report) as writer:
        for spec in specs:
            writer.submit(tmp_path / "threaded", spec, passes_of(models, spec))
        writer.drain()
    assert done == [0, 1, 2]
    serial = sorted(p.relative_to(tmp_path / "serial") for p in (tmp_path / "serial").rglob("*") if p.is_file())
    assert serial and serial == sorted(p.relative_to(tmp_path / "threaded")
                                       for p in (tmp_path / "threaded").rglob("*") if p.is_file())
    for rel in serial:
        assert (tmp_path / "serial" / rel).read_bytes() == (tmp_path / "threaded" / rel).read_bytes(), rel


def test_a_frame_writer_error_is_raised_in_the_caller(tmp_path):
    models = {1: box(1, 60.0)}
    spec = frame_of((1, (0.0, 0.0, 500.0)))
    (tmp_path / "file").write_text("not a folder")
    with FrameWriter(SETTINGS, models, None, None, done=lambda index: None) as writer:
        writer.submit(tmp_path / "file", spec, passes_of(models, spec))
        with pytest.raises(OSError):
            writer.drain()


def test_settings_from_a_recipe_keep_object_rgba_only_over_2d_backgrounds():
    cfg = load_recipe("linemod", ["output.depth_scale=0.1", "render.exposure=1.5"])
    settings = FrameSettings.from_recipe(cfg)
    assert (settings.depth_scale, settings.exposure, settings.seed) == (0.1, 1.5, cfg.seed)
    assert settings.keep_object_rgba == bool(cfg.backgrounds.save_object_rgba)
    assert FrameSettings.from_recipe(load_recipe("junkshop")).keep_object_rgba is False
