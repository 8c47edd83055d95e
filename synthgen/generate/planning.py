"""Frame planning that every scene kind shares: clutter, occluders, materials, quadrants, 3D supports.

Pure numpy/trimesh. :class:`ScenePlanner` turns ``(recipe, index)`` into a :class:`FrameSpec`; each scene
kind of :mod:`synthgen.blender_scenes` subclasses it with its own :meth:`ScenePlanner.plan_scene`. Every
random draw comes from :func:`frame_rng` streams of the image (or of its pose group), so the plan of
an image never depends on which worker renders it or on the other images; the streams are numbered here,
one table for all kinds.

Occlusion control works on our own z-buffer (:mod:`synthgen.raster`): the targets are rasterised
alone and together with every prop, and BOP's visibility test (depth difference <= delta) gives each
target's visib_fract before anything is rendered; occluders are re-drawn until it is in range.

Example (a recipe without a 3D interior; see :func:`synthgen.generate.render.split_jobs` for one with)::

    hulls = {m.obj_id: hull_vertices(m.vertices) for m in models}  # synthgen.generate.render.hull_vertices
    planner = frame_planner(cfg, models, hulls)                   # synthgen.blender_scenes.frame_planner
    spec = planner.plan(0)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from synthgen.dataset.gt_info import visib_mask
from synthgen.generate.props import Prop, SceneLayout, bounding_radius, prop_local_mesh, props_mesh, random_material, \
    random_primitive, random_rotation
from synthgen.raster import clip_near, rasterize
from synthgen.generate.sampling import FrameSpec, MaterialJitter, SamplingError, ViewInfo, frame_rng, intrinsics_matrix, \
    quadrant_azimuths, sample_lights, shell_camera
from synthgen.dataset.shards import frame_position
from synthgen.generate.textures import draw_textures, draw_world, find_hdris, find_texture_sets, textured
from synthgen.generate.view_source import load_view_source

PROPS_STREAM = 3
OCCLUDER_STREAM = 4
MATERIAL_STREAM = 5
SCENE_STREAM = 6
QUADRANT_STREAM = 7
TEXTURE_STREAM = 8  # texture sets and HDRI world: its own stream, so recipes without them keep their frames
VIEW_STREAM = 9
DROP_STREAM = 10  # seed of a physics arrangement's re-drops (its targets left the support)
NEAR_MM = 10.0  # Blender's clip_start (camera.clip_start = 0.01 m)
CHECK_SCALE = 4  # visibility checks of 3D scenes run at 1/CHECK_SCALE resolution
# Hits per support ray: the first, and the faces just behind it that tie with it (coplanar faces of a prop resting
# on a table top). Farther hits cannot change the first distance or its facing, and following a downward ray
# through every layer of a cluttered room took 20 casts.
TIE_HITS = 3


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


def sample_target_material(rng: np.random.Generator, materials) -> MaterialJitter:
    """Per-instance material jitter (hue shift, saturation/value factors, roughness, specular).

    Example: ``sample_target_material(rng, cfg.materials)``.
    """
    m = materials
    return MaterialJitter(hue_shift=float(rng.uniform(-m.hue_jitter, m.hue_jitter)),
                          saturation=float(1.0 + rng.uniform(-m.saturation_jitter, m.saturation_jitter)),
                          value=float(1.0 + rng.uniform(-m.value_jitter, m.value_jitter)),
                          roughness=float(rng.uniform(m.roughness_min, m.roughness_max)),
                          specular=float(rng.uniform(m.specular_min, m.specular_max)))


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


def all_in_range(values, lo: float, hi: float) -> bool:
    """Whether every value lies in ``[lo, hi]``. Example: ``all_in_range([0.4, 0.6], 0.3, 0.7)``."""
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
    still = np.flatnonzero(clearance > 0)
    # Each ray's hits are independent of the other rays, so only points still flat at every probe so far are
    # probed further: the result is that of probing all of them.
    for radius in ring_mm:
        for angle in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            if not len(still):
                break
            probe = pts[still] + [radius * np.cos(angle), radius * np.sin(angle), 5.0]
            # A downward ray from the probe must land 5 mm below it, and an upward one must not leave a solid (the
            # probe is in free space): both in one cast.
            k = len(still)
            dist, front = _first_hit(caster, normals, np.concatenate([probe, probe]),
                                     np.repeat([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], k, axis=0))
            still = still[front[:k] & front[k:] & (np.abs(dist[:k] - 5.0) < 1.5)]
        free_radius[still] = radius
    keep = free_radius > 0
    return pts[keep], free_radius[keep], clearance[keep]


def _first_hit(caster, normals: np.ndarray, origins: np.ndarray, directions: np.ndarray):
    """Distance to the first hit along each ray (inf where it escapes) and whether that face was hit from
    its front (outside a closed solid); escaping rays count as front."""
    tri_ids, ray_ids, locations = caster.intersects_id(origins, directions, multiple_hits=True, max_hits=TIE_HITS,
                                                       return_locations=True)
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


class ScenePlanner(ABC):
    """Plans every image of a recipe: the pieces all scene kinds share, and :meth:`plan`, which dresses
    the frame a kind's :meth:`plan_scene` lays out (target materials, texture sets, HDRI world).

    Each kind of :mod:`synthgen.blender_scenes` subclasses it. ``models``: the
    :class:`synthgen.models.ObjectModel` list; ``hulls``: ``{obj_id: convex-hull vertices (mm, model frame)}``
    (:func:`synthgen.generate.render.hull_vertices`), which bound each silhouette for the fits-in-image and
    render-region checks; ``environment``: what the kind's ``environment`` built (an :class:`Environment`, a
    list of them, or None).

    Example: ``frame_planner(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models}).plan(7).objects``
    (:func:`synthgen.blender_scenes.frame_planner` picks the recipe's kind).

    ``views_in_target_frame``: with ``views.source``, views are drawn in the first target's model frame, as
    its pose is when the camera is chosen; a kind whose targets move afterwards (physics) sets it False and
    its views are drawn in the world frame around the look-at point.
    """

    views_in_target_frame = True

    def __init__(self, cfg, models: list, hulls: dict, environment=None):
        self.cfg = cfg
        self.models = {m.obj_id: m for m in models}
        self.hulls = hulls
        self.K = intrinsics_matrix(cfg.camera)
        self.W, self.H = cfg.camera.width, cfg.camera.height
        # Camera of the 1/CHECK_SCALE visibility checks: (K, width, height).
        self.coarse = (_scaled_K(self.K, CHECK_SCALE), self.W // CHECK_SCALE, self.H // CHECK_SCALE)
        self.quadrants = None
        self.target_pool = self._instance_pool()
        # Texture sets and HDRIs, scanned once (a bad folder fails here, before anything is written).
        self.texture_sets = find_texture_sets(cfg.materials.textures_dir) if cfg.materials.textures_dir else []
        self.hdris = find_hdris(cfg.lights.hdri_dir) if cfg.lights.hdri_dir else []
        # Per-object view densities of views.source (a bad source fails here, before anything is written).
        self.view_source = load_view_source(cfg.views, sorted(self.models))
        if len(cfg.views.quadrant_weights):
            groups = -(-cfg.num_images // cfg.pose_groups.size)
            self.quadrants = quadrant_schedule(cfg.seed, list(cfg.views.quadrant_weights), groups)

    @abstractmethod
    def plan_scene(self, index: int) -> FrameSpec:
        """The kind's layout of image ``index``: targets, props, camera and lights, before :meth:`plan`
        dresses it. Example: ``planner.plan_scene(0).objects``."""

    def blender_setup(self) -> dict:
        """What the kind's Blender builder needs to build the scene these frames are planned in, as JSON
        (it travels as :attr:`synthgen.generate.worker_setup.WorkerSetup.builder_setup`); nothing by default.

        Example: ``json.dumps(planner.blender_setup())``."""
        return {}

    def _texture_static(self, spec: FrameSpec, rng: np.random.Generator) -> None:
        """Texture sets of the kind's static scene props, drawn from the frame's texture ``rng`` after the
        frame's own props (default: a kind without static textured props draws nothing)."""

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

    def _view_info(self, index: int, info: ViewInfo) -> ViewInfo:
        if self._views() > 1:
            info.arrangement, info.view = self._arrangement(index), index % self._views()
        return info

    def _quadrant(self, index: int):
        return None if self.quadrants is None else int(self.quadrants[self._group(index)])

    def _instance_pool(self) -> list[int]:
        """Every model's obj_id repeated ``scene.instances_per_object`` times (0: as often as
        ``targets_max`` needs); targets are drawn from it without replacement."""
        sc, ids = self.cfg.scene, sorted(self.models)
        per_object = sc.instances_per_object or max(1, -(-sc.targets_max // len(ids)))
        if sc.targets_min > per_object * len(ids):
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

    def _target_views(self, first, look_at):
        """The views of ``views.source`` for the frame's first target (an ObjectPlacement); None without one."""
        if self.view_source is None or first is None:
            return None
        if self.views_in_target_frame:
            return self.view_source.of(first.obj_id, first.R_m2w, first.t_m2w)
        return self.view_source.of(first.obj_id, np.eye(3), look_at)

    def _shell_camera(self, rng: np.random.Generator, index: int, look_at, first=None):
        """A shell camera around ``look_at`` in the image's quadrant (recorded in ``info``), no fit check;
        with ``views.source``, a view drawn from the real poses of ``first`` (the first target's placement)."""
        quadrant = self._quadrant(index)
        R_w2c, t_w2c, info = shell_camera(rng, self.cfg.views, look_at, quadrant_azimuths(quadrant),
                                          self._target_views(first, look_at))
        if quadrant is not None:
            info.quadrant = quadrant
        return R_w2c, t_w2c, info

    def _materials(self, index: int, n: int) -> list[MaterialJitter]:
        rng = frame_rng(self.cfg.seed, self._arrangement(index), MATERIAL_STREAM)
        return [sample_target_material(rng, self.cfg.materials) for _ in range(n)]

    def _prop_geometry(self, props: list) -> list:
        return [_world_geometry(*prop_local_mesh(p, self.models), p.R, p.t) for p in props]

    def _target_geometry(self, placements: list) -> list:
        return [_world_geometry(self.models[p.obj_id].vertices, self.models[p.obj_id].faces, p.R_m2w, p.t_m2w)
                for p in placements]

    def plan(self, index: int) -> FrameSpec:
        """The complete plan of image ``index``. Example: ``planner.plan(0).to_dict()``."""
        spec = self.plan_scene(index)
        for placement, material in zip(spec.objects, self._materials(index, len(spec.objects))):
            placement.material = material
        self._dress(spec, index)
        return spec

    def _dress(self, spec: FrameSpec, index: int) -> None:
        """Texture sets of the frame's primitive props (and of the kind's static scene) and its HDRI world."""
        if not self.texture_sets and not self.hdris:
            return
        rng = frame_rng(self.cfg.seed, self._arrangement(index), TEXTURE_STREAM)
        if self.texture_sets:
            spec.props = textured(spec.props, draw_textures(rng, spec.props, self.texture_sets))
            self._texture_static(spec, rng)
        if self.hdris:
            spec.world = draw_world(rng, self.hdris, spec.ambient)

    def _camera_spec(self, index, rng, look_at, placements, props, static, R_w2c=None, t_w2c=None,
                     info=None, view_rng=None) -> FrameSpec:
        """The frame's spec around a chosen (or, without ``R_w2c``, a fresh shell) camera: lights, ambient and
        background from the arrangement's ``rng``, camera and render seed from ``view_rng`` (default ``rng``)."""
        cfg = self.cfg
        view_rng = rng if view_rng is None else view_rng
        if R_w2c is None:
            R_w2c, t_w2c, info = self._shell_camera(view_rng, index, look_at, placements[0] if placements else None)
        lights = sample_lights(rng, cfg.lights, look_at)
        shard, im_id = frame_position(index, cfg.frames_per_shard)
        return FrameSpec(
            index=index, shard=shard, im_id=im_id,
            K=self.K.tolist(), width=self.W, height=self.H, R_w2c=np.asarray(R_w2c).tolist(),
            t_w2c=np.asarray(t_w2c).tolist(), objects=placements, lights=lights,
            ambient=float(rng.uniform(cfg.lights.ambient_min, cfg.lights.ambient_max)),
            background_rgb=rng.uniform(cfg.backgrounds.color_min, cfg.backgrounds.color_max, 3).tolist(),
            region=None, render_seed=int(view_rng.integers(0, 2**31 - 1)), view_info=self._view_info(index, info),
            background_index=self._group(index) * cfg.pose_groups.size,
            props=static + props)
