"""Camera, light and background sampling, and the per-image frame plan (pure numpy, no bpy).

Every image is a pure function of ``(seed, image index)``: :func:`frame_rng` seeds a fresh generator
from both, so any image can be regenerated alone and the dataset does not depend on how images are
split across workers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from synthgen.errors import SynthgenError
from synthgen.geometry import project_points, rotation_about_axis, view_pose
from synthgen.generate.lights import LightSpec
from synthgen.generate.props import Prop
from synthgen.dataset.shards import frame_position


class SamplingError(SynthgenError, RuntimeError):
    """The sampler could not satisfy the recipe's constraints (e.g. object never fits in the image)."""


def frame_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """Independent generator for image ``index`` of a dataset with ``seed`` (``stream`` separates uses).

    Example: ``rng = frame_rng(0, 17)``.
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


def intrinsics_matrix(camera) -> np.ndarray:
    """3x3 K from a ``camera`` config section (fx, fy, cx, cy).

    Example: ``K = intrinsics_matrix(cfg.camera)``.
    """
    return np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])


def sample_directions(rng: np.random.Generator, n: int, elevation_min: float, elevation_max: float,
                      azimuth_min: float = 0.0, azimuth_max: float = 360.0,
                      mode: str = "uniform_area") -> np.ndarray:
    """Unit view directions (object centre to camera), (n, 3), within elevation/azimuth limits in degrees.

    ``uniform_area`` is uniform over the sphere zone (z = sin(elevation) is uniform), so views do not
    bunch at the pole; ``uniform_elevation`` draws the elevation angle uniformly.

    Example: ``d = sample_directions(np.random.default_rng(0), 1000, 0, 90)``.
    """
    az = np.deg2rad(rng.uniform(azimuth_min, azimuth_max, n))
    el_lo, el_hi = np.deg2rad(elevation_min), np.deg2rad(elevation_max)
    if mode == "uniform_area":
        z = rng.uniform(np.sin(el_lo), np.sin(el_hi), n)
    elif mode == "uniform_elevation":
        z = np.sin(rng.uniform(el_lo, el_hi, n))
    else:
        raise ValueError(f"unknown direction sampling mode '{mode}'")
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def sample_radius(rng: np.random.Generator, r_min: float, r_max: float, mode: str = "uniform") -> float:
    """Camera distance in [r_min, r_max]: uniform in distance, or uniform in shell volume (``volume``).

    Example: ``sample_radius(rng, 600, 1100)``.
    """
    u = rng.uniform()
    if mode == "volume":
        return float((r_min**3 + u * (r_max**3 - r_min**3)) ** (1.0 / 3.0))
    return float(r_min + u * (r_max - r_min))


def projected_bbox(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Axis-aligned bbox ``(xmin, ymin, xmax, ymax)`` in pixels of projected points; None if any is behind.

    Example: ``projected_bbox(hull_pts, K, R_m2c, t_m2c)``.
    """
    uv, z = project_points(points, K, R, t)
    if np.any(z <= 1e-6):
        return None
    return (*uv.min(axis=0), *uv.max(axis=0))


def fits_in_image(bbox, width: int, height: int, margin: float) -> bool:
    """True when ``bbox`` lies inside the image shrunk by ``margin`` pixels on each side.

    Example: ``fits_in_image((10, 10, 50, 50), 640, 480, 8)``.
    """
    if bbox is None:
        return False
    x0, y0, x1, y1 = bbox
    return x0 >= margin - 0.5 and y0 >= margin - 0.5 and x1 <= width - 0.5 - margin and y1 <= height - 0.5 - margin


def quadrant_azimuths(quadrant: int | None):
    """Azimuth range ``(lo, hi)`` in degrees of x/y quadrant 0..3 (x+y+, x-y+, x-y-, x+y-), None for no quadrant.

    Example: ``quadrant_azimuths(1)  # (90.0, 180.0)``.
    """
    return None if quadrant is None else (90.0 * quadrant, 90.0 * quadrant + 90.0)


