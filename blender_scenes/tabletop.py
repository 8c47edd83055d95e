"""Scene kind ``tabletop``: targets and distractors dropped by Blender rigid-body physics onto a table in a room.

The planner stacks the bodies above the table top at random poses (:func:`drop_poses`); the worker settles
them (:meth:`synthgen.blender.scene.BlenderScene.simulate`) before rendering, so poses are final only there.
The table (:func:`tabletop_props`) is drawn per arrangement and travels with the frame as static props.

Targets stay on the table top (the frame's :class:`~synthgen.generate.sampling.SupportRule`): bodies are
dropped inside the top with a margin, and :func:`settle_on_support` re-drops an arrangement whose targets
left it, from start poses drawn from the arrangement's own random stream, so the settled frame is a pure
function of (recipe, seed, index) whichever worker settles it.

Example::

    spec = TABLETOP.planner(cfg, models, hulls).plan(0)      # cfg = load_recipe("clutter")
"""

from __future__ import annotations

import copy
from typing import Callable

import numpy as np

from synthgen.generate.config import require
from synthgen.generate.planning import DROP_STREAM, PROPS_STREAM, ScenePlanner, sample_distractors
from synthgen.generate.props import Prop, bounding_radius, muted_material, random_rotation
from synthgen.generate.sampling import FrameSpec, ObjectPlacement, SupportRule, frame_rng
from synthgen.blender_scenes.kind import SceneKind

TOP_SIZE_MM = (1400.0, 900.0)  # the table top's x and y extent, centred on the origin, its upper face at z = 0
TOP_THICKNESS_MM = 40.0
DROP_MARGIN_MM = 50.0  # a body is dropped at least this far (plus its own radius) inside the top's edge


class TabletopPlanner(ScenePlanner):
    """Plans frames of physics clutter on a table. Example: ``TabletopPlanner(cfg, models, hulls).plan(0).props``."""

    views_in_target_frame = False  # the targets settle after the camera is chosen: views around the table centre

    def plan_scene(self, index: int) -> FrameSpec:
        """Targets and distractors stacked above the table for Blender's rigid-body simulation to drop
        (``spec.physics``), the table and room as static props. Example: ``planner.plan_scene(0).physics``."""
        cfg = self.cfg
        arrangement = self._arrangement(index)
        rng = frame_rng(cfg.seed, arrangement, PROPS_STREAM)
        n = self._target_count(rng)
        ids = self._target_ids(rng, index, n)
        distractors = sample_distractors(rng, cfg.distractors, self.models, ids, [0, 0, 0], 0.0)
        support = support_rule(cfg, arrangement)
        radii = [float(self.models[i].diameter) / 2 for i in ids] + \
            [bounding_radius(p, self.models) for p in distractors]
        placements, props = [None] * len(ids), []
        for k, R, t in drop_poses(rng, radii, support):
            if k < len(ids):
                placements[k] = ObjectPlacement(obj_id=ids[k], R_m2w=R.tolist(), t_m2w=t.tolist())
            else:
                item = distractors[k - len(ids)]
                item.R, item.t = R.tolist(), t.tolist()
                props.append(item)
        static = tabletop_props(rng)
        spec = self._camera_spec(index, rng, [0.0, 0.0, 0.0], placements, props, static=static,
                                 view_rng=self._view_rng(rng, index))
        spec.physics, spec.support = True, support
        return spec


def support_rule(cfg, arrangement: int) -> SupportRule:
    """The table top the targets of ``arrangement`` must stay on, with the recipe's drop settings and the seed
    of its re-drops (the arrangement's own stream). Example: ``support_rule(load_recipe("clutter"), 0).top``."""
    sx, sy = TOP_SIZE_MM
    seed = int(frame_rng(cfg.seed, arrangement, DROP_STREAM).integers(0, 2**31 - 1))
    return SupportRule(top=[-sx / 2, -sy / 2, sx / 2, sy / 2], z_mm=0.0, margin_mm=DROP_MARGIN_MM,
                       drop_radius_mm=float(cfg.scene.drop_radius_mm), max_drops=int(cfg.scene.max_drops), seed=seed)


def drop_poses(rng: np.random.Generator, radii: list, support: SupportRule) -> list[tuple]:
    """Start poses of bodies with bounding ``radii`` (mm), stacked above the support's top in a random order:
    ``[(k, R, t)]`` from the lowest body up (``k`` indexes ``radii``).

    Each body starts at most ``support.drop_radius_mm`` from the top's centre and at least the margin plus its
    own radius inside the top's edge, 10 mm above the body below it, randomly rotated.

    Example: ``drop_poses(np.random.default_rng(0), [60.0, 40.0], support_rule(cfg, 0))[0][2]``.
    """
    x0, y0, x1, y1 = support.top
    centre, half = np.array([x0 + x1, y0 + y1]) / 2, min(x1 - x0, y1 - y0) / 2
    height = support.z_mm + 30.0
    out = []
    for k in rng.permutation(len(radii)):
        radius = float(radii[k])
        reach = max(0.0, min(support.drop_radius_mm, half - support.margin_mm - radius))
        r = reach * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        t = np.array([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), height + radius])
        height += 2 * radius + 10.0
        out.append((int(k), random_rotation(rng), t))
    return out


