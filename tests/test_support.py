"""Tabletop targets stay on the table top: drop area inside the top, re-drops of arrangements whose targets left
it (drawn from the arrangement's own stream), the rule in the sidecar. Planning and the re-drop loop without
Blender; real physics (one CAD model, several views per arrangement, two seeds) with it."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from synthgen.blender_scenes.tabletop import TOP_SIZE_MM, drop_poses, settle_on_support, support_rule, \
    targets_off_support
from synthgen.dataset.sidecar import read_sidecar, support
from synthgen.generate.config import RecipeError, load_recipe
from synthgen.generate.sampling import FrameSpec
from synthgen.models import load_models

from .test_planning import planner_for

FALL_X_MM = 120.0  # the fake physics below: a body that starts beyond this x falls to the floor


@pytest.fixture(scope="module")
def models():
    return load_models("builtin")


def fake_drop(spec: FrameSpec) -> None:
    """A stand-in for Blender's drop that, like it, is a pure function of the start: a body that starts beyond
    ``FALL_X_MM`` ends on the floor, any other rests on the table where it started."""
    for placement in spec.objects:
        x, y, _ = placement.t_m2w
        placement.t_m2w = [x, y, -700.0 if x > FALL_X_MM else 60.0]
    for prop in spec.props:
        if prop.role != "scene":
            prop.t = [prop.t[0], prop.t[1], 60.0]


def first_drop_loses_a_target(planner, models_by_id) -> FrameSpec:
    for i in range(40):
        spec = planner.plan(i)
        dropped = copy.deepcopy(spec)
        fake_drop(dropped)
        if any(targets_off_support(dropped, models_by_id)):
            return spec
    raise AssertionError("no planned frame starts a target beyond FALL_X_MM")


def test_drop_area_lies_inside_the_table_top_with_a_margin(models):
    cfg = load_recipe("clutter", ["scene.drop_radius_mm=3000"])  # far wider than the table: clipped to it
    rule = support_rule(cfg, 0)
    assert rule.top == [-TOP_SIZE_MM[0] / 2, -TOP_SIZE_MM[1] / 2, TOP_SIZE_MM[0] / 2, TOP_SIZE_MM[1] / 2]
    rng = np.random.default_rng(3)
    radii = rng.uniform(20.0, 120.0, 12).tolist()
    poses = drop_poses(rng, radii, rule)
    assert sorted(k for k, _, _ in poses) == list(range(12))
    lowest_free = rule.z_mm
    for k, R, t in poses:
        inside = min(rule.top[2] - abs(t[0]), rule.top[3] - abs(t[1]))
        assert inside >= rule.margin_mm + radii[k] - 1e-9
        assert t[2] - radii[k] >= lowest_free + 10.0 - 1e-9  # stacked: each body starts above the one below
        lowest_free = t[2] + radii[k]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    default = support_rule(load_recipe("clutter"), 0)
    assert all(np.hypot(*t[:2]) <= default.drop_radius_mm for _, _, t in drop_poses(rng, radii, default))


def test_planned_tabletop_frames_carry_the_support_rule_of_their_arrangement(models):
    planner = planner_for(models, "clutter", "scene.views_per_scene=2", "frames_per_shard=2")
    specs = [planner.plan(i) for i in range(4)]
    assert all(s.physics and s.support is not None for s in specs)
    assert specs[0].support == specs[1].support and specs[2].support == specs[3].support  # one per arrangement
    assert specs[0].support.seed != specs[2].support.seed
    again = planner_for(models, "clutter", "scene.views_per_scene=2", "frames_per_shard=2").plan(3)
    assert again.support == specs[3].support and again.support.max_drops == 8
    assert FrameSpec.from_dict(json.loads(json.dumps(specs[0].to_dict()))).support == specs[0].support
    assert planner_for(models, "linemod").plan(0).support is None


def test_targets_that_leave_the_table_are_redropped_until_they_stay(models):
    models_by_id = {m.obj_id: m for m in models}
    spec = first_drop_loses_a_target(planner_for(models, "clutter"), models_by_id)
    settled = copy.deepcopy(spec)
    settle_on_support(settled, fake_drop, models_by_id)
    assert settled.support.drops > 1 and settled.support.off_support == 0
    assert not any(targets_off_support(settled, models_by_id))
    assert all(p.t_m2w[0] <= FALL_X_MM for p in settled.objects)
    assert [p.obj_id for p in settled.objects] == [p.obj_id for p in spec.objects]  # the same bodies, re-dropped
    assert len(settled.props) == len(spec.props)
    # A pure function of the frame: the same spec settles the same way, whatever was settled before.
    other = copy.deepcopy(spec)
    settle_on_support(other, fake_drop, models_by_id)
    assert other.to_dict() == settled.to_dict()


def test_one_drop_only_keeps_the_planned_drop_and_counts_what_left(models):
    models_by_id = {m.obj_id: m for m in models}
    spec = first_drop_loses_a_target(planner_for(models, "clutter", "scene.max_drops=1"), models_by_id)
    planned = copy.deepcopy(spec)
    fake_drop(planned)
    settle_on_support(spec, fake_drop, models_by_id)
    assert spec.support.drops == 1 and spec.support.off_support == sum(targets_off_support(planned, models_by_id)) > 0
    assert [p.t_m2w for p in spec.objects] == [p.t_m2w for p in planned.objects]


def test_when_every_drop_loses_a_target_the_first_fewest_is_kept(models):
    models_by_id = {m.obj_id: m for m in models}
    spec = planner_for(models, "clutter", "scene.max_drops=3").plan(0)
    seen = []

    def always_loses_the_first(trial):
        fake_drop(trial)
        trial.objects[0].t_m2w = [0.0, 0.0, -700.0]
        seen.append(copy.deepcopy(trial))

    settle_on_support(spec, always_loses_the_first, models_by_id)
    counts = [sum(targets_off_support(s, models_by_id)) for s in seen]
    assert len(seen) == 3 and spec.support.drops == 3 and spec.support.off_support == min(counts) >= 1
    assert spec.objects == seen[counts.index(min(counts))].objects


def test_junkshop_targets_rest_on_a_support_under_their_centre(models):
    """Junk-shop targets stand on ray-cast supports (no physics): under each target's bounding-box centre, the
    interior's surface is at the target's lowest point, for upright and stable resting poses."""
    import trimesh

    from synthgen.blender_scenes import JUNKSHOP, frame_planner
    from synthgen.generate.render import hull_vertices

    by_id = {m.obj_id: m for m in models}
    hulls = {m.obj_id: hull_vertices(m.vertices) for m in models}
    cfg = load_recipe("junkshop", ["scene.layouts=1", "scene.targets_max=4", "views.r_min=350", "views.r_max=600"])
    envs = JUNKSHOP.environment(cfg, by_id)
    mesh = trimesh.Trimesh(envs[0].vertices, envs[0].faces, process=False)
    count = 0
    for pose in ("upright", "stable"):
        planner = frame_planner(load_recipe("junkshop", ["scene.layouts=1", "scene.targets_max=4", "views.r_min=350",
                                                         "views.r_max=600", f"scene.resting_pose={pose}"]),
                                models, hulls, envs)
        for index in range(6):
            for p in planner.plan(index).objects:
                V = by_id[p.obj_id].vertices @ np.asarray(p.R_m2w).T + p.t_m2w
                c, bottom = 0.5 * (V.min(0) + V.max(0)), V[:, 2].min()
                hits, _, _ = mesh.ray.intersects_location([[c[0], c[1], bottom + 5.0]], [[0.0, 0.0, -1.0]],
                                                          multiple_hits=True)
                assert len(hits) and abs(bottom - hits[:, 2].max()) < 1.0, (pose, index, p.obj_id)
                count += 1
    assert count >= 12


def test_max_drops_below_one_is_one_line_naming_the_key():
    with pytest.raises(RecipeError, match=r"scene\.max_drops") as err:
        load_recipe("clutter", ["scene.max_drops=0"])
    assert "\n" not in str(err.value)


def test_sidecar_support_accessor():
    entry = {"support": {"top": [-700.0, -450.0, 700.0, 450.0], "z_mm": 0.0, "margin_mm": 50.0,
                         "drop_radius_mm": 220.0, "max_drops": 8, "seed": 5, "drops": 2, "off_support": 0}}
    assert support(entry)["drops"] == 2
    assert support({"view": {}}) is None and support(None) is None and support({"support": {"drops": "2"}}) is None


# -- real physics ------------------------------------------------------------------------------------------
# One CAD model (the duck) in two views per arrangement. On seeds 0 and 4, with the rigid-body settings used
# before and no re-drops, first drops lost targets to the floor (seed 0: both arrangements, seed 4: the second).
ONE_MODEL_VIEWS = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
                   "camera.cy=60.3", "render.samples=4", "render.denoise=false", "progress=false",
                   "labels.enabled=false", "objects.obj_ids=[1]", "scene.views_per_scene=2", "frames_per_shard=2",
                   "num_images=4", "scene.physics_frames=40"]


def on_table_top(centres: np.ndarray) -> bool:
    """Whether every world centre (mm) lies above the table top and inside its rectangle (independent of the rule)."""
    return bool(np.all(centres[:, 2] > 0.0) and np.all(np.abs(centres[:, 0]) <= TOP_SIZE_MM[0] / 2)
                and np.all(np.abs(centres[:, 1]) <= TOP_SIZE_MM[1] / 2))


def box_centre(model) -> np.ndarray:
    V = np.asarray(model.vertices, float)
    return 0.5 * (V.min(0) + V.max(0))


def written_centres(out, models_by_id) -> list[tuple]:
    """``(shard folder, im_id, world centre of every target's posed bounding box, mm)`` from the written GT."""
    rows = []
    for shard in sorted((out / "train_pbr").iterdir()):
        gts = json.loads((shard / "scene_gt.json").read_text())
        cams = json.loads((shard / "scene_camera.json").read_text())
        for im, entries in gts.items():
            R_w2c, t_w2c = np.asarray(cams[im]["cam_R_w2c"]).reshape(3, 3), np.asarray(cams[im]["cam_t_w2c"])
            centres = [R_w2c.T @ (np.asarray(g["cam_R_m2c"]).reshape(3, 3) @ box_centre(models_by_id[g["obj_id"]])
                                  + g["cam_t_m2c"] - t_w2c) for g in entries]
            rows.append((shard, int(im), np.asarray(centres)))
    return rows


@pytest.mark.bpy
def test_one_cad_model_targets_stay_on_the_table_whatever_the_worker_count(tmp_path):
    from synthgen.dataset.geometry_check import check_geometry

    from .conftest import run_cli
    from .test_render_runs import dataset_digest

    digests = []
    for workers in (1, 2):
        out = tmp_path / f"workers{workers}"
        result = run_cli("render", "recipe=clutter", f"out={out}", *ONE_MODEL_VIEWS, "seed=0", f"workers={workers}")
        assert result.returncode == 0, result.stderr
        digests.append(dataset_digest(out))
    models_by_id = {m.obj_id: m for m in load_models(out / "models")}
    for shard, im, centres in written_centres(out, models_by_id):
        assert on_table_top(centres), (shard.name, im, centres)
        rule = support(read_sidecar(shard)[im])  # the rule and its drops, written and read back
        assert rule["off_support"] == 0 and 1 <= rule["drops"] <= rule["max_drops"] == 8
    assert digests[0] == digests[1]  # re-drops are the same whichever worker settles an arrangement
    assert check_geometry(out).failures(150) == []


@pytest.mark.bpy
def test_settled_arrangements_keep_their_targets_on_the_table(models):
    from synthgen.blender.scene import BlenderScene
    from synthgen.blender.scene_builders import scene_builder

    duck = [m for m in models if m.obj_id == 1]
    planner = planner_for(duck, "clutter", "scene.views_per_scene=2", "frames_per_shard=2", "scene.physics_frames=40",
                          "seed=4")
    scene = BlenderScene(planner.cfg, duck, threads=2, builder=scene_builder(planner.cfg, planner.blender_setup()))
    try:
        for index in (0, 2):  # the first view of each arrangement: its views share the settled poses
            spec = planner.plan(index)
            scene.simulate(spec)
            centres = np.asarray([np.asarray(p.R_m2w) @ box_centre(duck[0]) + p.t_m2w for p in spec.objects])
            assert on_table_top(centres) and spec.support.off_support == 0, (index, centres)
            assert 1 <= spec.support.drops <= spec.support.max_drops
    finally:
        scene.close()
