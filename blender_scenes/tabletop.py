"""Scene kind ``tabletop``: targets and distractors dropped by Blender rigid-body physics onto a table in a room.

The planner stacks the bodies above the table top at random poses; the worker settles them
(:meth:`synthgen.blender.scene.BlenderScene.simulate`) before rendering, so poses are final only there. The
table (:func:`tabletop_props`) is drawn per arrangement and travels with the frame as static props.

Example::

    spec = TABLETOP.planner(cfg, models, hulls).plan(0)      # cfg = load_recipe("clutter")
"""

from __future__ import annotations

import numpy as np

from synthgen.generate.config import require
from synthgen.generate.planning import PROPS_STREAM, ScenePlanner, sample_distractors
from synthgen.generate.props import Prop, bounding_radius, muted_material, random_rotation
from synthgen.generate.sampling import FrameSpec, ObjectPlacement, frame_rng
from synthgen.blender_scenes.kind import SceneKind


class TabletopPlanner(ScenePlanner):
    """Plans frames of physics clutter on a table. Example: ``TabletopPlanner(cfg, models, hulls).plan(0).props``."""

    views_in_target_frame = False  # the targets settle after the camera is chosen: views around the table centre

    def plan_scene(self, index: int) -> FrameSpec:
        """Targets and distractors stacked above the table for Blender's rigid-body simulation to drop
        (``spec.physics``), the table and room as static props. Example: ``planner.plan_scene(0).physics``."""
        cfg = self.cfg
        rng = frame_rng(cfg.seed, self._arrangement(index), PROPS_STREAM)
        n = self._target_count(rng)
        ids = self._target_ids(rng, index, n)
        distractors = sample_distractors(rng, cfg.distractors, self.models, ids, [0, 0, 0], 0.0)
        bodies = [("target", i) for i in ids] + [("prop", p) for p in distractors]
        order = rng.permutation(len(bodies))
        height = 30.0
        placements, props = [None] * len(ids), []
        for k in order:
            what, item = bodies[k]
            radius = float(self.models[item].diameter) / 2 if what == "target" else bounding_radius(item, self.models)
            r = cfg.scene.drop_radius_mm * np.sqrt(rng.uniform())
            a = rng.uniform(0, 2 * np.pi)
            t = np.array([r * np.cos(a), r * np.sin(a), height + radius])
            height += 2 * radius + 10.0
            R = random_rotation(rng)
            if what == "target":
                placements[k] = ObjectPlacement(obj_id=item, R_m2w=R.tolist(), t_m2w=t.tolist())
            else:
                item.R, item.t = R.tolist(), t.tolist()
                props.append(item)
        support = tabletop_props(rng)
        spec = self._camera_spec(index, rng, [0.0, 0.0, 0.0], placements, props, static=support,
                                 view_rng=self._view_rng(rng, index))
        spec.physics = True
        return spec


def tabletop_props(rng: np.random.Generator) -> list[Prop]:
    """The static part of a tabletop scene: a table top at z = 0 on legs, a floor and two walls.

    Example: ``[p.role for p in tabletop_props(np.random.default_rng(0))]``.
    """
    wood = {"color": rng.uniform([0.35, 0.2, 0.08], [0.75, 0.55, 0.35]).tolist(),
            "color2": rng.uniform([0.2, 0.1, 0.03], [0.45, 0.3, 0.15]).tolist(),
            "pattern": ["stripes", "noise", "plain", "checker"][int(rng.integers(4))],
            "pattern_scale": float(rng.uniform(4, 20)), "roughness": float(rng.uniform(0.3, 0.8))}
    top = Prop("box", scale=[1400.0, 900.0, 40.0], t=[0.0, 0.0, -20.0], role="scene", **wood)
    legs = [Prop("box", scale=[50.0, 50.0, 720.0], t=[sx * 650.0, sy * 400.0, -400.0], role="scene", **wood)
            for sx in (-1, 1) for sy in (-1, 1)]
    floor = Prop("box", scale=[8000.0, 8000.0, 20.0], t=[0.0, 0.0, -770.0], role="scene", **muted_material(rng))
    walls = [Prop("box", scale=[8000.0, 20.0, 3000.0], t=[0.0, 2500.0, 740.0], role="scene", **muted_material(rng)),
             Prop("box", scale=[20.0, 8000.0, 3000.0], t=[-2500.0, 0.0, 740.0], role="scene", **muted_material(rng))]
    return [top, *legs, floor, *walls]


class Tabletop(SceneKind):
    """``scene.kind=tabletop``: a physics scene, so no pose groups (a settled pile cannot be nudged)."""

    name = "tabletop"
    planner = TabletopPlanner

    def validate(self, cfg) -> None:
        """Pose groups need a scene without physics. Example: ``TABLETOP.validate(load_recipe("clutter"))``."""
        super().validate(cfg)
        require(cfg.pose_groups.size == 1, "pose_groups.size",
                "pose groups need a scene without physics (scene.kind=none, junkshop or blend)")


TABLETOP = Tabletop()