def targets_off_support(spec: FrameSpec, models_by_id: dict) -> list[bool]:
    """Per target of ``spec``: whether the centre of its posed bounding box is below the support's top or
    outside its rectangle (``spec.support``). Example: ``sum(targets_off_support(spec, models_by_id))``."""
    rule = spec.support
    lo, hi = np.asarray(rule.top[:2], float), np.asarray(rule.top[2:], float)
    out = []
    for placement in spec.objects:
        V = np.asarray(models_by_id[placement.obj_id].vertices, float)
        c = np.asarray(placement.R_m2w, float) @ (0.5 * (V.min(0) + V.max(0))) + np.asarray(placement.t_m2w, float)
        out.append(bool(c[2] < rule.z_mm or np.any(c[:2] < lo) or np.any(c[:2] > hi)))
    return out


def redrop(spec: FrameSpec, rng: np.random.Generator, models_by_id: dict) -> None:
    """Give the frame's targets and distractors fresh start poses (:func:`drop_poses`) above its support, in place.

    Example: ``redrop(spec, np.random.default_rng(spec.support.seed), models_by_id)``.
    """
    bodies = spec.objects + [p for p in spec.props if p.role != "scene"]
    radii = [float(models_by_id[b.obj_id].diameter) / 2 if isinstance(b, ObjectPlacement) else
             bounding_radius(b, models_by_id) for b in bodies]
    for k, R, t in drop_poses(rng, radii, spec.support):
        if isinstance(bodies[k], ObjectPlacement):
            bodies[k].R_m2w, bodies[k].t_m2w = R.tolist(), t.tolist()
        else:
            bodies[k].R, bodies[k].t = R.tolist(), t.tolist()


def settle_on_support(spec: FrameSpec, settle: Callable[[FrameSpec], None], models_by_id: dict) -> None:
    """Settle ``spec`` so that its targets stay on its support, in place.

    ``settle(spec)`` drops the frame's bodies once and stores their rest poses in it (Blender's rigid-body
    world). The planned drop is settled first; while targets leave the support, the same bodies are re-dropped
    (:func:`redrop`, start poses from a generator seeded with ``spec.support.seed``), ``max_drops`` drops in
    all. The first drop with the fewest targets off is kept, and ``spec.support`` records how many drops were
    settled and how many targets still left the support.

    Example: ``settle_on_support(spec, blender_scene.settle_once, models_by_id)``.
    """
    rule = spec.support
    rng = np.random.default_rng(rule.seed)
    best, best_off, drops = None, None, 0
    for drops in range(1, rule.max_drops + 1):
        trial = copy.deepcopy(spec)
        if drops > 1:
            redrop(trial, rng, models_by_id)
        settle(trial)
        off = sum(targets_off_support(trial, models_by_id))
        if best is None or off < best_off:
            best, best_off = trial, off
        if off == 0:
            break
    spec.objects, spec.props = best.objects, best.props
    spec.support.drops, spec.support.off_support = drops, best_off


def tabletop_props(rng: np.random.Generator) -> list[Prop]:
    """The static part of a tabletop scene: a table top at z = 0 on legs, a floor and two walls.

    Example: ``[p.role for p in tabletop_props(np.random.default_rng(0))]``.
    """
    wood = {"color": rng.uniform([0.35, 0.2, 0.08], [0.75, 0.55, 0.35]).tolist(),
            "color2": rng.uniform([0.2, 0.1, 0.03], [0.45, 0.3, 0.15]).tolist(),
            "pattern": ["stripes", "noise", "plain", "checker"][int(rng.integers(4))],
            "pattern_scale": float(rng.uniform(4, 20)), "roughness": float(rng.uniform(0.3, 0.8))}
    top = Prop("box", scale=[*TOP_SIZE_MM, TOP_THICKNESS_MM], t=[0.0, 0.0, -TOP_THICKNESS_MM / 2], role="scene",
               **wood)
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

    def settle(self, spec: FrameSpec, drop: Callable[[FrameSpec], None], models_by_id: dict) -> None:
        """Drops until the targets stay on the table top (:func:`settle_on_support`).
        Example: ``TABLETOP.settle(spec, blender_scene.drop_once, models_by_id)``."""
        settle_on_support(spec, drop, models_by_id)

    def validate(self, cfg) -> None:
        """Pose groups need a scene without physics. Example: ``TABLETOP.validate(load_recipe("clutter"))``."""
        super().validate(cfg)
        require(cfg.pose_groups.size == 1, "pose_groups.size",
                "pose groups need a scene without physics (scene.kind=none, junkshop or blend)")


TABLETOP = Tabletop()
