"""Targets on the support surfaces of a static 3D interior: the planner of the junkshop and blend kinds.

The interior is a :class:`synthgen.generate.planning.Environment` (its triangles and the ray-cast support points),
or a list of them that the arrangements cycle through (``spec.layout``). Targets stand on supports (upright
or in a stable resting pose), the camera is drawn on the view shell inside the room until it sees the first
target with a visib_fract in range, occluders go between them, and further targets the camera hardly sees are
left out (one view per arrangement).

Example::

    env = make_environment(junkshop_layout(0), 0, 0.95)        # synthgen.generate.planning.make_environment
    spec = InteriorPlanner(cfg, models, hulls, env).plan(0)
"""

from __future__ import annotations

import numpy as np

from synthgen.generate.planning import PROPS_STREAM, Environment, ScenePlanner, all_in_range, sample_occluders, visib_fractions
from synthgen.generate.props import random_yaw
from synthgen.generate.sampling import PERTURB_STREAM, FrameSpec, ObjectPlacement, PoseGroupInfo, SamplingError, fits_in_image, \
    frame_rng, projected_bbox, random_small_motion
from synthgen.generate.textures import draw_textures

SECONDARY_MIN_VISIB = 0.1  # further targets of a 3D-scene frame must be at least this visible


class InteriorPlanner(ScenePlanner):
    """Plans frames inside ``environment``: one :class:`~synthgen.generate.planning.Environment`, or a list of them
    (procedural interiors the arrangements cycle through).

    Example: ``InteriorPlanner(cfg, models, hulls, [env_a, env_b]).plan(1).layout``.
    """

    def __init__(self, cfg, models: list, hulls: dict, environment=None):
        super().__init__(cfg, models, hulls, environment)
        self.envs = environment if isinstance(environment, (list, tuple)) else [environment]
        self._stable = {}

    def plan_scene(self, index: int) -> FrameSpec:
        """Targets on the supports of the frame's interior, a camera that sees the first one, and its pose-group
        motion. Example: ``planner.plan_scene(0).layout``."""
        return self._perturbed(self._plan_in_interior(index), index)

    def _plan_in_interior(self, index: int) -> FrameSpec:
        arrangement = self._arrangement(index)
        layout = arrangement % len(self.envs)
        env = self.envs[layout]
        cfg = self.cfg
        rng = frame_rng(cfg.seed, arrangement, PROPS_STREAM)
        n = self._target_count(rng)
        ids = self._target_ids(rng, index, n)
        placements = self._place_on_supports(env, rng, ids)
        targets = self._target_geometry(placements)
        first = targets[0][0]
        center = 0.5 * (first.min(axis=0) + first.max(axis=0))
        fixed = None
        if self._views() > 1 and cfg.occluders.count_max > 0 and index % self._views():
            # The arrangement's occluders are drawn for its first view and stay where they are in the others.
            first_view = arrangement * self._views()
            fixed = self._interior_camera(env, self._view_rng(rng, first_view), first_view, center, targets,
                                          first=placements[0])[3]
        view_rng = self._view_rng(rng, index)
        R_w2c, t_w2c, info, occluders = self._interior_camera(env, view_rng, index, center, targets, fixed,
                                                              first=placements[0])
        if self._views() == 1:  # the views of an arrangement all hold its objects, seen or not (as BOP PBR)
            placements = self._seen_targets(env, placements, targets, occluders, R_w2c, t_w2c)
        spec = self._camera_spec(index, rng, center, placements, occluders, [], R_w2c=R_w2c, t_w2c=t_w2c, info=info,
                                 view_rng=view_rng)
        spec.layout = layout
        return spec

    def _seen_targets(self, env, placements, targets, occluders, R_w2c, t_w2c):
        """The first target and those further targets the camera sees at least ``SECONDARY_MIN_VISIB`` of
        (a target hidden behind furniture is left out of the frame rather than annotated unseen)."""
        if len(placements) == 1:
            return placements
        others = [(env.vertices, env.faces)] + self._prop_geometry(occluders)
        visib = visib_fractions(*self.coarse, R_w2c, t_w2c, targets, _near_part(others, R_w2c, t_w2c, np.concatenate(
                                    [V for V, _ in targets])), self.cfg.output.visib_delta_mm)
        return [placements[0]] + [p for p, v in zip(placements[1:], visib[1:]) if v >= SECONDARY_MIN_VISIB]

    def _perturbed(self, spec: FrameSpec, index: int) -> FrameSpec:
        """Pose-group member: the first target moved by a small motion about its centre, all else kept."""
        size = self.cfg.pose_groups.size
        if size == 1:
            return spec
        group, member = divmod(index, size)
        spec.pose_group = PoseGroupInfo(id=group, member=member, size=size)
        if member > 0:
            g = self.cfg.pose_groups
            R, t, angle = random_small_motion(frame_rng(self.cfg.seed, index, PERTURB_STREAM), g.max_rotation_deg,
                                              g.max_translation_mm)
            first = spec.objects[0]
            V = np.asarray(self.models[first.obj_id].vertices) @ np.asarray(first.R_m2w).T + first.t_m2w
            c = 0.5 * (V.min(0) + V.max(0))
            R_new = R @ np.asarray(first.R_m2w)
            t_new = R @ (np.asarray(first.t_m2w) - c) + c
            # The object stays on its support: it slides and tilts, its lowest point stays at the support.
            lift = V[:, 2].min() - (np.asarray(self.models[first.obj_id].vertices) @ R_new.T + t_new)[:, 2].min()
            slide = np.array([t[0], t[1], 0.0])
            room = max(g.max_translation_mm**2 - lift**2, 0.0) ** 0.5
            if np.linalg.norm(slide) > room:
                slide *= room / np.linalg.norm(slide)
            move = slide + [0.0, 0.0, lift]
            first.R_m2w, first.t_m2w = R_new.tolist(), (t_new + move).tolist()
            spec.pose_group.rotation_deg, spec.pose_group.translation_mm = angle, move.tolist()
        return spec

    def _resting_rotation(self, rng: np.random.Generator, obj_id: int) -> np.ndarray:
        """Identity (``scene.resting_pose=upright``: the model's own z up) or a stable resting pose of the
        model on a plane drawn by its probability (``stable``, trimesh's quasi-static estimate)."""
        if self.cfg.scene.resting_pose == "upright":
            return np.eye(3)
        if obj_id not in self._stable:
            import trimesh

            model = self.models[obj_id]
            with np.errstate(invalid="ignore"):  # trimesh takes sqrt of tiny negative numbers on flat hulls
                transforms, probs = trimesh.poses.compute_stable_poses(
                    trimesh.Trimesh(model.vertices, model.faces, process=False), n_samples=1, threshold=0.02)
            probs = np.nan_to_num(np.asarray(probs, float))
            if not len(transforms) or probs.sum() <= 0:
                transforms, probs = [np.eye(4)], np.ones(1)
            self._stable[obj_id] = (np.asarray(transforms)[:, :3, :3], probs / probs.sum())
        rotations, probs = self._stable[obj_id]
        return rotations[int(rng.choice(len(probs), p=probs))]

    def _place_on_supports(self, env: Environment, rng: np.random.Generator, ids: list) -> list:
        placements, taken = [], []
        for obj_id in ids:
            model = self.models[obj_id]
            for _ in range(200):
                R = random_yaw(rng) @ self._resting_rotation(rng, obj_id)
                V = np.asarray(model.vertices) @ R.T
                foot = float(np.linalg.norm(V[:, :2] - 0.5 * (V[:, :2].min(0) + V[:, :2].max(0)), axis=1).max())
                height = float(V[:, 2].max() - V[:, 2].min())
                ok = (env.free_radius >= min(foot, env.free_radius.max())) & (env.clearance > height + 10.0)
                if taken:  # later targets near the first, footprints apart
                    d = np.linalg.norm(env.support_points[:, :2] - taken[0][0][:2], axis=1)
                    ok &= d < 600.0
                    for p, r in taken:
                        ok &= np.linalg.norm(env.support_points[:, :2] - p[:2], axis=1) > r + foot + 10.0
                cand = np.nonzero(ok)[0]
                if len(cand):
                    p = env.support_points[cand[int(rng.integers(len(cand)))]]
                    centre = 0.5 * (V.min(0) + V.max(0))
                    t = np.array([p[0] - centre[0], p[1] - centre[1], p[2] - V[:, 2].min()])
                    placements.append(ObjectPlacement(obj_id=obj_id, R_m2w=R.tolist(), t_m2w=t.tolist()))
                    taken.append((p, foot))
                    break
            else:
                if not placements:
                    raise SamplingError(f"scene: no support surface is large enough for object {obj_id}")
                # A further target that finds no room near the first is left out of this frame.
        return placements

    def _interior_camera(self, env: Environment, rng, index, center, targets, fixed_occluders=None, first=None):
        """A camera inside the room that sees the first target (placement ``first``, whose real views
        ``views.source`` draws from) well enough, and its occluders: ``(R_w2c, t_w2c, info, occluders)``."""
        cfg = self.cfg
        lo, hi = np.asarray(env.layout.room_min) + 100.0, np.asarray(env.layout.room_max) - 100.0
        Ks, w, h = self.coarse
        need = max(cfg.occluders.visib_min, 0.3)
        for attempt in range(1, cfg.views.max_tries + 1):
            R_w2c, t_w2c, info = self._shell_camera(rng, index, center, first)
            cam = -R_w2c.T @ t_w2c
            if np.any(cam < lo) or np.any(cam > hi):
                continue
            V0, F0 = targets[0]
            if not fits_in_image(projected_bbox(V0, self.K, R_w2c, t_w2c), self.W, self.H, cfg.views.margin_px):
                continue
            others = _near_part([(env.vertices, env.faces)] + targets[1:], R_w2c, t_w2c, V0)
            visib = visib_fractions(Ks, w, h, R_w2c, t_w2c, [targets[0]], others, cfg.output.visib_delta_mm)
            if visib[0] < need:
                continue
            occluders, visib = self._interior_occluders(rng, cam, R_w2c, t_w2c, targets[0], others, visib,
                                                        fixed_occluders)
            if occluders is not None:
                info.tries, info.planned_visib_fract = attempt, visib
                return R_w2c, t_w2c, info, occluders
        raise SamplingError(f"views.max_tries={cfg.views.max_tries}: no camera inside the scene saw the target "
                            f"with visib_fract in [{need}, occluders.visib_max={cfg.occluders.visib_max}]; widen "
                            f"views.r_min/r_max, the elevation range or the occluders' visib range")

    def _interior_occluders(self, rng, cam, R_w2c, t_w2c, target, others, visib, fixed=None):
        """Occluders between a chosen interior camera and the target, re-drawn until the target's visib_fract
        (scene and occluders together) is in range; ``(None, visib)`` when no draw fits. ``fixed``: occluders
        that stay (another view of the arrangement), only checked."""
        o = self.cfg.occluders
        if o.count_max == 0:
            return ([], visib) if visib[0] <= o.visib_max else (None, visib)
        Ks, w, h = self.coarse
        if fixed is not None:
            v = visib_fractions(Ks, w, h, R_w2c, t_w2c, [target], others + self._prop_geometry(fixed),
                                self.cfg.output.visib_delta_mm)
            return (fixed, v) if all_in_range(v, max(o.visib_min, 0.05), o.visib_max) else (None, v)
        V0 = target[0]
        center = 0.5 * (V0.min(0) + V0.max(0))
        diameter = float(np.linalg.norm(V0.max(0) - V0.min(0)))
        for _ in range(o.max_tries):
            occluders = sample_occluders(rng, o, cam, center, diameter, R_w2c)
            v = visib_fractions(Ks, w, h, R_w2c, t_w2c, [target], others + self._prop_geometry(occluders),
                                self.cfg.output.visib_delta_mm)
            if all_in_range(v, max(o.visib_min, 0.05), o.visib_max):
                return occluders, v
        return None, visib


