"""The scene-kind registry: every kind is reached through it, a new kind needs only its module and entry,
and the junk shop's layouts reach the workers as the parent built them."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from synthgen.blender_scenes import SCENE_KINDS, frame_planner, implied_kind, scene_kind
from synthgen.blender_scenes.interior import ProceduralInteriorPlanner
from synthgen.blender_scenes.junkshop import junkshop_layout
from synthgen.blender_scenes.kind import SceneKind
from synthgen.generate.config import RecipeError, load_recipe
from synthgen.models import load_models
from synthgen.generate.planning import make_environment
from synthgen.generate.props import Prop, SceneLayout
from synthgen.generate.render import hull_vertices, split_jobs

SMALL = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
         "camera.cy=60.3", "views.r_min=500", "views.r_max=900", "views.margin_px=2"]


def floor_layout() -> SceneLayout:
    """A bare 4 m x 4 m room: a floor and a ceiling."""
    floor = Prop("box", scale=[4000, 4000, 20], t=[0, 0, -10], role="scene")
    ceiling = Prop("box", scale=[4000, 4000, 20], t=[0, 0, 2510], role="scene")
    return SceneLayout(props=[floor, ceiling], room_min=[-1900, -1900, 0], room_max=[1900, 1900, 2400])


class Floor(SceneKind):
    """A kind written as the registry's docstring says: one module's worth, nothing else touched."""

    name, planner, builder = "floor", ProceduralInteriorPlanner, "layouts"

    def environment(self, cfg, models_by_id):
        return [make_environment(floor_layout(), cfg.scene.layout_seed, cfg.scene.support_min_normal_z)]


def test_every_shipped_kind_is_registered_under_its_name():
    assert list(SCENE_KINDS) == ["none", "tabletop", "junkshop", "blend"]
    assert all(scene_kind(name).name == name for name in SCENE_KINDS)
    with pytest.raises(RecipeError, match="'kitchen' is not one of none, tabletop, junkshop, blend"):
        scene_kind("kitchen")


def test_a_blend_file_replaces_only_the_kinds_it_can_stand_in_for():
    scene = lambda kind: type("Scene", (), {"kind": kind, "blend": "shop.blend"})
    assert [implied_kind(scene(k)) for k in SCENE_KINDS] == ["blend", "tabletop", "blend", "blend"]
    assert implied_kind(type("Scene", (), {"kind": "none", "blend": ""})) == "none"


def test_a_new_kind_validates_plans_and_sets_up_blender_from_its_registry_entry(monkeypatch):
    monkeypatch.setitem(SCENE_KINDS, "floor", Floor())
    cfg = load_recipe("junkshop", [*SMALL, "scene.kind=floor", "num_images=2", "scene.targets_max=1"])
    models = load_models("builtin")
    job = split_jobs(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models})[0]
    spec = job.planner.plan(1)
    by_id = {m.obj_id: m for m in models}
    for placement in spec.objects:  # standing on the floor, the only support
        V = by_id[placement.obj_id].vertices @ np.asarray(placement.R_m2w).T + placement.t_m2w
        assert abs(V[:, 2].min()) < 1e-6
    assert job.planner.blender_setup() == {"layouts": [floor_layout().to_dict()]}


def test_junkshop_layouts_reach_the_worker_as_the_parent_built_them():
    cfg = load_recipe("junkshop", [*SMALL, "num_images=2", "scene.layouts=2", "scene.layout_seed=5"])
    models = load_models("builtin")
    planner = frame_planner(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models},
                            scene_kind("junkshop").environment(cfg, {m.obj_id: m for m in models}))
    sent = json.loads(json.dumps(planner.blender_setup()))  # as the setup message travels
    assert [SceneLayout.from_dict(d) for d in sent["layouts"]] == [junkshop_layout(5), junkshop_layout(6)]


def test_every_kind_names_a_blender_builder():
    """Resolved in the Blender layer (imports bpy, so in a subprocess)."""
    code = ("from synthgen.blender_scenes import SCENE_KINDS\n"
            "from synthgen.blender.scene_builders import BUILDERS\n"
            "print(sorted({k.builder for k in SCENE_KINDS.values()} - set(BUILDERS)))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["[]"]
