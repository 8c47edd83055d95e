"""Frame planning beyond the single floating object: clutter, occluders, materials, quadrants, 3D scenes.

Pure numpy/trimesh. :class:`FramePlanner` turns ``(recipe, index)`` into a :class:`FrameSpec`; every
random draw comes from :func:`frame_rng` streams of the image (or of its pose group), so the plan of
an image never depends on which worker renders it or on the other images.

Occlusion control works on our own z-buffer (:mod:`synthgen.raster`): the targets are rasterised
alone and together with every prop, and BOP's visibility test (depth difference <= delta) gives each
target's visib_fract before anything is rendered; occluders are re-drawn until it is in range.

Example (a recipe without a 3D interior; see :func:`synthgen.render.split_jobs` for one with)::

    hulls = {m.obj_id: hull_vertices(m.vertices) for m in models}  # synthgen.render.hull_vertices
    planner = FramePlanner(cfg, models, hulls)
    spec = planner.plan(0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import project_points
from .gt_info import visib_mask
from .props import Prop, SceneLayout, bounding_radius, muted_material, prop_local_mesh, props_mesh, \
    random_material, random_primitive, random_rotation, random_yaw
from .raster import clip_near, rasterize
from .sampling import PERTURB_STREAM, FrameSpec, ObjectPlacement, SamplingError, fits_in_image, frame_rng, \
    intrinsics_matrix, plan_frame, projected_bbox, quadrant_azimuths, random_small_motion, render_region, \
    sample_lights, shell_camera
from .textures import draw_textures, draw_world, find_hdris, find_texture_sets, textured

PROPS_STREAM = 3
OCCLUDER_STREAM = 4
MATERIAL_STREAM = 5
SCENE_STREAM = 6
QUADRANT_STREAM = 7
TEXTURE_STREAM = 8  # texture sets and HDRI world: its own stream, so recipes without them keep their frames
VIEW_STREAM = 9
NEAR_MM = 10.0  # Blender's clip_start (camera.clip_start = 0.01 m)
SECONDARY_MIN_VISIB = 0.1  # further targets of a 3D-scene frame must be at least this visible
COARSE_SLACK = 0.15  # how far a 1/CHECK_SCALE estimate of visib_fract may be off before it is trusted
CHECK_SCALE = 4  # visibility checks of 3D scenes run at 1/CHECK_SCALE resolution


def quadrant_counts(weights, n: int) -> list[int]:
    """Split ``n`` views over four quadrants in proportion to ``weights`` (largest remainder, exact sum).

    Example: ``quadrant_counts([3, 3, 3, 1], 600) == [180, 180, 180, 60]``.
    """
    w = np.asarray(weights, float) / float(np.sum(weights))
    raw = w * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    return counts.tolist()


def quadrant_schedule(seed: int, weights, n: int) -> np.ndarray:
    """Quadrant (0..3) of each of ``n`` views: exact counts, order shuffled by ``seed``.

    Example: ``np.bincount(quadrant_schedule(0, [1, 1, 1, 1], 8)) == [2, 2, 2, 2]``.
    """
    labels = np.repeat(np.arange(4), quadrant_counts(weights, n))
    return frame_rng(seed, 0, QUADRANT_STREAM).permutation(labels)


def sample_target_material(rng: np.random.Generator, materials) -> dict:
    """Per-instance material jitter (hue shift, saturation/value factors, roughness, specular).

    Example: ``sample_target_material(rng, cfg.materials)``.
    """
    m = materials
    return {"hue_shift": float(rng.uniform(-m.hue_jitter, m.hue_jitter)),
            "saturation": float(1.0 + rng.uniform(-m.saturation_jitter, m.saturation_jitter)),
            "value": float(1.0 + rng.uniform(-m.value_jitter, m.value_jitter)),
            "roughness": float(rng.uniform(m.roughness_min, m.roughness_max)),
            "specular": float(rng.uniform(m.specular_min, m.specular_max))}


def _model_prop(rng: np.random.Generator, obj_id: int, role: str) -> Prop:
    return Prop(shape="model", obj_id=int(obj_id), role=role, **random_material(rng, pattern_prob=0.0))


def sample_distractors(rng: np.random.Generator, distractors, models_by_id: dict, target_ids: list,
                       center, keep_out_mm: float) -> list[Prop]:
    """Distractors around ``center``: random primitives and (``distractors.models``) models that are not
    targets of this frame, randomly oriented, at least ``keep_out_mm`` plus their own radius away.

    Example: ``sample_distractors(rng, cfg.distractors, models, [1], [0, 0, 0], 120.0)``.
    """
    n = int(rng.integers(distractors.count_min, distractors.count_max + 1))
    spare = [i for i in sorted(models_by_id) if i not in target_ids] if distractors.models else []
    out = []
    for _ in range(n):
        if spare and rng.uniform() < 0.5:
            prop = _model_prop(rng, spare.pop(int(rng.integers(len(spare)))), "distractor")
        else:
            prop = random_primitive(rng, rng.uniform(distractors.size_min, distractors.size_max), "distractor")
        reach = keep_out_mm + bounding_radius(prop, models_by_id)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        distance = reach + rng.uniform(0.0, max(distractors.radius_mm - reach, 0.0))
        prop.R = random_rotation(rng).tolist()
        prop.t = (np.asarray(center, float) + distance * direction).tolist()
        out.append(prop)
    return out


def sample_occluders(rng: np.random.Generator, occluders, cam_pos, target_center, target_diameter: float,
                     R_w2c) -> list[Prop]:
    """Occluders on the camera-target segment, offset sideways so they cover part of the target.

    Example: ``sample_occluders(rng, cfg.occluders, cam, [0, 0, 0], 150.0, R_w2c)``.
    """
    cam_pos, target_center = np.asarray(cam_pos, float), np.asarray(target_center, float)
    n = int(rng.integers(occluders.count_min, occluders.count_max + 1))
    R_c2w = np.asarray(R_w2c, float).T
    out = []
    for _ in range(n):
        size = target_diameter * rng.uniform(occluders.size_min, occluders.size_max)
        prop = random_primitive(rng, size, "occluder")
        s = rng.uniform(occluders.position_min, occluders.position_max)
        # Sideways offset in the image plane, scaled to the target's radius at that depth.
        offset = R_c2w @ np.array([*rng.uniform(-1.0, 1.0, 2), 0.0]) * 0.5 * target_diameter * (1 - s)
        prop.R = random_rotation(rng).tolist()
        prop.t = (cam_pos + s * (target_center - cam_pos) + offset).tolist()
        out.append(prop)
    return out


def _world_geometry(V, F, R_m2w, t_m2w):
    return np.asarray(V, float) @ np.asarray(R_m2w, float).T + np.asarray(t_m2w, float), np.asarray(F)


def visib_fractions(K, width: int, height: int, R_w2c, t_w2c, targets: list, others: list,
                    delta_mm: float) -> list[float]:
    """Each target's visible fraction of its own silhouette inside the image, BOP's depth test.

    ``targets``: ``[(V_world, F)]`` annotated meshes; ``others``: ``[(V_world, F)]`` everything else that
    can hide them. Targets also occlude each other.

    Example: ``visib_fractions(K, 640, 480, R, t, [(V, F)], [(Vo, Fo)], 15.0)``.
    """
    everything = list(targets) + list(others)
    if not others and len(targets) == 1:
        return [1.0]
    R, t = np.asarray(R_w2c, float), np.asarray(t_w2c, float)
    I, zero = np.eye(3), np.zeros(3)
    offset, Vs, Fs = 0, [], []
    for V, F in everything:
        Vs.append(np.asarray(V, float) @ R.T + t)
        Fs.append(np.asarray(F) + offset)
        offset += len(V)
    # Scene parts next to the camera reach behind it: clip them instead of letting the raster drop them.
    V_all, F_all = clip_near(np.concatenate(Vs), np.concatenate(Fs), NEAR_MM)
    scene = rasterize(V_all, F_all, K, I, zero, width, height).depth
    out = []
    for V, F in targets:
        own = rasterize(np.asarray(V, float) @ R.T + t, F, K, I, zero, width, height).depth
        total = int((own > 0).sum())
        visible = visib_mask(own, scene, delta_mm, K=K) & (own > 0)
        out.append(float(visible.sum()) / total if total else 0.0)
    return out


def _scaled_K(K, scale: int):
    Ks = np.asarray(K, float).copy()
    Ks[:2] /= scale
    Ks[0, 2] = (K[0][2] + 0.5) / scale - 0.5
    Ks[1, 2] = (K[1][2] + 0.5) / scale - 0.5
    return Ks


def _in_range(values, lo: float, hi: float) -> bool:
    return all(lo <= v <= hi for v in values)


@dataclass
class Environment:
    """A static 3D scene for planning: its layout (props, lamps, room box), its triangles in world mm and
    support points found by ray casting (``points`` (N,3), ``free_radius`` (N,) flat radius, ``clearance``
    (N,) free height above)."""

    layout: SceneLayout
    vertices: np.ndarray
    faces: np.ndarray
    support_points: np.ndarray
    free_radius: np.ndarray
    clearance: np.ndarray


def find_supports(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, n: int = 12000,
                  min_normal_z: float = 0.95, ring_mm: tuple = (40.0, 80.0, 120.0, 160.0, 200.0)) -> tuple:
    """Support points of a scene by ray casting: points on upward-facing triangles (area weighted) that a
    downward ray reaches first, with the radius of flat free surface around them and the free height above.

    Returns ``(points (M,3), free_radius (M,), clearance (M,))`` in mm.

    Example: ``pts, radius, clearance = find_supports(V, F, np.random.default_rng(0))``.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    up = mesh.face_normals[:, 2] >= min_normal_z
    if not up.any():
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    areas = mesh.area_faces * up
    face = rng.choice(len(faces), size=n, p=areas / areas.sum())
    u, v = rng.uniform(size=(2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    tri = mesh.triangles[face]
    pts = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    caster = mesh.ray
    normals = mesh.face_normals
    up_dist, up_front = _first_hit(caster, normals, pts + [0, 0, 0.5], np.tile([0.0, 0.0, 1.0], (n, 1)))
    # A ray that leaves through a face's back is inside a solid: that point is covered, not a support.
    clearance = np.where(up_front, up_dist, 0.0)
    free_radius = np.zeros(n)
    still = clearance > 0
    for radius in ring_mm:
        flat = np.ones(n, bool)
        for angle in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            probe = pts + [radius * np.cos(angle), radius * np.sin(angle), 0.0]
            down, front = _first_hit(caster, normals, probe + [0, 0, 5.0], np.tile([0.0, 0.0, -1.0], (n, 1)))
            # The probe must also be in free space: an upward ray from it must not leave a solid.
            _, free = _first_hit(caster, normals, probe + [0, 0, 5.0], np.tile([0.0, 0.0, 1.0], (n, 1)))
            flat &= front & free & (np.abs(down - 5.0) < 1.5)
        still &= flat
        free_radius[still] = radius
    keep = free_radius > 0
    return pts[keep], free_radius[keep], clearance[keep]


def _first_hit(caster, normals: np.ndarray, origins: np.ndarray, directions: np.ndarray):
    """Distance to the first hit along each ray (inf where it escapes) and whether that face was hit from
    its front (outside a closed solid); escaping rays count as front."""
    locations, ray_ids, tri_ids = caster.intersects_location(origins, directions, multiple_hits=True)
    dist = np.full(len(origins), np.inf)
    front = np.ones(len(origins), bool)
    if len(ray_ids):
        d = np.einsum("ij,ij->i", locations - origins[ray_ids], directions[ray_ids])
        np.minimum.at(dist, ray_ids, d)
        # Faces hit from behind at the first distance (ties included: an object resting on a table has a
        # face coplanar with the table top) mean the ray starts inside or on a covered spot.
        back = np.einsum("ij,ij->i", normals[tri_ids], directions[ray_ids]) >= 0
        at_first = d <= dist[ray_ids] + 0.01
        front[ray_ids[back & at_first]] = False
    return dist, front


def make_environment(layout: SceneLayout, seed: int, min_normal_z: float, models_by_id=None,
                     vertices=None, faces=None) -> Environment:
    """Planning view of a static scene: triangles (from the layout's props, or given for a .blend) plus supports.

    Example: ``env = make_environment(junkshop_layout(0), 0, 0.95)``.
    """
    if vertices is None:
        mesh = props_mesh(layout.props, models_by_id)
        vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    pts, radius, clearance = find_supports(vertices, faces, frame_rng(seed, 0, SCENE_STREAM),
                                           min_normal_z=min_normal_z)
    inside = np.all((pts >= np.asarray(layout.room_min)) & (pts <= np.asarray(layout.room_max)), axis=1)
    if not inside.any():
        raise SamplingError("scene: ray casting found no flat upward-facing support surface inside the scene")
    return Environment(layout, vertices, faces, pts[inside], radius[inside], clearance[inside])


class FramePlanner:
    """Plans every image of a recipe.

    ``models``: the :class:`synthgen.models.ObjectModel` list; ``hulls``: ``{obj_id: convex-hull vertices (mm,
    model frame)}`` (:func:`synthgen.render.hull_vertices`), which bound each silhouette for the fits-in-image
    and render-region checks;
    ``environment``: the :class:`Environment` of a junkshop or blend scene (:func:`make_environment`), a list
    of them for several procedural interiors, or None for ``scene.kind`` none and tabletop.

    Example: ``FramePlanner(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models}).plan(7).objects``.
    """

    def __init__(self, cfg, models: list, hulls: dict, environment: Environment | None = None):
        self.cfg = cfg
        self.models = {m.obj_id: m for m in models}
        self.hulls = hulls
        # One environment, or several (procedural interiors the pose groups cycle through).
        self.envs = environment if isinstance(environment, (list, tuple)) else [environment]
        self.env = self.envs[0]
        self.K = intrinsics_matrix(cfg.camera)
        self.W, self.H = cfg.camera.width, cfg.camera.height
        # Camera of the 1/CHECK_SCALE visibility checks: (K, width, height).
        self.coarse = (_scaled_K(self.K, CHECK_SCALE), self.W // CHECK_SCALE, self.H // CHECK_SCALE)
        self.quadrants = None
        self._stable = {}
        self.target_pool = self._instance_pool()
        # Texture sets and HDRIs, scanned once (a bad folder fails here, before anything is written).
        self.texture_sets = find_texture_sets(cfg.materials.textures_dir) if cfg.materials.textures_dir else []
        self.hdris = find_hdris(cfg.lights.hdri_dir) if cfg.lights.hdri_dir else []
        self._layout_props = {}
        if len(cfg.views.quadrant_weights):
            groups = -(-cfg.num_images // cfg.pose_groups.size)
            self.quadrants = quadrant_schedule(cfg.seed, list(cfg.views.quadrant_weights), groups)

    # -- shared pieces ------------------------------------------------------------------------------
    def _group(self, index: int) -> int:
        return index // self.cfg.pose_groups.size

    def _views(self) -> int:
        return self.cfg.scene.views_per_scene

    def _arrangement(self, index: int) -> int:
        """What a frame's scene content is drawn for: its arrangement (views_per_scene > 1) or pose group."""
        return index // self._views() if self._views() > 1 else self._group(index)

    def _view_rng(self, rng: np.random.Generator, index: int) -> np.random.Generator:
        """The camera's draws: the arrangement's own stream with one view per scene (as before views existed),
        else the image's view stream, so views of one arrangement differ only in their camera."""
        return rng if self._views() == 1 else frame_rng(self.cfg.seed, index, VIEW_STREAM)

    def _view_info(self, index: int, info: dict) -> dict:
        if self._views() > 1:
            info.update(arrangement=self._arrangement(index), view=index % self._views())
        return info

    def _quadrant(self, index: int):
        return None if self.quadrants is None else int(self.quadrants[self._group(index)])

    def _instance_pool(self) -> list[int]:
        """Every model's obj_id repeated ``scene.instances_per_object`` times (0: as often as
        ``targets_max`` needs); targets are drawn from it without replacement."""
        sc, ids = self.cfg.scene, sorted(self.models)
        per_object = sc.instances_per_object or max(1, -(-sc.targets_max // len(ids)))
        if sc.kind != "none" and sc.targets_min > per_object * len(ids):
            raise SamplingError(f"scene.targets_min={sc.targets_min} needs {sc.targets_min} instances, but the "
                                f"{len(ids)} model(s) allow {per_object * len(ids)} with scene.instances_per_object="
                                f"{per_object}; raise scene.instances_per_object or lower scene.targets_min")
        return [i for i in ids for _ in range(per_object)]

    def _target_count(self, rng: np.random.Generator) -> int:
        sc = self.cfg.scene
        return int(rng.integers(sc.targets_min, min(sc.targets_max, len(self.target_pool)) + 1))

    def _target_ids(self, rng: np.random.Generator, index: int, n: int) -> list[int]:
        pool = self.target_pool
        if self.cfg.objects.selection == "cycle":
            ids = sorted(self.models)
            first = ids[self._group(index) % len(ids)]
            rest = list(pool)
            rest.remove(first)
            return [first] + [int(i) for i in rng.permutation(rest)[: n - 1]]
        return [int(i) for i in rng.permutation(pool)[:n]]

    def _shell_camera(self, rng: np.random.Generator, index: int, look_at):
        """A shell camera around ``look_at`` in the image's quadrant (recorded in ``info``), no fit check."""
        quadrant = self._quadrant(index)
        R_w2c, t_w2c, info = shell_camera(rng, self.cfg.views, look_at, quadrant_azimuths(quadrant))
        if quadrant is not None:
            info["quadrant"] = quadrant
        return R_w2c, t_w2c, info

    def _materials(self, index: int, n: int) -> list[dict]:
        rng = frame_rng(self.cfg.seed, self._arrangement(index), MATERIAL_STREAM)
        return [sample_target_material(rng, self.cfg.materials) for _ in range(n)]

    def _prop_geometry(self, props: list) -> list:
        return [_world_geometry(*prop_local_mesh(p, self.models), p.R, p.t) for p in props]

    def _target_geometry(self, placements: list) -> list:
        return [_world_geometry(self.models[p.obj_id].vertices, self.models[p.obj_id].faces, p.R_m2w, p.t_m2w)
                for p in placements]

    def plan(self, index: int) -> FrameSpec:
        """The complete plan of image ``index``. Example: ``planner.plan(0).to_dict()``."""
        kind = self.cfg.scene.kind
        if kind == "none":
            spec = self._plan_floating(index)
        elif kind == "tabletop":
            spec = self._plan_tabletop(index)
        else:
            spec = self._perturbed(self._plan_interior(index), index)
        for placement, material in zip(spec.objects, self._materials(index, len(spec.objects))):
            placement.material = material
        self._dress(spec, index)
        return spec

    def _dress(self, spec: FrameSpec, index: int) -> None:
        """Texture sets of the frame's primitive props (and of its junkshop interior's) and its HDRI world."""
        if not self.texture_sets and not self.hdris:
            return
        rng = frame_rng(self.cfg.seed, self._arrangement(index), TEXTURE_STREAM)
        if self.texture_sets:
            spec.props = textured(spec.props, draw_textures(rng, spec.props, self.texture_sets))
            if self.cfg.scene.kind == "junkshop":
                if spec.layout not in self._layout_props:
                    self._layout_props[spec.layout] = [p.to_dict() for p in self.envs[spec.layout].layout.props]
                spec.layout_textures = draw_textures(rng, self._layout_props[spec.layout], self.texture_sets)
        if self.hdris:
            spec.world = draw_world(rng, self.hdris, spec.ambient)

    # -- floating target over a 2D background ---------------------------------------------------------
    def _plan_floating(self, index: int) -> FrameSpec:
        cfg = self.cfg
        group = self._group(index)
        quadrant = self._quadrant(index)
        chosen = None
        if cfg.objects.selection == "cycle":
            chosen = self._target_ids(frame_rng(cfg.seed, group, PROPS_STREAM), index, 1)[0]
        spec = plan_frame(cfg, self.models, self.hulls, index, obj_id=chosen, quadrant=quadrant)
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
            cfg, self.models, self.hulls, group * cfg.pose_groups.size, obj_id=chosen, quadrant=quadrant)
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
            if not _in_range(coarse, o.visib_min - COARSE_SLACK, o.visib_max + COARSE_SLACK):
                continue
            visib = visib_fractions(self.K, self.W, self.H, R_w2c, t_w2c, target, others, cfg.output.visib_delta_mm)
            if _in_range(visib, o.visib_min, o.visib_max):
                break
        else:
            raise SamplingError(f"occluders.max_tries={o.max_tries}: no occluder placement gave a visib_fract in "
                                f"[occluders.visib_min={o.visib_min}, occluders.visib_max={o.visib_max}] "
                                f"(last {coarse[0]:.2f}); widen the range or change occluders.size_min/max")
        spec.props = [p.to_dict() for p in distractors + occluders]
        spec.view_info["planned_visib_fract"] = visib
        spec.view_info["occluder_tries"] = attempt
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

    # -- tabletop clutter settled by physics ---------------------------------------------------------
    def _plan_tabletop(self, index: int) -> FrameSpec:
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

    def _camera_spec(self, index, rng, look_at, placements, props, static, R_w2c=None, t_w2c=None,
                     info=None, view_rng=None) -> FrameSpec:
        """The frame's spec around a chosen (or, without ``R_w2c``, a fresh shell) camera: lights, ambient and
        background from the arrangement's ``rng``, camera and render seed from ``view_rng`` (default ``rng``)."""
        cfg = self.cfg
        view_rng = rng if view_rng is None else view_rng
        if R_w2c is None:
            R_w2c, t_w2c, info = self._shell_camera(view_rng, index, look_at)
        lights = sample_lights(rng, cfg.lights, look_at)
        return FrameSpec(
            index=index, shard=index // cfg.frames_per_shard, im_id=index % cfg.frames_per_shard,
            K=self.K.tolist(), width=self.W, height=self.H, R_w2c=np.asarray(R_w2c).tolist(),
            t_w2c=np.asarray(t_w2c).tolist(), objects=placements, lights=lights,
            ambient=float(rng.uniform(cfg.lights.ambient_min, cfg.lights.ambient_max)),
            background_rgb=rng.uniform(cfg.backgrounds.color_min, cfg.backgrounds.color_max, 3).tolist(),
            region=None, render_seed=int(view_rng.integers(0, 2**31 - 1)), view_info=self._view_info(index, info),
            background_index=self._group(index) * cfg.pose_groups.size,
            props=[p.to_dict() for p in static + props])

    # -- targets on the support surfaces of a 3D interior ------------------------------------------------
    def _plan_interior(self, index: int) -> FrameSpec:
        arrangement = self._arrangement(index)
        layout = arrangement % len(self.envs)
        self.env = self.envs[layout]  # the helpers below plan inside this frame's interior
        cfg = self.cfg
        rng = frame_rng(cfg.seed, arrangement, PROPS_STREAM)
        n = self._target_count(rng)
        ids = self._target_ids(rng, index, n)
        placements = self._place_on_supports(rng, ids)
        targets = self._target_geometry(placements)
        first = targets[0][0]
        center = 0.5 * (first.min(axis=0) + first.max(axis=0))
        fixed = None
        if self._views() > 1 and cfg.occluders.count_max > 0 and index % self._views():
            # The arrangement's occluders are drawn for its first view and stay where they are in the others.
            first_view = arrangement * self._views()
            fixed = self._interior_camera(self._view_rng(rng, first_view), first_view, center, placements, targets)[3]
        view_rng = self._view_rng(rng, index)
        R_w2c, t_w2c, info, occluders = self._interior_camera(view_rng, index, center, placements, targets, fixed)
        if self._views() == 1:  # the views of an arrangement all hold its objects, seen or not (as BOP PBR)
            placements = self._seen_targets(placements, targets, occluders, R_w2c, t_w2c)
        spec = self._camera_spec(index, rng, center, placements, occluders, [], R_w2c=R_w2c, t_w2c=t_w2c, info=info,
                                 view_rng=view_rng)
        spec.layout = layout
        return spec

    def _seen_targets(self, placements, targets, occluders, R_w2c, t_w2c):
        """The first target and those further targets the camera sees at least ``SECONDARY_MIN_VISIB`` of
        (a target hidden behind furniture is left out of the frame rather than annotated unseen)."""
        if len(placements) == 1:
            return placements
        others = [(self.env.vertices, self.env.faces)] + self._prop_geometry(occluders)
        visib = visib_fractions(*self.coarse, R_w2c, t_w2c, targets, _near_part(others, R_w2c, t_w2c, np.concatenate(
                                    [V for V, _ in targets])), self.cfg.output.visib_delta_mm)
        return [placements[0]] + [p for p, v in zip(placements[1:], visib[1:]) if v >= SECONDARY_MIN_VISIB]

    def _perturbed(self, spec: FrameSpec, index: int) -> FrameSpec:
        """Pose-group member: the first target moved by a small motion about its centre, all else kept."""
        size = self.cfg.pose_groups.size
        if size == 1:
            return spec
        group, member = divmod(index, size)
        spec.pose_group = {"id": group, "member": member, "size": size, "rotation_deg": 0.0,
                           "translation_mm": [0.0, 0.0, 0.0]}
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
            spec.pose_group.update(rotation_deg=angle, translation_mm=move.tolist())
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

    def _place_on_supports(self, rng: np.random.Generator, ids: list) -> list:
        env, placements, taken = self.env, [], []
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

    def _interior_camera(self, rng, index, center, placements, targets, fixed_occluders=None):
        cfg, env = self.cfg, self.env
        lo, hi = np.asarray(env.layout.room_min) + 100.0, np.asarray(env.layout.room_max) - 100.0
        Ks, w, h = self.coarse
        need = max(cfg.occluders.visib_min, 0.3)
        for attempt in range(1, cfg.views.max_tries + 1):
            R_w2c, t_w2c, info = self._shell_camera(rng, index, center)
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
                info.update(tries=attempt, planned_visib_fract=visib)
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
            return (fixed, v) if _in_range(v, max(o.visib_min, 0.05), o.visib_max) else (None, v)
        V0 = target[0]
        center = 0.5 * (V0.min(0) + V0.max(0))
        diameter = float(np.linalg.norm(V0.max(0) - V0.min(0)))
        for _ in range(o.max_tries):
            occluders = sample_occluders(rng, o, cam, center, diameter, R_w2c)
            v = visib_fractions(Ks, w, h, R_w2c, t_w2c, [target], others + self._prop_geometry(occluders),
                                self.cfg.output.visib_delta_mm)
            if _in_range(v, max(o.visib_min, 0.05), o.visib_max):
                return occluders, v
        return None, visib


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