@dataclass
class ViewInfo:
    """How a frame's camera was drawn: shell distance (mm), elevation/azimuth/in-plane angles (deg), and what
    the planner recorded about it (None: not recorded, left out of the frame's JSON and sidecar ``view``).

    ``tries``: cameras drawn until one fitted; ``quadrant``: the x/y quadrant the azimuth was drawn in;
    ``source_obj_id``: the object whose real poses (``views.source``) distance, elevation, azimuth and
    in-plane angle were drawn from (then they are the camera's view in that target's model frame);
    ``planned_visib_fract``/``occluder_tries``: the targets' visib_fract the occluders were drawn for and how
    many draws that took; ``arrangement``/``view``: which arrangement it shows and its view of it
    (``scene.views_per_scene`` > 1).
    """

    distance: float
    elevation: float
    azimuth: float
    inplane: float
    tries: int | None = None
    quadrant: int | None = None
    planned_visib_fract: list[float] | None = None
    occluder_tries: int | None = None
    arrangement: int | None = None
    view: int | None = None
    source_obj_id: int | None = None


def record_dict(record) -> dict:
    """A nested record of a :class:`FrameSpec` (:class:`ViewInfo`, :class:`PoseGroupInfo`, :class:`WorldLight`,
    :class:`SupportRule`, :class:`MaterialJitter`) as a JSON-ready dict of its fields that are set (not None);
    ``{}`` for None (unset).

    Example: ``record_dict(spec.world)  # {} without lights.hdri_dir``.
    """
    return {} if record is None else {k: v for k, v in asdict(record).items() if v is not None}


def from_record_dict(cls, data: dict | None):
    """Inverse of :func:`record_dict`: a ``cls`` from its dict, None for ``{}`` (or None).

    Example: ``from_record_dict(WorldLight, {})  # None``.
    """
    return cls(**data) if data else None


def shell_camera(rng: np.random.Generator, views, target=(0.0, 0.0, 0.0), azimuth_range=None, source=None):
    """One camera drawn on the shell around ``target`` (no fit check): ``(R_w2c, t_w2c, info)``.

    The camera looks at ``target`` plus a random offset (``views.lookat_jitter_mm``) and is rolled by a
    random in-plane angle (``views.inplane_rot_max``); ``azimuth_range`` overrides the views' azimuths.
    ``info`` is the :class:`ViewInfo` of distance, elevation, azimuth and in-plane angle. With ``source``
    (a :class:`synthgen.generate.view_source.TargetViews`, from ``views.source``) the view is drawn from a
    real split's poses of one target instead, around that target's model origin
    (:meth:`~synthgen.generate.view_source.TargetViews.camera`).

    Example: ``R, t, info = shell_camera(rng, cfg.views, [0, 0, 0])``.
    """
    if source is not None:
        return source.camera(rng, views, azimuth_range)
    target = np.asarray(target, float)
    az_lo, az_hi = azimuth_range or (views.azimuth_min, views.azimuth_max)
    direction = sample_directions(rng, 1, views.elevation_min, views.elevation_max, az_lo, az_hi,
                                  views.direction_sampling)[0]
    radius = sample_radius(rng, views.r_min, views.r_max, views.radius_sampling)
    jitter = rng.uniform(-1.0, 1.0, 3) * views.lookat_jitter_mm
    inplane = rng.uniform(-views.inplane_rot_max, views.inplane_rot_max)
    R_w2c, t_w2c = view_pose(radius, direction, inplane, target, target + jitter)
    info = ViewInfo(distance=radius, elevation=float(np.rad2deg(np.arcsin(np.clip(direction[2], -1, 1)))),
                    azimuth=float(np.rad2deg(np.arctan2(direction[1], direction[0])) % 360.0), inplane=float(inplane))
    return R_w2c, t_w2c, info