class ProceduralInteriorPlanner(InteriorPlanner):
    """Plans frames in interiors built of props (:class:`synthgen.generate.props.SceneLayout`, e.g. the junk shop's):
    their props get texture sets like the frame's own, and their layouts travel to the Blender builder
    ``layouts``.

    Example: ``ProceduralInteriorPlanner(cfg, models, hulls, JUNKSHOP.environment(cfg, models_by_id)).plan(0).layout``.
    """

    def blender_setup(self) -> dict:
        """The interiors' layouts, which the worker builds once each. Example: ``planner.blender_setup()["layouts"]``."""
        return {"layouts": [env.layout.to_dict() for env in self.envs]}

    def _texture_static(self, spec: FrameSpec, rng: np.random.Generator) -> None:
        spec.layout_textures = draw_textures(rng, self.envs[spec.layout].layout.props, self.texture_sets)


def _near_part(meshes: list, R_w2c, t_w2c, target_vertices) -> list:
    """The triangles that can hide the target: in front of its farthest point (culls most of a room)."""
    far = float((target_vertices @ np.asarray(R_w2c).T + t_w2c)[:, 2].max())
    out = []
    for V, F in meshes:
        z = (V @ np.asarray(R_w2c).T + t_w2c)[:, 2]
        keep = np.any(z[F] < far, axis=1)
        if keep.any():
            out.append((V, F[keep]))
    return out
