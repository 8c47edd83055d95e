"""``render.targets_first``: region pixels come from the full-sample render, the rest from the low-sample frame,
the ground truth is the same bytes as without it, and frames stay a pure function of (recipe, seed, index)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from synthgen.generate.config import load_recipe
from synthgen.generate.regions import region_weight, target_regions
from synthgen.generate.render import hull_vertices, split_jobs
from synthgen.models import load_models, rescale_to_diameter

from .conftest import run_cli
from .test_render_runs import dataset_digest
from .test_render_scenes import SMALL_3D

pytestmark = pytest.mark.bpy

ON = ["render.targets_first=true", "render.background_samples=2", "render.samples=8"]
# The ground truth: everything but the RGB, its sidecar (auto-exposure reads the RGB), the recipe and its fingerprint.
NOT_GT = ("rgb/", "synthgen_labels", "synthgen_recipe.yaml", "synthgen_dataset.json")


def _ground_truth(digest: dict) -> dict:
    return {path: h for path, h in digest.items() if not any(part in path for part in NOT_GT)}


def test_region_pixels_come_from_the_full_sample_render_and_the_rest_from_the_low_sample_one():
    from synthgen.blender.scene import BlenderScene
    from synthgen.blender.scene_builders import scene_builder
    from synthgen.blender.targets_first import feather_px, render_targets_first

    # No denoiser and no adaptive sampling: Cycles samples a pixel the same way in a border render and a full frame.
    cfg = load_recipe("clutter", [*SMALL_3D, *ON, "render.adaptive_threshold=0", "render.samples=6"])
    models = rescale_to_diameter(load_models(cfg.objects.source), cfg.objects.diameter_mm)
    planner = split_jobs(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models})[0].planner
    scene = BlenderScene(cfg, models, threads=2, builder=scene_builder(cfg, planner.blender_setup()))
    try:
        spec = planner.plan(0)
        scene._settle_once(spec)
        spec.physics = False
        renders = {}
        for samples in (cfg.render.samples, cfg.render.background_samples):
            scene.apply(copy.deepcopy(spec))
            scene.scene.cycles.samples = samples
            renders[samples] = scene.render_once(spec)
        rgba, depth_m, index = render_targets_first(scene, spec, lambda: scene.render_once(spec))
        assert scene.scene.cycles.samples == cfg.render.samples and not scene.scene.render.use_border
    finally:
        scene.close()
    full, low = renders[cfg.render.samples], renders[cfg.render.background_samples]
    for passes in (full, low):  # the ground-truth passes do not depend on the sample count
        np.testing.assert_array_equal(passes[1], depth_m)
        np.testing.assert_array_equal(passes[2], index)
    regions = target_regions(index, cfg.render.region_margin_px)
    assert regions, "no target visible: nothing to check"
    weight = np.max([region_weight(index.shape, r, feather_px(cfg.render.region_margin_px)) for r in regions], axis=0)
    core, outside = weight == 1, weight == 0
    assert core.sum() > 500 and outside.sum() > 500
    np.testing.assert_allclose(rgba[core], full[0][core], atol=1e-5)
    np.testing.assert_array_equal(rgba[outside], low[0][outside])
    assert np.abs(full[0][outside] - low[0][outside]).mean() > 1e-3  # the two sample counts do differ there


@pytest.mark.parametrize("recipe", ["clutter", "junkshop"])
def test_ground_truth_is_unchanged_and_frames_do_not_depend_on_the_worker_count(tmp_path, recipe):
    args = [f"recipe={recipe}", *SMALL_3D, "num_images=4", "frames_per_shard=2", "seed=3"]
    if recipe == "junkshop":
        args += ["views.r_min=350", "views.r_max=600"]
    digests = {}
    for name, extra in (("on1", [*ON, "workers=1"]), ("on2", [*ON, "workers=2"]), ("off", ["render.samples=8"])):
        result = run_cli("render", f"out={tmp_path / name}", *args, *extra)
        assert result.returncode == 0, result.stderr
        digests[name] = dataset_digest(tmp_path / name)
    assert digests["on2"] == digests["on1"]
    gt_on, gt_off = _ground_truth(digests["on1"]), _ground_truth(digests["off"])
    assert any(Path(p).parent.name == "depth" for p in gt_on) and gt_on == gt_off
    rgb_on = {p: h for p, h in digests["on1"].items() if "rgb/" in p}
    assert rgb_on and all(digests["off"][p] != h for p, h in rgb_on.items())