def sample_camera_pose(rng: np.random.Generator, views, K: np.ndarray, width: int, height: int,
                       model_points: np.ndarray, target=(0.0, 0.0, 0.0), azimuth_range=None, source=None):
    """Sample a world-to-camera pose ``(R_w2c, t_w2c, info)`` on the shell around ``target``.

    Cameras are drawn with :func:`shell_camera` (``source``: from a real split's poses) until the
    projection of ``model_points`` (object at ``target``, world = object frame) lies inside the image
    with ``views.margin_px``. ``info`` (a :class:`ViewInfo`) also records the number of tries.

    Example: ``R, t, info = sample_camera_pose(rng, cfg.views, K, 640, 480, hull_vertices)``.
    """
    target = np.asarray(target, float)
    for attempt in range(1, views.max_tries + 1):
        R_w2c, t_w2c, info = shell_camera(rng, views, target, azimuth_range, source)
        bbox = projected_bbox(model_points + target, K, R_w2c, t_w2c)
        if fits_in_image(bbox, width, height, views.margin_px):
            info.tries = attempt
            return R_w2c, t_w2c, info
    raise SamplingError(
        f"views.max_tries={views.max_tries}: the object never fitted in the {width}x{height} image with "
        f"views.margin_px={views.margin_px}; increase views.r_min or reduce views.lookat_jitter_mm")


@dataclass
class MaterialJitter:
    """Per-instance material jitter of a target: hue shift, saturation/value factors, roughness and specular."""

    hue_shift: float = 0.0
    saturation: float = 1.0
    value: float = 1.0
    roughness: float = 0.6
    specular: float = 0.5


@dataclass
class ObjectPlacement:
    """One annotated object instance: which model, its model-to-world pose (mm) and its material jitter (None: none)."""

    obj_id: int
    R_m2w: list
    t_m2w: list
    material: MaterialJitter | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (no jitter: ``"material": {}``). Example: ``json.dumps(placement.to_dict())``."""
        return {**asdict(self), "material": record_dict(self.material)}

    @classmethod
    def from_dict(cls, data: dict) -> "ObjectPlacement":
        """Inverse of :meth:`to_dict`. Example: ``ObjectPlacement.from_dict({"obj_id": 1, "R_m2w": R, "t_m2w": t})``."""
        return cls(**{**data, "material": from_record_dict(MaterialJitter, data.get("material"))})


@dataclass
class PoseGroupInfo:
    """A frame's place in its pose group (``id``, ``member`` 0 the reference view, ``size``) and the member's motion."""

    id: int
    member: int
    size: int
    rotation_deg: float = 0.0
    translation_mm: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class SupportRule:
    """Where a physics frame's targets must come to rest, and what settling them took: the frame's sidecar
    ``support`` (:class:`synthgen.dataset.sidecar.SupportLabels` gives the rule and what each field means).
    The planner sets the rule; the worker that settles the frame records ``drops`` and ``off_support``.
    """

    top: list
    z_mm: float
    margin_mm: float
    drop_radius_mm: float
    max_drops: int
    seed: int
    drops: int = 0
    off_support: int = 0


@dataclass
class WorldLight:
    """The frame's HDRI world light (``lights.hdri_dir``): the map (relative to the folder), its z rotation, strength."""

    hdri: str
    rotation_deg: float
    strength: float


@dataclass
class FrameSpec:
    """Everything a renderer needs for one image; plain lists and dataclasses, so it travels as JSON to the worker.

    ``pose_group`` is None outside pose groups, ``world`` None for the uniform world (no ``lights.hdri_dir``).
    """

    index: int
    shard: int
    im_id: int
    K: list
    width: int
    height: int
    R_w2c: list
    t_w2c: list
    objects: list[ObjectPlacement] = field(default_factory=list)
    lights: list[LightSpec] = field(default_factory=list)
    ambient: float = 0.5
    background_rgb: list = field(default_factory=lambda: [0.5, 0.5, 0.5])
    region: list | None = None
    render_seed: int = 0
    view_info: ViewInfo | None = None
    background_index: int = -1
    pose_group: PoseGroupInfo | None = None
    props: list[Prop] = field(default_factory=list)
    physics: bool = False
    layout: int = 0
    layout_textures: list[str] = field(default_factory=list)  # texture set per prop of the layout ("" none)
    world: WorldLight | None = None
    support: SupportRule | None = None  # physics frames: the support the targets must stay on

    def to_dict(self) -> dict:
        """JSON-ready dict; an unset ``view_info``, ``pose_group``, ``world``, ``support`` or ``material`` is ``{}``,
        and ``view_info`` holds only what was recorded. Example: ``json.dumps(spec.to_dict())``."""
        data = asdict(self)
        data.update(objects=[o.to_dict() for o in self.objects], view_info=record_dict(self.view_info),
                    pose_group=record_dict(self.pose_group), world=record_dict(self.world),
                    support=record_dict(self.support))
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "FrameSpec":
        """Inverse of :meth:`to_dict`, nested dataclasses rebuilt. Example: ``FrameSpec.from_dict(json.loads(line))``."""
        data = dict(data)
        data["objects"] = [ObjectPlacement.from_dict(o) for o in data.get("objects", [])]
        data["lights"] = [LightSpec(**l) for l in data.get("lights", [])]
        data["props"] = [Prop.from_dict(p) for p in data.get("props", [])]
        for key, record in (("view_info", ViewInfo), ("pose_group", PoseGroupInfo), ("world", WorldLight),
                            ("support", SupportRule)):
            data[key] = from_record_dict(record, data.get(key))
        return cls(**data)


