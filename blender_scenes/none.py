"""Scene kind ``none``: one target floating at the origin over a 2D background (LINEMOD-style renders).

Distractors stand around the target outside its bounding sphere, occluders between it and the camera are
re-drawn until the target's visib_fract (our z-buffer, first coarse, then at full resolution) is in
``occluders.visib_min..visib_max``; the render region is cropped to what the frame shows. Blender renders
it with a transparent film, composited over the background afterwards.

Example::

    spec = FLOATING.planner(cfg, models, hulls).plan(0)      # cfg = load_recipe("linemod")
"""

from __future__ import annotations

import numpy as np

from synthgen.generate.config import require
from synthgen.geometry import project_points
from synthgen.generate.planning import OCCLUDER_STREAM, PROPS_STREAM, ScenePlanner, all_in_range, sample_distractors, \
    sample_occluders, visib_fractions
from synthgen.generate.sampling import FrameSpec, SamplingError, frame_rng, plan_frame, render_region
from synthgen.blender_scenes.kind import SceneKind

COARSE_SLACK = 0.15  # how far a 1/CHECK_SCALE estimate of visib_fract may be off before it is trusted


class FloatingPlanner(ScenePlanner):
    """Plans frames of one floating target. Example: ``FloatingPlanner(cfg, models, hulls).plan(3).objects``."""

    def plan_scene(self, index: int) -> FrameSpec:
        """The target at the origin (:func:`synthgen.generate.sampling.plan_frame`), with distractors around it and
        occluders drawn until its visib_fract is in range. Example: ``planner.plan_scene(0).props``."""
        cfg = self.cfg
        group = self._group(index)
        quadrant = self._quadrant(index)
        chosen = None
        if cfg.objects.selection == "cycle":
            chosen = self._target_ids(frame_rng(cfg.seed, group, PROPS_STREAM), index, 1)[0]
        spec = plan_frame(cfg, self.models, self.hulls, index, obj_id=chosen, quadrant=quadrant, source=self.view_source)
        obj_id = spec.objects[0].obj_id
        if cfg.distractors.count_max == 0 and cfg.occluders.count_max == 0:
            return spec
        rng = frame_rng(cfg.seed, group, PROPS_STREAM)
        diameter = float(self.models[obj_id].diameter)
        reach = float(np.linalg.norm(self.hulls[obj_id], axis=1).max())  # target's bounding sphere about the origin
        distractors = sample_distractors(rng, cfg.distractors, self.models, [obj_id], [0, 0, 0], reach)
        R_w2c, t_w2c = np.asarray(spec.R_w2c), np.asarray(spec.t_w2c)
        cam_pos = -R_w2c.T @ t_w2c
        # Occluders are chosen for the group's first pose, so every member of a pose group has the same ones.
        first = spec if index % cfg.pose_groups.size == 0 else plan_frame(
            cfg, self.models, self.hulls, group * cfg.pose_groups.size, obj_id=chosen, quadrant=quadrant,
            source=self.view_source)
        target = self._target_geometry(first.objects)
        base = self._prop_geometry(distractors)
        occ_rng = frame_rng(cfg.seed, group, OCCLUDER_STREAM)
        o = cfg.occluders
        Ks, w, h = self.coarse
        for attempt in range(1, o.max_tries + 1):
            occluders = sample_occluders(occ_rng, o, cam_pos, [0, 0, 0], diameter, R_w2c)
            others = base + self._prop_geometry(occluders)
            # A coarse look rejects most draws cheaply; the decision itself is taken at full resolution.
            coarse = visib_fractions(Ks, w, h, R_w2c, t_w2c, target, others, cfg.output.visib_delta_mm)
            if not all_in_range(coarse, o.visib_min - COARSE_SLACK, o.visib_max + COARSE_SLACK):
                continue
            visib = visib_fractions(self.K, self.W, self.H, R_w2c, t_w2c, target, others, cfg.output.visib_delta_mm)
            if all_in_range(visib, o.visib_min, o.visib_max):
                break
        else:
            raise SamplingError(f"occluders.max_tries={o.max_tries}: no occluder placement gave a visib_fract in "
                                f"[occluders.visib_min={o.visib_min}, occluders.visib_max={o.visib_max}] "
                                f"(last {coarse[0]:.2f}); widen the range or change occluders.size_min/max")
        spec.props = distractors + occluders
        spec.view_info.planned_visib_fract, spec.view_info.occluder_tries = visib, attempt
        if spec.region is not None:
            spec.region = self._region(spec, distractors + occluders)
        return spec

    def _region(self, spec: FrameSpec, props: list):
        R_w2c, t_w2c = np.asarray(spec.R_w2c), np.asarray(spec.t_w2c)
        pts = [np.asarray(self.hulls[p.obj_id]) @ np.asarray(p.R_m2w).T + p.t_m2w for p in spec.objects]
        pts += [V for V, _ in self._prop_geometry(props)]
        pts = np.concatenate(pts)
        uv, z = project_points(pts, self.K, R_w2c, t_w2c)
        if np.any(z <= 1e-6):
            return None
        return render_region(pts, self.K, R_w2c, t_w2c, self.W, self.H, self.cfg.render.region_margin_px)


class Floating(SceneKind):
    """``scene.kind=none``: no 3D scene, so one target per image and one view per arrangement."""

    name = "none"
    planner = FloatingPlanner
    background_2d = True
    replaced_by_blend_file = True

    def validate(self, cfg) -> None:
        """A 2D background holds one target, seen once. Example: ``FLOATING.validate(load_recipe("linemod"))``."""
        super().validate(cfg)
        require(cfg.scene.targets_max == 1, "scene.targets_max",
                "several targets per image need a 3D scene (scene.kind=tabletop, junkshop or blend)")
        require(cfg.scene.views_per_scene == 1, "scene.views_per_scene",
                "several views of one arrangement need a 3D scene (scene.kind=tabletop, junkshop or blend)")


FLOATING = Floating()
