"""Shell camera sampler and frame plans (pure numpy), and the frame spec's JSON round trip."""

import json

import numpy as np
import pytest
from omegaconf import OmegaConf

from synthgen.generate.config import ViewsConfig, load_recipe
from synthgen.geometry import project_points
from synthgen.models import load_models
from synthgen.generate.props import Prop
from synthgen.generate.lights import LightSpec
from synthgen.generate.sampling import (FrameSpec, MaterialJitter, ObjectPlacement, PoseGroupInfo, SamplingError,
                               ViewInfo, WorldLight, frame_rng, intrinsics_matrix, plan_frame, sample_camera_pose,
                               sample_directions)

from .test_planning import planner_for, table_environment
from .test_textures import write_hdri, write_set


def test_uniform_area_directions_are_uniform_on_the_cap():
    d = sample_directions(np.random.default_rng(0), 200_000, 0, 90, mode="uniform_area")
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    # Uniform on the hemisphere <=> z uniform on [0, 1] (Archimedes): check the quartiles.
    assert np.allclose(np.quantile(d[:, 2], [0.25, 0.5, 0.75]), [0.25, 0.5, 0.75], atol=0.01)
    e = sample_directions(np.random.default_rng(0), 200_000, 0, 90, mode="uniform_elevation")
    el = np.arcsin(e[:, 2])
    assert np.allclose(np.quantile(el, [0.25, 0.5, 0.75]), np.deg2rad([22.5, 45, 67.5]), atol=0.01)


def test_direction_limits_respected():
    d = sample_directions(np.random.default_rng(1), 10_000, 20, 40, 90, 180)
    el = np.rad2deg(np.arcsin(d[:, 2]))
    az = np.rad2deg(np.arctan2(d[:, 1], d[:, 0]))
    assert el.min() >= 20 - 1e-9 and el.max() <= 40 + 1e-9
    assert az.min() >= 90 - 1e-9 and az.max() <= 180 + 1e-9


def test_camera_pose_fits_object_and_distance():
    cfg = load_recipe("linemod")
    K = intrinsics_matrix(cfg.camera)
    pts = np.random.default_rng(0).uniform(-60, 60, (500, 3))
    for i in range(50):
        R, t, info = sample_camera_pose(frame_rng(0, i), cfg.views, K, 640, 480, pts)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        cam_center = -R.T @ t
        assert 600 - 1e-6 <= np.linalg.norm(cam_center) <= 1100 + 1e-6
        assert cam_center[2] >= -1e-6  # upper hemisphere
        uv, z = project_points(pts, K, R, t)
        assert (z > 0).all()
        m = cfg.views.margin_px
        assert uv[:, 0].min() >= m - 0.5 and uv[:, 0].max() <= 640 - 0.5 - m
        assert uv[:, 1].min() >= m - 0.5 and uv[:, 1].max() <= 480 - 0.5 - m


def test_impossible_fit_raises_clear_error():
    views = OmegaConf.structured(ViewsConfig(r_min=50, r_max=60, max_tries=5))
    K = np.array([[572.0, 0, 320], [0, 572, 240], [0, 0, 1]])
    with pytest.raises(SamplingError, match="views.max_tries"):
        sample_camera_pose(np.random.default_rng(0), views, K, 640, 480, np.random.default_rng(0).uniform(-100, 100, (50, 3)))


def test_plan_is_pure_function_of_seed_and_index():
    cfg = load_recipe("linemod")
    models = {1: None, 2: None}
    hulls = {1: np.random.default_rng(1).uniform(-50, 50, (60, 3)), 2: np.random.default_rng(2).uniform(-80, 80, (60, 3))}
    a = [plan_frame(cfg, models, hulls, i).to_dict() for i in (5, 1, 3)]
    b = [plan_frame(cfg, models, hulls, i).to_dict() for i in (5, 1, 3)]
    assert a == b
    assert plan_frame(cfg, models, hulls, 1).to_dict() != plan_frame(cfg, models, hulls, 2).to_dict()
    other_seed = load_recipe("linemod", ["seed=1"])
    assert plan_frame(other_seed, models, hulls, 1).to_dict() != a[1]
    spec = plan_frame(cfg, models, hulls, 1234)
    assert spec.shard == 1 and spec.im_id == 234