def _uniform_or_fixed(rng: np.random.Generator, low: float, high: float) -> float:
    """A uniform draw, or ``low`` without touching ``rng`` when the range is a single value (so recipes
    that do not randomise a quantity keep the random stream, and their datasets, of earlier versions)."""
    return float(low) if low == high else float(rng.uniform(low, high))


def sample_lights(rng: np.random.Generator, lights, target=(0.0, 0.0, 0.0)) -> list[LightSpec]:
    """Random lights (kinds from ``lights.types``) on the upper hemisphere around ``target``, facing it.

    Example: ``sample_lights(rng, cfg.lights)``.
    """
    n = int(rng.integers(lights.count_min, lights.count_max + 1))
    dirs = sample_directions(rng, n, 10.0, 90.0)
    types = list(lights.types)
    out = []
    for d in dirs:
        dist = rng.uniform(lights.distance_min, lights.distance_max)
        tint = 1.0 - lights.tint * rng.uniform(size=3)
        kind = types[int(rng.integers(len(types)))] if len(types) > 1 else types[0]
        out.append(LightSpec(position=(np.asarray(target) + dist * d).tolist(),
                             energy=float(rng.uniform(lights.energy_min, lights.energy_max)),
                             color=(tint / tint.max()).tolist(), kind=kind,
                             size=_uniform_or_fixed(rng, lights.size_min, lights.size_max),
                             aim=np.asarray(target, float).tolist()))
    return out


def render_region(points: np.ndarray, K, R, t, width: int, height: int, margin: int):
    """Integer pixel box ``[x0, y0, x1, y1)`` around the projected points plus ``margin``, clipped to the image.

    Example: ``render_region(hull_pts, K, R, t, 640, 480, 16)``.
    """
    bbox = projected_bbox(points, K, R, t)
    if bbox is None:
        return [0, 0, width, height]
    x0, y0, x1, y1 = bbox
    return [int(max(0, np.floor(x0 + 0.5) - margin)), int(max(0, np.floor(y0 + 0.5) - margin)),
            int(min(width, np.floor(x1 + 0.5) + 1 + margin)), int(min(height, np.floor(y1 + 0.5) + 1 + margin))]


PERTURB_STREAM = 2  # frame_rng stream of pose-group perturbations


