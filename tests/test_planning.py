"""Frame planning without Blender: quadrants, splits, occluder visibility control, distractors, supports,
pose groups in 3D scenes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from synthgen.generate.config import RecipeError, load_recipe, split_recipe
from synthgen.geometry import as_rotation
from synthgen.models import load_models, rescale_to_diameter
from synthgen.blender_scenes import frame_planner
from synthgen.blender_scenes.interior import SECONDARY_MIN_VISIB
from synthgen.generate.planning import (CHECK_SCALE, Environment, _scaled_K, find_supports, quadrant_counts, quadrant_schedule,
                               visib_fractions)
from synthgen.generate.props import Prop, SceneLayout, prop_mesh, props_mesh
from synthgen.generate.render import hull_vertices
from synthgen.generate.sampling import SamplingError

SMALL = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
         "camera.cy=60.3", "views.r_min=330", "views.r_max=450", "views.margin_px=2"]


@pytest.fixture(scope="module")
def models():
    return load_models("builtin")


def planner_for(models, recipe="linemod", *overrides, environment=None):
    cfg = load_recipe(recipe, [*SMALL, *overrides])
    return frame_planner(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models}, environment)


def test_quadrant_counts_are_exact_and_follow_the_thesis_split():
    assert quadrant_counts([3, 3, 3, 1], 600) == [180, 180, 180, 60]  # 540 from three, 60 from the fourth
    assert quadrant_counts([1, 1, 1, 1], 300) == [75, 75, 75, 75]
    for n in (1, 7, 10, 33):
        assert sum(quadrant_counts([3, 1, 0, 2], n)) == n
    schedule = quadrant_schedule(5, [3, 3, 3, 1], 600)
    assert np.bincount(schedule, minlength=4).tolist() == [180, 180, 180, 60]
    assert not np.array_equal(schedule[:50], np.sort(schedule[:50]))  # shuffled, not blocks


def test_planned_views_lie_in_their_quadrant(models):
    planner = planner_for(models, "linemod", "num_images=20", "views.quadrant_weights=[1,1,1,1]")
    for i in range(20):
        spec = planner.plan(i)
        cam = -np.asarray(spec.R_w2c).T @ np.asarray(spec.t_w2c)
        q = spec.view_info.quadrant
        sx, sy = [(1, 1), (-1, 1), (-1, -1), (1, -1)][q]
        assert cam[0] * sx >= -1e-6 and cam[1] * sy >= -1e-6, (q, cam)


def test_split_recipes_have_own_seed_size_and_overrides():
    cfg = load_recipe("cars", ["splits.val.num_images=8"])
    train, val, test = (split_recipe(cfg, n) for n in ("train_pbr", "val", "test"))
    assert val.num_images == 8 and val.output.split == "val"
    assert len({train.seed, val.seed, test.seed}) == 3
    assert test.occluders.count_max == 0 and train.occluders.count_max >= 1
    assert list(train.views.quadrant_weights) == [3, 3, 3, 1]
    assert split_recipe(load_recipe("cars", ["seed=1"]), "val").seed != val.seed


@pytest.mark.parametrize("override, words", [
    ("splits.vall.num_images=3", "unknown split key 'splits.vall.num_images'"),
    ("splits.val.num_imgs=3", "did you mean 'splits.val.num_images'"),
    ("splits.val.quadrant_weights=[1,1]", "splits.val.quadrant_weights"),
    ("splits.val.overrides=[camera.width=10]", "cannot be overridden per split"),
    ("splits.val.overrides=[views.rmin=10]", "unknown key 'views.rmin'"),
])
def test_bad_split_settings_are_one_line_errors_naming_the_key(override, words):
    with pytest.raises(RecipeError) as err:
        load_recipe("cars", [override])
    assert words in str(err.value) and "\n" not in str(err.value)


def test_scene_settings_are_checked():
    for override, key in (("scene.kind=kitchen", "scene.kind"), ("scene.targets_max=3", "scene.targets_max"),
                          ("occluders.visib_min=0.9", "occluders.visib_min"),
                          ("lights.types=[laser]", "lights.types"), ("scene.blend=/nope.blend", "scene.blend")):
        extra = ["occluders.visib_max=0.5"] if "visib_min" in override else []
        with pytest.raises(RecipeError, match=key.replace(".", r"\.")):
            load_recipe("linemod", [override, *extra])
    with pytest.raises(RecipeError, match="pose_groups.size"):
        load_recipe("clutter", ["pose_groups.size=3"])


def test_visib_fractions_match_geometry():
    """A box hiding exactly the left half of a square plate seen head-on: visib_fract 0.5."""
    K = np.array([[200.0, 0, 99.5], [0, 200.0, 99.5], [0, 0, 1]])
    R, t = np.eye(3), np.zeros(3)
    plate = prop_mesh(Prop("box", scale=[100, 100, 1], t=[0, 0, 1000]))
    cover = prop_mesh(Prop("box", scale=[50, 200, 1], t=[-25, 0, 900]))
    far_cover = prop_mesh(Prop("box", scale=[50, 200, 1], t=[-25, 0, 1010]))  # behind: hides nothing
    geom = lambda m: (np.asarray(m.vertices), np.asarray(m.faces))
    v = visib_fractions(K, 200, 200, R, t, [geom(plate)], [geom(cover)], 15.0)[0]
    assert abs(v - 0.5) < 0.03
    assert visib_fractions(K, 200, 200, R, t, [geom(plate)], [geom(far_cover)], 15.0)[0] == 1.0


def test_occluders_keep_visib_fract_in_range_and_are_deterministic(models):
    planner = planner_for(models, "linemod", "occluders.count_min=1", "occluders.count_max=2",
                          "occluders.visib_min=0.4", "occluders.visib_max=0.7", "distractors.count_max=2")
    for i in range(4):
        spec = planner.plan(i)
        assert 0.4 <= spec.view_info.planned_visib_fract[0] <= 0.7
        assert any(p.role == "occluder" for p in spec.props)
        assert spec.to_dict() == planner.plan(i).to_dict()
    impossible = planner_for(models, "linemod", "occluders.count_min=1", "occluders.count_max=1",
                             "occluders.size_min=0.05", "occluders.size_max=0.06", "occluders.visib_max=0.2",
                             "occluders.max_tries=5")
    with pytest.raises(SamplingError, match="occluders.max_tries"):
        impossible.plan(0)


def test_distractors_never_touch_the_target(models):
    planner = planner_for(models, "linemod", "distractors.count_min=4", "distractors.count_max=4")
    for i in range(5):
        spec = planner.plan(i)
        target = models[[m.obj_id for m in models].index(spec.objects[0].obj_id)]
        radius = float(np.linalg.norm(target.vertices, axis=1).max())
        assert len(spec.props) == 4
        for p in spec.props:
            assert p.obj_id != spec.objects[0].obj_id
            nearest = np.linalg.norm(np.asarray(prop_mesh(p, {m.obj_id: m for m in models}).vertices), axis=1).min()
            assert nearest >= radius - 1e-6  # outside the target's bounding sphere: no contact


def table_environment():
    """A 1 m x 0.6 m table top at z = 700 mm with a box standing on one end."""
    table = Prop("box", scale=[1000, 600, 40], t=[0, 0, 680], role="scene")
    floor = Prop("box", scale=[4000, 4000, 20], t=[0, 0, -10], role="scene")
    block = Prop("box", scale=[200, 600, 300], t=[400, 0, 850], role="scene")
    mesh = trimesh.util.concatenate([prop_mesh(p) for p in (table, floor, block)])
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    pts, radius, clearance = find_supports(V, F, np.random.default_rng(0), n=3000)
    layout = SceneLayout(props=[table, floor, block], room_min=[-2000, -2000, 0], room_max=[2000, 2000, 2500])
    return Environment(layout, V, F, pts, radius, clearance), (pts, radius, clearance)


def test_ray_cast_supports_are_flat_tops_with_free_space():
    _, (pts, radius, clearance) = table_environment()
    on_table = np.abs(pts[:, 2] - 700) < 1e-6
    on_block = np.abs(pts[:, 2] - 1000) < 1e-6
    on_floor = np.abs(pts[:, 2]) < 1e-6
    assert (on_table | on_block | on_floor).all()
    assert on_table.any() and on_floor.any()
    # Table points near its free edge or next to the block have a smaller flat radius than central ones.
    t = pts[on_table]
    assert radius[on_table][np.abs(t[:, 0]) < 100].max() >= 160 - 1e-9
    assert (radius[on_table][t[:, 0] > 250] <= 80 + 1e-9).all()  # < 50 mm from the block's face
    # Under the table top the floor has ~660 mm free height; elsewhere it is open.
    under = on_floor & (np.abs(pts[:, 0]) < 450) & (np.abs(pts[:, 1]) < 250)
    assert np.all(np.abs(clearance[under] - 660) < 2.0)


def test_supports_from_the_first_hits_equal_those_from_every_hit(monkeypatch):
    """The support rays stop after planning.TIE_HITS hits: a table with a block on it and a junk shop interior
    give the supports of following every ray through the whole scene."""
    from synthgen.blender_scenes.junkshop import junkshop_layout
    from synthgen.generate import planning

    table = table_environment()[0]
    shop = props_mesh(junkshop_layout(2).props)
    for V, F in ((table.vertices, table.faces), (np.asarray(shop.vertices), np.asarray(shop.faces))):
        bounded = find_supports(V, F, np.random.default_rng(3), n=4000)
        monkeypatch.setattr(planning, "TIE_HITS", 1000)
        every = find_supports(V, F, np.random.default_rng(3), n=4000)
        monkeypatch.undo()
        assert len(bounded[0]) > 100
        for a, b in zip(bounded, every):
            np.testing.assert_array_equal(a, b)


def test_interior_targets_rest_on_supports_and_pose_groups_stay_within_bounds(models):
    env, _ = table_environment()
    planner = planner_for(models, "junkshop", "scene.targets_max=2", "pose_groups.size=3", "views.r_min=500",
                          "views.r_max=900", environment=env)
    by_id = {m.obj_id: m for m in models}
    for group in range(2):
        specs = [planner.plan(3 * group + m) for m in range(3)]
        first = specs[0].objects[0]
        V = np.asarray(by_id[first.obj_id].vertices) @ np.asarray(first.R_m2w).T + first.t_m2w
        assert min(abs(V[:, 2].min() - z) for z in (0.0, 700.0, 1000.0)) < 1e-6  # resting on a support
        assert specs[1].R_w2c == specs[0].R_w2c and specs[1].lights == specs[0].lights
        for member in specs[1:]:
            o = member.objects[0]
            dR = as_rotation(o.R_m2w) @ as_rotation(first.R_m2w).T
            angle = np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            assert angle <= 3.0 + 1e-6
            c0 = 0.5 * (V.min(0) + V.max(0))
            V1 = np.asarray(by_id[o.obj_id].vertices) @ np.asarray(o.R_m2w).T + o.t_m2w
            assert np.linalg.norm(0.5 * (V1.min(0) + V1.max(0)) - c0) <= 30.0 + 1.0
            assert member.pose_group.member in (1, 2)


def test_rescale_to_diameter(models):
    big = rescale_to_diameter(models[:2], 4500.0)
    for m, b in zip(models[:2], big):
        assert abs(b.diameter - 4500.0) < 1e-6
        np.testing.assert_allclose(b.vertices, m.vertices * 4500.0 / m.diameter)


def test_interior_occluders_keep_visib_fract_in_range(models):
    env, _ = table_environment()
    planner = planner_for(models, "junkshop", "occluders.count_min=1", "occluders.count_max=1",
                          "occluders.visib_min=0.3", "occluders.visib_max=0.7", "views.r_min=500",
                          "views.r_max=900", environment=env)
    for i in range(3):
        spec = planner.plan(i)
        assert 0.3 <= spec.view_info.planned_visib_fract[0] <= 0.7
        assert [p.role for p in spec.props] == ["occluder"]


def test_pose_group_members_share_their_occluders(models):
    planner = planner_for(models, "linemod", "pose_groups.size=3", "occluders.count_min=1", "occluders.count_max=2",
                          "occluders.visib_min=0.3", "occluders.visib_max=0.8", "distractors.count_max=2")
    specs = [planner.plan(i) for i in range(3)]
    assert specs[1].props == specs[0].props == specs[2].props
    assert specs[1].objects[0].R_m2w != specs[0].objects[0].R_m2w


def test_a_recipe_wide_photo_folder_serves_the_photo_split_only(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    cfg = load_recipe("curriculum", [f"backgrounds.dir={photos}"])
    assert split_recipe(cfg, "train_photos").backgrounds.dir == str(photos)
    assert split_recipe(cfg, "train_uniform").backgrounds.dir == ""
    with pytest.raises(RecipeError, match="backgrounds.dir"):
        load_recipe("linemod", [f"backgrounds.dir={photos}"])  # no splits: uniform + a folder is a mistake


def test_stable_resting_poses_lie_flat_on_the_support(models):
    env, _ = table_environment()
    planner = planner_for(models, "junkshop", "scene.resting_pose=stable", "views.r_min=500", "views.r_max=900",
                          environment=env)
    by_id = {m.obj_id: m for m in models}
    tilted = 0
    for i in range(12):
        spec = planner.plan(i)
        o = spec.objects[0]
        R = np.asarray(o.R_m2w)
        V = by_id[o.obj_id].vertices @ R.T + o.t_m2w
        assert min(abs(V[:, 2].min() - z) for z in (0.0, 700.0, 1000.0)) < 1e-6
        # Resting, not balanced on a corner: several vertices touch the support.
        contact = V[V[:, 2] < V[:, 2].min() + 1.0]
        assert len(contact) >= 3
        tilted += abs(R[2, 2]) < 0.9  # the model's z axis is not vertical
    assert tilted >= 1  # some objects lie on their side


def test_hidden_secondary_targets_are_left_out(models):
    env, _ = table_environment()
    planner = planner_for(models, "junkshop", "scene.targets_min=3", "scene.targets_max=3", "views.r_min=500",
                          "views.r_max=900", environment=env)
    for i in range(6):
        spec = planner.plan(i)
        targets = planner._target_geometry(spec.objects)
        visib = visib_fractions(_scaled_K(planner.K, CHECK_SCALE), planner.W // CHECK_SCALE, planner.H // CHECK_SCALE,
                                spec.R_w2c, spec.t_w2c, targets, [(env.vertices, env.faces)], 15.0)
        assert all(v >= SECONDARY_MIN_VISIB - 1e-9 for v in visib[1:]), visib


def test_pose_groups_cycle_through_the_interiors(models):
    env_a, _ = table_environment()
    env_b, (pts, radius, clearance) = table_environment()
    floor = np.abs(pts[:, 2]) < 1e-6  # the second interior offers only its floor as support
    env_b.support_points, env_b.free_radius, env_b.clearance = pts[floor], radius[floor], clearance[floor]
    planner = planner_for(models, "junkshop", "pose_groups.size=2", "views.r_min=500", "views.r_max=900",
                          environment=[env_a, env_b])
    specs = [planner.plan(i) for i in range(8)]
    assert [s.layout for s in specs] == [0, 0, 1, 1, 0, 0, 1, 1]
    for s in specs:
        if s.layout == 1:  # planned in the second interior: on its (floor-only) supports
            o = s.objects[0]
            V = {m.obj_id: m for m in models}[o.obj_id].vertices @ np.asarray(o.R_m2w).T + o.t_m2w
            assert abs(V[:, 2].min()) < 1e-6


def test_one_model_fills_a_table_with_several_instances(models):
    one = [m for m in models if m.obj_id == 3]
    planner = planner_for(one, "clutter")
    counts = [len(planner.plan(i).objects) for i in range(6)]
    assert min(counts) >= 3 and all({p.obj_id for p in planner.plan(i).objects} == {3} for i in range(6))
    capped = planner_for(models, "clutter", "scene.instances_per_object=2", "scene.targets_min=12",
                         "scene.targets_max=12")
    ids = [p.obj_id for p in capped.plan(0).objects]
    assert len(ids) == 12 and max(ids.count(i) for i in set(ids)) == 2


def test_more_targets_than_instances_is_one_line_error_naming_the_key(models):
    one = [m for m in models if m.obj_id == 3]
    with pytest.raises(SamplingError, match="scene.instances_per_object") as err:
        planner_for(one, "clutter", "scene.instances_per_object=1")
    assert "\n" not in str(err.value)


def test_views_of_one_arrangement_share_everything_but_the_camera(models):
    planner = planner_for(models, "clutter", "scene.views_per_scene=3", "frames_per_shard=3")
    specs = [planner.plan(i) for i in range(4)]
    for spec in specs[1:3]:
        assert spec.objects == specs[0].objects and spec.props == specs[0].props and spec.lights == specs[0].lights
        assert spec.R_w2c != specs[0].R_w2c and spec.render_seed != specs[0].render_seed
    assert [s.view_info.view for s in specs] == [0, 1, 2, 0]
    assert [s.view_info.arrangement for s in specs] == [0, 0, 0, 1]
    assert specs[3].objects != specs[0].objects


@pytest.mark.parametrize("overrides, key", [
    (["scene.views_per_scene=3"], "frames_per_shard"),
    (["scene.views_per_scene=0"], "scene.views_per_scene"),
    (["scene.views_per_scene=2", "frames_per_shard=2", "pose_groups.size=2"], "scene.views_per_scene"),
])
def test_bad_views_per_scene_is_one_line_error_naming_the_key(overrides, key):
    with pytest.raises(RecipeError, match=key.replace(".", r"\.")):
        load_recipe("junkshop", overrides)