def test_pose_groups_perturb_only_the_object_within_bounds():
    cfg = load_recipe("linemod", ["pose_groups.size=3", "pose_groups.max_rotation_deg=3",
                                  "pose_groups.max_translation_mm=30"])
    models = {1: None}
    hulls = {1: np.random.default_rng(1).uniform(-50, 50, (60, 3))}
    K = intrinsics_matrix(cfg.camera)
    for group in range(20):
        specs = [plan_frame(cfg, models, hulls, 3 * group + m) for m in range(3)]
        base = specs[0]
        assert base.pose_group == PoseGroupInfo(id=group, member=0, size=3, rotation_deg=0.0,
                                                translation_mm=[0.0, 0.0, 0.0])
        assert np.allclose(base.objects[0].R_m2w, np.eye(3)) and np.allclose(base.objects[0].t_m2w, 0)
        for m, spec in enumerate(specs[1:], start=1):
            assert spec.pose_group.id == group and spec.pose_group.member == m
            for key in ("R_w2c", "t_w2c", "lights", "ambient", "background_rgb", "render_seed", "background_index"):
                assert getattr(spec, key) == getattr(base, key), key
            R = np.asarray(spec.objects[0].R_m2w)
            angle = np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            assert angle <= 3 + 1e-9 and np.isclose(angle, spec.pose_group.rotation_deg)
            assert np.linalg.norm(spec.objects[0].t_m2w) <= 30 + 1e-9
            uv, z = project_points(hulls[1], K, *(
                np.asarray(spec.R_w2c) @ R, np.asarray(spec.R_w2c) @ np.asarray(spec.objects[0].t_m2w) + spec.t_w2c))
            assert (z > 0).all() and uv.min() >= 0
        assert specs[1].objects[0].R_m2w != specs[2].objects[0].R_m2w


def test_group_size_one_changes_nothing():
    cfg = load_recipe("linemod")
    hulls = {1: np.random.default_rng(1).uniform(-50, 50, (60, 3))}
    spec = plan_frame(cfg, {1: None}, hulls, 4)
    assert spec.pose_group is None and spec.background_index == 4


def test_frame_specs_survive_their_json_round_trip_as_dataclasses(tmp_path):
    """What the worker gets (``FrameSpec.from_dict`` of the JSON message) equals the plan, every nested field
    rebuilt as its dataclass; unset pose group and world stay None and travel as ``{}``."""
    write_set(tmp_path / "textures" / "Checker01_1K-PNG", "Checker01_1K")
    hdris = write_hdri(tmp_path / "hdris" / "blue.hdr").parent
    dress = [f"materials.textures_dir={tmp_path / 'textures'}", f"lights.hdri_dir={hdris}"]
    occluders = ["occluders.count_min=1", "occluders.count_max=1", "occluders.visib_min=0.3", "occluders.visib_max=0.8"]
    models = load_models("builtin")
    env, _ = table_environment()
    planners = {
        "interior": planner_for(models, "junkshop", "pose_groups.size=2", "views.r_min=500", "views.r_max=900",
                                *occluders, *dress, environment=env),
        "floating": planner_for(models, "linemod", "pose_groups.size=2", "distractors.count_min=1",
                                "distractors.count_max=2", *occluders, *dress),
        "plain": planner_for(models, "clutter"),
    }
    for name, planner in planners.items():
        for index in (0, 1):
            spec = planner.plan(index)
            message = json.loads(json.dumps(spec.to_dict()))
            back = FrameSpec.from_dict(message)
            assert back == spec and back.to_dict() == message, (name, index)
            assert all(isinstance(o, ObjectPlacement) and isinstance(o.material, MaterialJitter) for o in back.objects)
            assert all(isinstance(light, LightSpec) for light in back.lights)
            assert back.props and all(isinstance(p, Prop) for p in back.props)
            assert isinstance(back.view_info, ViewInfo)
            if name == "plain":
                assert back.pose_group is None and back.world is None
                assert message["pose_group"] == message["world"] == {}
            else:
                assert isinstance(back.pose_group, PoseGroupInfo) and back.pose_group.member == index
                assert isinstance(back.world, WorldLight) and back.world.hdri == "blue.hdr"
                assert back.view_info.planned_visib_fract is not None
                assert all(p.texture for p in back.props if p.shape != "model")
            assert set(message["view_info"]) == {k for k, v in vars(spec.view_info).items() if v is not None}