def random_small_motion(rng: np.random.Generator, max_rotation_deg: float, max_translation_mm: float):
    """Rotation about a uniformly random axis by an angle in [0, max] and a translation uniform in a ball.

    Returns ``(R, t, angle_deg)``. Example: ``R, t, a = random_small_motion(rng, 3.0, 30.0)``.
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = float(rng.uniform(0.0, max_rotation_deg))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    t = direction * max_translation_mm * rng.uniform() ** (1.0 / 3.0)
    return rotation_about_axis(axis, np.deg2rad(angle)), t, angle


def perturb_in_view(rng: np.random.Generator, groups, views, K, width: int, height: int, pts, R_w2c, t_w2c):
    """A pose-group perturbation ``(R_m2w, t_m2w, angle_deg)`` of an object at the world origin that keeps
    its projection inside the image with ``views.margin_px`` (re-drawn up to ``views.max_tries``).

    Example: ``R, t, angle = perturb_in_view(rng, cfg.pose_groups, cfg.views, K, 640, 480, hull, R_w2c, t_w2c)``.
    """
    for _ in range(views.max_tries):
        R, t, angle = random_small_motion(rng, groups.max_rotation_deg, groups.max_translation_mm)
        R_m2c, t_m2c = R_w2c @ R, R_w2c @ t + t_w2c
        if fits_in_image(projected_bbox(pts, K, R_m2c, t_m2c), width, height, views.margin_px):
            return R, t, angle
    raise SamplingError(f"pose_groups: no perturbation within pose_groups.max_translation_mm="
                        f"{groups.max_translation_mm} kept the object inside the image; raise views.margin_px")


def plan_frame(cfg, models_by_id: dict, hull_points: dict, index: int, obj_id: int | None = None,
               quadrant: int | None = None, source=None) -> FrameSpec:
    """The full plan of image ``index``: object choice, camera pose, lights, background, render region.

    ``models_by_id`` maps obj_id to models (only their ids are used here); ``hull_points`` maps obj_id to
    the convex-hull vertices (mm) used for fitting and the render region. Single-object scenes: the
    object sits at the world origin (identity rotation, world frame = object frame) except for
    pose-group members, whose object is perturbed while everything else repeats the group's first image.
    ``obj_id`` fixes the object (else drawn at random); ``quadrant`` (0..3) restricts the azimuth to
    ``[90 q, 90 q + 90)`` degrees. ``source`` (a :class:`synthgen.generate.view_source.ViewSource`, from
    ``views.source``): the camera's view is drawn from the real poses of the chosen object.

    Example: ``spec = plan_frame(cfg, {1: m}, {1: m.vertices}, 0)``.
    """
    group_size = cfg.pose_groups.size
    group, member = divmod(index, group_size)
    rng = frame_rng(cfg.seed, group)
    ids = sorted(models_by_id)
    drawn = int(ids[int(rng.integers(len(ids)))])
    obj_id = drawn if obj_id is None else int(obj_id)
    K = intrinsics_matrix(cfg.camera)
    W, H = cfg.camera.width, cfg.camera.height
    pts = np.asarray(hull_points[obj_id], float)
    R_w2c, t_w2c, info = sample_camera_pose(rng, cfg.views, K, W, H, pts, azimuth_range=quadrant_azimuths(quadrant),
                                            source=None if source is None else source.of(obj_id))
    if quadrant is not None:
        info.quadrant = int(quadrant)
    lights = sample_lights(rng, cfg.lights)
    ambient = float(rng.uniform(cfg.lights.ambient_min, cfg.lights.ambient_max))
    bg = rng.uniform(cfg.backgrounds.color_min, cfg.backgrounds.color_max, 3)
    render_seed = int(rng.integers(0, 2**31 - 1))
    R_m2w, t_m2w = np.eye(3), np.zeros(3)
    group_info = None
    if group_size > 1:
        group_info = PoseGroupInfo(id=group, member=member, size=group_size)
        if member > 0:
            R_m2w, t_m2w, angle = perturb_in_view(frame_rng(cfg.seed, index, PERTURB_STREAM), cfg.pose_groups,
                                                  cfg.views, K, W, H, pts, R_w2c, t_w2c)
            group_info.rotation_deg, group_info.translation_mm = angle, t_m2w.tolist()
    R_m2c, t_m2c = R_w2c @ R_m2w, R_w2c @ t_m2w + t_w2c
    region = render_region(pts, K, R_m2c, t_m2c, W, H, cfg.render.region_margin_px) if cfg.render.region else None
    shard, im_id = frame_position(index, cfg.frames_per_shard)
    return FrameSpec(
        index=index, shard=shard, im_id=im_id,
        K=K.tolist(), width=W, height=H, R_w2c=R_w2c.tolist(), t_w2c=t_w2c.tolist(),
        objects=[ObjectPlacement(obj_id=obj_id, R_m2w=R_m2w.tolist(), t_m2w=t_m2w.tolist())],
        lights=lights, ambient=ambient, background_rgb=bg.tolist(), region=region,
        render_seed=render_seed, view_info=info, background_index=group * group_size, pose_group=group_info,
    )
