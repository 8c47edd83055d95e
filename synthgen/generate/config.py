"""Recipes: YAML files validated against a typed schema (OmegaConf structured configs).

A recipe is data. ``load_recipe("linemod", ["num_images=10", "render.samples=16"])`` finds
``linemod.yaml`` (in ``./recipes/`` or among the shipped recipes, :func:`shipped_recipes_dir`), follows its ``extends:`` chain, merges it over the schema defaults, applies
dotted overrides, and checks the values. Every problem raises :class:`RecipeError` with a one-line
message that names the offending key (and the closest valid key for a typo).
"""

from __future__ import annotations

import difflib
import hashlib
import importlib.resources
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import yaml
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from synthgen.errors import SynthgenError
from synthgen.schema_help import config_error_message, config_keys, did_you_mean, documented, key_rows

# Keys that change how a dataset is produced but not what it contains.
NON_CONTENT_KEYS = ("out", "workers", "executor", "ray", "overwrite", "render.threads", "render.recycle_after",
                    "render.worker_retries", "progress")


class RecipeError(SynthgenError, ValueError):
    """A recipe or override is invalid; the message is one line and names the key."""


@dataclass
class CameraConfig:
    """Pinhole intrinsics in pixels (OpenCV convention) and image size. Defaults: LINEMOD."""

    width: int = documented(640, "image width (px)")
    height: int = documented(480, "image height (px)")
    fx: float = documented(572.4114, "focal length along x (px)")
    fy: float = documented(573.57043, "focal length along y (px)")
    cx: float = documented(325.2611, "principal point x (px)")
    cy: float = documented(242.04899, "principal point y (px)")


@dataclass
class ViewsConfig:
    """Camera placement on a shell between two hemispheres around the target (thesis §3.3).

    Distances in mm, angles in degrees. Elevation is measured from the object's xy-plane (z up).
    ``direction_sampling``: ``uniform_area`` draws directions uniformly over the spherical cap/zone;
    ``uniform_elevation`` draws elevation uniformly (BlenderProc's shell behaviour, bunches at the pole).
    ``radius_sampling``: ``uniform`` in distance or ``volume`` (uniform in the shell's volume).
    ``quadrant_weights`` (four weights, usually set per split): views are drawn from the x/y quadrants of
    the hemisphere (azimuth 0-90, 90-180, 180-270, 270-360) in exactly these proportions.
    ``source``: a real BOP split folder (scene folders with ``scene_gt.json`` and ``scene_camera.json``), one
    scene folder, or one ``scene_gt.json``; each frame's camera distance, elevation, azimuth and in-plane angle
    around its (first) target are then drawn from a kernel density estimate of that object's GT poses
    (:mod:`synthgen.generate.view_source`), in the target's model frame, instead of the shell ranges above
    (r_min/r_max, elevation, azimuth, inplane_rot_max and the two samplings are unused; quadrant_weights,
    lookat_jitter_mm, margin_px and max_tries still apply). ``source_bandwidth`` scales the kernels' width
    as a factor on Scott's rule (n^(-1/8) times the spread of the object's n views): Scott's rule is made for
    one bell-shaped cluster and blurs the several clusters of a real test set (its recording sequences)
    together, so the default takes half of it; smaller follows the source's poses more closely.
    """

    r_min: float = documented(600.0, "nearest camera distance from the target (mm)")
    r_max: float = documented(1100.0, "farthest camera distance from the target (mm)")
    radius_sampling: str = documented("uniform", "uniform in distance, or volume (uniform in the shell's volume)")
    elevation_min: float = documented(0.0, "lowest camera elevation above the object's xy-plane (deg)")
    elevation_max: float = documented(90.0, "highest camera elevation (deg; 90: straight above)")
    azimuth_min: float = documented(0.0, "start of the camera azimuth range (deg)")
    azimuth_max: float = documented(360.0, "end of the camera azimuth range (deg)")
    direction_sampling: str = documented("uniform_area", "uniform_area (uniform over the zone) or uniform_elevation")
    lookat_jitter_mm: float = documented(40.0, "largest offset of the look-at point from the target, per axis (mm)")
    inplane_rot_max: float = documented(180.0, "largest camera roll about its optical axis (deg)")
    margin_px: int = documented(8, "the target's projected bbox stays this far inside the image (px)")
    max_tries: int = documented(200, "camera draws per image before giving up")
    quadrant_weights: List[float] = documented([], "x/y view quadrant weights (usually per split; empty: any)")
    source: str = documented("", "a real BOP split (or scene folder, or scene_gt.json) whose GT poses the views "
                                 "follow, per object (empty: the shell ranges above)")
    source_bandwidth: float = documented(0.5, "kernel width of views.source's density estimate, a factor on "
                                              "Scott's rule (1: Scott's; smaller: closer to the source's poses)")


@dataclass
class ObjectsConfig:
    """Which models to render: ``builtin``, a BOP ``models`` folder, or one mesh file (PLY/OBJ/GLB).

    ``diameter_mm`` > 0 rescales every model to that diameter (e.g. a toy car to a real car's 4.5 m for
    ``recipe=cars``); the rescaled models are what ``models/`` holds. ``selection``: ``random`` picks the
    target of each view at random, ``cycle`` takes the models in turn (equal counts per object).
    """

    source: str = documented("builtin", "builtin, builtin:NAME, a BOP models/ folder, or one mesh file (PLY/OBJ/GLB)")
    unit: str = documented("mm", "unit of the model files: mm, cm or m")
    obj_ids: Optional[List[int]] = documented(None, "render only these obj_ids (null: all)")
    diameter_mm: float = documented(0.0, "rescale every model to this diameter (mm; 0 keeps their size)")
    selection: str = documented("random", "random target per view, or cycle (the models in turn)")


@dataclass
class LightsConfig:
    """Random lights around the target plus a uniform grey world light.

    ``types``: the kinds drawn from (point, spot, area); spot and area lights face the target. ``tint``:
    how far each light's colour may leave white (0 white, 1 any hue). ``size_min``/``size_max``: soft
    shadow radius of point/spot lights, side of area lights (mm). With a 3D scene the scene's own lamps
    are kept and these lights are added to them. ``hdri_dir``: a folder of equirectangular .hdr/.exr maps;
    when set, each image's world light is one of them (random map and rotation about z, strength drawn in
    [ambient_min, ambient_max]) instead of the uniform grey, and the lamps stay.
    """

    count_min: int = documented(1, "fewest random lights per image")
    count_max: int = documented(3, "most random lights per image")
    types: List[str] = documented(["point"], "kinds of light drawn from: point, spot, area")
    energy_min: float = documented(30.0, "lowest light power (Blender W)")
    energy_max: float = documented(150.0, "highest light power (Blender W)")
    distance_min: float = documented(800.0, "nearest light distance from the target (mm)")
    distance_max: float = documented(2000.0, "farthest light distance from the target (mm)")
    tint: float = documented(0.25, "how far a light's colour may leave white (0 white, 1 any hue)")
    size_min: float = documented(50.0, "smallest light size: shadow radius of point/spot, side of area lights (mm)")
    size_max: float = documented(50.0, "largest light size (mm)")
    ambient_min: float = documented(0.3, "lowest world light strength (uniform grey, or the HDRI's)")
    ambient_max: float = documented(1.0, "highest world light strength")
    hdri_dir: str = documented("", "folder of .hdr/.exr maps for the world light (empty: uniform grey)")


@dataclass
class MaterialsConfig:
    """Per-instance jitter of the targets' materials that keeps their own colours and texture:
    hue shift up to ``hue_jitter`` (fraction of the colour wheel), saturation and value scaled by
    1 +- ``saturation_jitter``/``value_jitter``, roughness and specular (IOR level) drawn in their ranges.
    ``textures_dir``: a folder of PBR texture sets (``*_Color``, ``*_Roughness``, ``*_NormalGL``/``*_Normal``,
    optional ``*_Displacement``, JPG/PNG, see :mod:`synthgen.generate.textures`); when set, every primitive prop
    (table, floor, walls, furniture, distractors, occluders; not glowing lamp shades) gets a random set per
    image instead of its procedural pattern."""

    hue_jitter: float = documented(0.0, "largest hue shift of a target's material (fraction of the colour wheel)")
    saturation_jitter: float = documented(0.0, "saturation scaled by 1 +- this")
    value_jitter: float = documented(0.0, "value (brightness) scaled by 1 +- this")
    roughness_min: float = documented(0.6, "lowest roughness drawn")
    roughness_max: float = documented(0.6, "highest roughness drawn")
    specular_min: float = documented(0.5, "lowest specular (IOR level) drawn")
    specular_max: float = documented(0.5, "highest specular (IOR level) drawn")
    textures_dir: str = documented("", "folder of PBR texture sets for the props (empty: procedural)")


@dataclass
class DistractorsConfig:
    """Untracked objects scattered around the targets: other models (``models``) and random primitives
    with random materials, ``size_min``..``size_max`` mm, within ``radius_mm`` of the first target."""

    count_min: int = documented(0, "fewest distractors per image")
    count_max: int = documented(0, "most distractors per image")
    models: bool = documented(True, "other models may be distractors too (not only random primitives)")
    size_min: float = documented(40.0, "smallest primitive distractor (mm)")
    size_max: float = documented(200.0, "largest primitive distractor (mm)")
    radius_mm: float = documented(350.0, "distractors lie within this distance of the first target (mm)")


@dataclass
class OccludersConfig:
    """Objects placed between the camera and a target, re-drawn (up to ``max_tries``) until every
    target's visib_fract lies in [``visib_min``, ``visib_max``]. Sizes are fractions of the target's
    diameter; ``position_min``/``position_max``: where on the camera-target segment they sit (0 camera)."""

    count_min: int = documented(0, "fewest occluders per image")
    count_max: int = documented(0, "most occluders per image")
    size_min: float = documented(0.3, "smallest occluder (fraction of the target's diameter)")
    size_max: float = documented(0.8, "largest occluder (fraction of the target's diameter)")
    position_min: float = documented(0.3, "nearest place on the camera-target segment (0 camera, 1 target)")
    position_max: float = documented(0.8, "farthest place on the camera-target segment")
    visib_min: float = documented(0.0, "lowest visib_fract a target may keep")
    visib_max: float = documented(1.0, "highest visib_fract a target may keep")
    max_tries: int = documented(100, "occluder placements drawn per image before giving up")


@dataclass
class SceneConfig:
    """Where targets live. ``none``: floating at the origin over a 2D background. ``tabletop``: several
    targets and distractors dropped by Blender rigid-body simulation onto a textured table in a room.
    ``junkshop``: the procedural shop interior (``synthgen.blender_scenes.junkshop``), targets on support surfaces
    found by ray casting, cameras with a free line of sight. ``blend`` (or ``blend=PATH``, which implies
    it): the same on the user's own .blend file. ``targets_min``..``targets_max`` annotated objects per
    image (distinct models), ``physics_frames`` simulation steps at 24 fps. ``drop_radius_mm``: tabletop
    bodies drop within this radius of the table's centre and at least a margin plus their own radius inside
    its edge; ``max_drops``: an arrangement whose targets do not all come to rest on the table top is
    re-dropped from fresh start poses (drawn from its own random stream), up to this many drops in all (the
    sidecar's ``support`` says how many it took). ``layouts``: how many
    procedural interiors (seeds ``layout_seed``, ``layout_seed + 1``...) the frames cycle through, one per
    pose group in turn, so a network does not learn one room. ``resting_pose``: how targets
    stand on a support in junkshop/blend scenes: ``upright`` (the model's z up, random yaw) or ``stable``
    (a stable resting pose on a plane drawn by its probability, e.g. a mug on its side, random yaw).
    ``instances_per_object``: at most this many instances of one model per image (each its own ``scene_gt``
    entry, as in T-LESS or ITODD); 0 = as many as ``targets_max`` needs with the models given (1 with
    enough models, so one CAD model alone fills a table). ``views_per_scene``: camera views of each
    arrangement (tabletop, junkshop, blend; BOP PBR renders ~25): targets, distractors, physics, lights and
    occluders are drawn once per arrangement, each view gets its own camera (same view rules and visibility
    checks); one BOP scene folder per arrangement, so ``frames_per_shard`` must equal it."""

    kind: str = documented("none", "none (2D background), tabletop (physics), junkshop (procedural interior) or blend "
                                   "(the kinds of synthgen.blender_scenes)")
    blend: str = documented("", "your own .blend file (implies scene.kind=blend)")
    layout_seed: int = documented(0, "seed of the first procedural interior")
    layouts: int = documented(1, "procedural interiors the frames cycle through (seeds layout_seed, +1, ...)")
    targets_min: int = documented(1, "fewest annotated objects per image")
    targets_max: int = documented(1, "most annotated objects per image")
    instances_per_object: int = documented(0, "most instances of one model per image (0: as many as targets_max needs)")
    views_per_scene: int = documented(1, "camera views of each arrangement (frames_per_shard must equal it)")
    drop_radius_mm: float = documented(200.0, "tabletop: objects drop within this radius of the table centre (mm)")
    physics_frames: int = documented(90, "tabletop: rigid-body simulation steps at 24 fps")
    max_drops: int = documented(8, "tabletop: drops of an arrangement tried until every target rests on the table top")
    support_min_normal_z: float = documented(0.95, "a surface holds targets when its normal's z is at least this")
    resting_pose: str = documented("upright", "upright (z up, random yaw) or stable (a stable pose by its probability)")


@dataclass
class SplitConfig:
    """One named output split (a folder beside ``train_pbr``): its size, its view quadrant weights
    (x/y quadrants of the view hemisphere, thesis §3.3: counts are allotted exactly by largest
    remainder), the recipe it composes and recipe overrides that apply to it only (``key=value`` strings).

    A split's recipe is the recipe's own settings (command-line overrides included), then, with
    ``recipe: R``, the settings recipe R adds to the recipe its ``extends:`` chain starts from (for the
    shipped ones: what ``R.yaml`` sets over ``linemod``; a recipe that extends nothing adds all it sets),
    then the split's ``overrides``. R is found like ``extends:`` (``./recipes/``, shipped, or a YAML path)
    and must have no splits of its own; the keys all splits share (:data:`SPLIT_FIXED_SECTIONS`:
    objects, camera, out, workers...), the name and the description stay this recipe's.
    E.g. ``train_junkshop: {num_images: 99, recipe: junkshop, overrides: [occluders.count_max=1]}``
    renders junkshop's scene, views, lights, materials and render settings with this recipe's
    objects, camera and pose groups, plus one occluder."""

    num_images: int = documented(0, "images of this split")
    quadrant_weights: List[float] = documented([], "this split's x/y view quadrant weights (empty: any azimuth)")
    recipe: str = documented("", "compose recipe NAME (or a YAML path): the settings it adds to its extends: base "
                                 "go over this recipe's, before the overrides (empty: none)")
    overrides: List[str] = documented([], "key=value overrides that apply to this split only")


@dataclass
class BackgroundsConfig:
    """What goes behind the object (composited in linear light over the transparent-film render).

    ``uniform``: one random sRGB colour per image in [color_min, color_max]. ``photos``: a random
    crop of a random image from ``dir`` (any COCO/VOC-like folder, searched recursively), or, when
    ``dir`` is empty, the embedded procedural clutter generator. ``procedural``: always the generator.
    ``color_match`` in [0, 1] pulls the object's colour statistics towards the background's.
    ``save_object_rgba`` also writes ``rgba/{im_id:06d}.png`` (the object alone, straight alpha)
    so trainers can paste a new background per sample (2D backgrounds only: ignored inside 3D scenes).
    """

    kind: str = documented("uniform", "uniform (random colour), photos (from dir) or procedural")
    dir: str = documented("", "folder of photos, searched recursively (empty: procedural clutter)")
    color_min: float = documented(0.0, "lowest sRGB channel value of a uniform background (0-1)")
    color_max: float = documented(1.0, "highest sRGB channel value of a uniform background (0-1)")
    color_match: float = documented(0.0, "pull of the object's colour statistics towards the background's (0-1)")
    save_object_rgba: bool = documented(False, "also write rgba/: the object alone, straight alpha (2D backgrounds)")


@dataclass
class PoseGroupsConfig:
    """Pose groups (thesis §5.3.2): each sampled view is rendered ``size`` times, the first as sampled
    and the others with the object rotated by at most ``max_rotation_deg`` (random axis) and moved by
    at most ``max_translation_mm``; camera, lights and background stay the same within a group."""

    size: int = documented(1, "renders of each sampled view: the first as sampled, the others perturbed")
    max_rotation_deg: float = documented(3.0, "largest rotation of a perturbed copy, random axis (deg)")
    max_translation_mm: float = documented(30.0, "largest move of a perturbed copy (mm)")


@dataclass
class LabelsConfig:
    """Our sidecar labels (thesis §4.4, §4.5.1): viewpoint aspects and keypoint projections per annotation.

    ``n_aspects`` classes from ``views`` viewpoints with visibility threshold ``theta`` on the
    ``icosahedron`` or the convex ``hull``; keypoint views are rendered at ``image_size`` pixels.
    """

    enabled: bool = documented(True, "write viewpoint aspects and keypoints per annotation (synthgen_labels.json)")
    n_aspects: int = documented(64, "aspect classes per object")
    theta: float = documented(0.2, "visibility threshold of the aspects, in (0, 1]")
    views: int = documented(2562, "viewpoints the aspects are computed from")
    polyhedron: str = documented("icosahedron", "viewpoint sphere: icosahedron, or the object's convex hull")
    image_size: int = documented(256, "size of the renders keypoints are detected in (px)")


@dataclass
class RenderConfig:
    """Cycles settings. ``region``: render only the object's projected bbox + margin when possible.
    ``denoise_quality`` (high, balanced, fast) and ``denoise_prefilter`` (accurate, fast, none) tune
    OpenImageDenoise: balanced + fast prefilter measured 40 % faster per frame than Blender's high +
    accurate defaults (bench/bench_render.py) with no visible difference at training resolutions. On the CPU
    with the fast prefilter, bpy 5.0.1's OIDN gives balanced and high the same pixels (measured: mean difference
    0.0); with the accurate prefilter or none they differ.
    ``exposure`` scales the linear render; ``auto_exposure`` also brings the 97th percentile of the
    rendered pixels' luminance to 0.8 (factor clamped to [0.25, 4], written to the sidecar), as a
    camera's auto-exposure would: for 3D scenes, whose lamps make some frames blown and others dim.
    ``recycle_after``: restart each Blender worker after this many frames (0: never) to keep memory flat.
    ``worker_retries``: restarts of a local Blender worker killed by a signal (a crash, the OOM killer) while
    rendering one chunk; its frames already written are kept (``ray.max_retries`` is Ray's own).
    Light transport: ``max_bounces`` caps every path, ``diffuse_bounces`` / ``glossy_bounces`` /
    ``transmission_bounces`` / ``transparent_bounces`` cap each kind (BlenderProc: diffuse 3, glossy 0,
    max 3); ``caustics`` keeps reflective/refractive caustics; ``filter_glossy`` blurs glossy paths after a
    diffuse bounce (Cycles' default 1, less noise); ``light_tree`` is Cycles' many-light sampling (helps rooms full of lamps,
    costs a little with a handful of lights); a worker keeps Cycles' synced scene between frames (persistent
    data) only for targets over a 2D background with the light tree on, where each frame stays a function of
    its own plan; 3D scenes are synced afresh every frame; ``adaptive_min_samples`` (0: Cycles' automatic choice) before
    adaptive sampling may stop a pixel; ``denoise_guides`` feeds OIDN the albedo and normal passes; ``path_guiding``: Cycles' learnt path
    guiding (CPU only), fewer samples for the same noise where indirect light dominates (interiors); ``clamp_indirect``: the
    largest value an indirect sample may add (Cycles' default 10; lower removes fireflies at a small bias).
    ``targets_first`` (opt-in, full-frame scenes): the frame is path-traced at ``background_samples`` and each
    target region (the visible targets' boxes plus ``region_margin_px``, overlapping boxes merged into one) again at
    ``samples``, blended in over a ramp of half the margin; depth, masks and the rest of the ground truth come
    from the full-frame render and are the same as without it."""

    engine: str = documented("cycles", "render engine (cycles)")
    device: str = documented("cpu", "cpu, or gpu (OptiX/CUDA/HIP/oneAPI/Metal)")
    samples: int = documented(64, "Cycles samples per pixel (at most, with adaptive sampling)")
    adaptive_threshold: float = documented(0.01, "adaptive sampling noise threshold (0 disables)")
    denoise: bool = documented(True, "denoise with OpenImageDenoise")
    denoise_quality: str = documented("balanced", "OIDN quality: high, balanced or fast (CPU, fast prefilter: balanced = high)")
    denoise_prefilter: str = documented("fast", "OIDN guide prefilter: accurate, fast or none")
    region: bool = documented(True, "render only the object's projected bbox plus a margin when possible")
    region_margin_px: int = documented(16, "margin around the bbox of a region render (px)")
    targets_first: bool = documented(False, "full frames: render.background_samples for the frame, render.samples "
                                            "only in the targets' regions (opt-in)")
    background_samples: int = documented(8, "samples per pixel of the full frame when render.targets_first is on")
    exposure: float = documented(1.0, "scale of the linear render")
    auto_exposure: bool = documented(False, "bring the 97th-percentile luminance to 0.8 (factor within [0.25, 4])")
    max_bounces: int = documented(4, "light bounces of any path")
    diffuse_bounces: int = documented(4, "diffuse bounces of a path")
    glossy_bounces: int = documented(4, "glossy bounces of a path")
    transmission_bounces: int = documented(12, "transmission bounces of a path")
    transparent_bounces: int = documented(8, "transparent bounces of a path")
    caustics: bool = documented(True, "keep reflective and refractive caustics")
    filter_glossy: float = documented(1.0, "blur of glossy paths after a diffuse bounce (0: none)")
    light_tree: bool = documented(True, "Cycles' many-light sampling (off also turns persistent data off)")
    adaptive_min_samples: int = documented(0, "samples before adaptive sampling may stop a pixel (0: Cycles' choice)")
    denoise_guides: bool = documented(True, "feed OIDN the albedo and normal passes")
    path_guiding: bool = documented(False, "Cycles' learnt path guiding (CPU only)")
    clamp_indirect: float = documented(10.0, "largest value an indirect sample may add (0: no clamp)")
    threads: int = documented(0, "render threads per worker (0: CPU cores / workers)")
    recycle_after: int = documented(500, "restart each Blender worker after this many frames (0: never)")
    worker_retries: int = documented(2, "restarts of a worker killed by a signal (a crash) in one chunk")


@dataclass
class OutputConfig:
    """How BOP files are written."""

    split: str = documented("train_pbr", "name of the split folder (recipes without splits)")
    jpeg_quality: int = documented(95, "JPEG quality of rgb/ (1-100)")
    depth_scale: float = documented(0.1, "mm per unit of the depth PNGs (BOP's depth_scale)")
    visib_delta_mm: float = documented(15.0, "BOP visibility tolerance for mask_visib and visib_fract (mm)")


@dataclass
class RayConfig:
    """``executor=ray``: the cluster and what each chunk task reserves.

    ``address``: ``local`` starts a private one-node Ray; ``auto`` or ``HOST:PORT`` joins a cluster.
    The output folder must be on storage every node mounts at the same absolute path.
    """

    address: str = documented("local", "local (a private one-node Ray), auto, or HOST:PORT of a cluster")
    num_cpus_per_task: float = documented(2, "CPUs each chunk task reserves")
    num_gpus_per_task: float = documented(0, "GPUs each chunk task reserves")
    max_retries: int = documented(3, "retries of a chunk whose worker was lost")
    local_num_cpus: Optional[int] = documented(None, "CPUs of a local Ray (null: all)")


@dataclass
class Recipe:
    """The full, typed recipe. Top-level names are part of the CLI contract."""

    name: str = documented(MISSING, "the recipe's name (default: its file's stem)")
    description: str = documented("", "one line, listed by synthgen recipes")
    out: str = documented("", "output folder (empty: out/NAME)")
    num_images: int = documented(100, "images to render (recipes with splits: splits.NAME.num_images)")
    frames_per_shard: int = documented(1000, "images per shard folder (BOP uses 1000)")
    seed: int = documented(0, "seed of every random draw (each image depends on it and its index only)")
    workers: int = documented(1, "parallel Blender processes")
    executor: str = documented("local", "local (Blender subprocesses here) or ray (a Ray cluster, see ray.*)")
    ray: RayConfig = field(default_factory=RayConfig)
    overwrite: bool = documented(False, "replace an existing synthgen dataset of another recipe in out")
    progress: bool = documented(True, "show a progress bar")
    camera: CameraConfig = field(default_factory=CameraConfig)
    views: ViewsConfig = field(default_factory=ViewsConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    lights: LightsConfig = field(default_factory=LightsConfig)
    backgrounds: BackgroundsConfig = field(default_factory=BackgroundsConfig)
    pose_groups: PoseGroupsConfig = field(default_factory=PoseGroupsConfig)
    materials: MaterialsConfig = field(default_factory=MaterialsConfig)
    distractors: DistractorsConfig = field(default_factory=DistractorsConfig)
    occluders: OccludersConfig = field(default_factory=OccludersConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    splits: Dict[str, SplitConfig] = field(default_factory=dict)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


CHOICES = {
    "executor": ("local", "ray"),
    "views.radius_sampling": ("uniform", "volume"),
    "views.direction_sampling": ("uniform_area", "uniform_elevation"),
    "objects.unit": ("mm", "cm", "m"),
    "backgrounds.kind": ("uniform", "photos", "procedural"),
    "render.engine": ("cycles",),
    "labels.polyhedron": ("icosahedron", "hull"),
    "render.device": ("cpu", "gpu"),
    "render.denoise_quality": ("high", "balanced", "fast"),
    "render.denoise_prefilter": ("accurate", "fast", "none"),
    "objects.selection": ("random", "cycle"),
    "scene.resting_pose": ("upright", "stable"),
}
LIGHT_TYPES = ("point", "spot", "area")


def all_keys(node=None, prefix: str = "") -> list[str]:
    """Every dotted key of the schema, leaves and sections, e.g. ``['camera', 'camera.width', ...]``.

    Example: ``"render.samples" in all_keys()``.
    """
    return config_keys(OmegaConf.structured(Recipe) if node is None else node, prefix)


def shipped_recipes_dir() -> Path:
    """The folder of the recipes that ship with synthgen: package data of ``synthgen.recipes``.

    In a checkout that is the repository's ``recipes/``; in an installed wheel, ``site-packages/synthgen/recipes``.

    Example: ``sorted(p.stem for p in shipped_recipes_dir().glob("*.yaml"))  # ['cars', 'clutter', ...]``.
    """
    return Path(str(importlib.resources.files("synthgen.recipes")))


def shipped_recipes() -> dict[str, str]:
    """``{name: description}`` of the shipped recipes (:func:`shipped_recipes_dir`), sorted by name; a recipe
    without its own ``description:`` has the one of the recipe it ``extends``.

    Example: ``shipped_recipes()["clutter"]  # 'Several targets and distractors dropped onto a table ...'``.
    """
    descriptions = {}
    for path in sorted(shipped_recipes_dir().glob("*.yaml")):
        chain = read_yaml_chain(path)
        descriptions[path.stem] = next((str(data["description"]) for _, data in reversed(chain)
                                        if data.get("description")), "")
    return descriptions


def recipe_key_rows() -> list[tuple[str, str, str]]:
    """``(key, schema default, one-line doc)`` of every recipe key, in schema order; a split's keys are
    shown as ``splits.NAME.*``. For ``synthgen render --help``.

    Example: ``dict((k, d) for k, d, _ in recipe_key_rows())["render.samples"]  # '64'``.
    """
    recipe = OmegaConf.structured(Recipe(name="<recipe file stem>"))
    split = OmegaConf.structured(SplitConfig)
    rows = key_rows(Recipe, recipe, config_keys(recipe, leaves_only=True))
    return rows + key_rows(SplitConfig, split, config_keys(split, leaves_only=True), prefix="splits.NAME.")


def find_recipe(name: str, key: str = "recipe", near: Path | None = None) -> Path:
    """Path of recipe ``name``: a YAML path, else ``NAME.yaml`` in ``./recipes/`` or among the shipped recipes.

    A YAML path is the user's own recipe; its ``extends: linemod`` finds the shipped one by name. ``near`` is
    the folder of the recipe file whose ``extends:`` names ``name``: a relative YAML path or a name is looked
    for there first, so a folder of recipes that extend each other works from any working folder. An unknown
    recipe raises :class:`RecipeError` naming ``key``, where the name was given.

    Example: ``find_recipe("linemod")``, ``find_recipe("mine/small.yaml")``, ``find_recipe("base.yaml", near=Path("mine"))``.
    """
    as_path = Path(name)
    if as_path.suffix in (".yaml", ".yml"):
        anchored = [near / as_path] if near is not None and not as_path.is_absolute() else []
        for candidate in [*anchored, as_path]:
            if candidate.is_file():
                return candidate
        raise RecipeError(f"{key}: file '{name}' not found")
    folders = ((near,) if near is not None else ()) + (Path.cwd() / "recipes", shipped_recipes_dir())
    for folder in folders:
        candidate = folder / f"{name}.yaml"
        if candidate.is_file():
            return candidate
    known = sorted({p.stem for folder in folders for p in folder.glob("*.yaml")})
    hint = difflib.get_close_matches(name, known, n=1)
    did = f" (did you mean '{hint[0]}'?)" if hint else ""
    raise RecipeError(f"{key}: unknown recipe '{name}'{did}; known: {', '.join(known)}")


def read_yaml_chain(path: Path, find=None, shipped: Path | None = None, what: str = "recipe",
                    seen: tuple = ()) -> list[tuple[Path, dict]]:
    """``[(path, settings), ...]`` of a YAML file and the files its ``extends:`` names, the farthest parent first.

    ``find(name, key, near)`` locates a parent (default :func:`find_recipe`); a parent of a file in ``shipped``
    (default: the shipped recipes) is looked up by name only, a user's file's parent beside it first. A cycle,
    invalid YAML or a top level that is not a mapping raises :class:`RecipeError` starting with ``what``.
    The trainers read their configs with it too (``find=`` their config finder).

    Example: ``[p.name for p, _ in read_yaml_chain(find_recipe("linemod"))]  # ['linemod.yaml']``.
    """
    find = find or find_recipe
    shipped = shipped_recipes_dir() if shipped is None else shipped
    here = path.resolve()
    if here in seen:
        raise RecipeError(f"{what}: 'extends' cycle through {path.name}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise RecipeError(f"{what} {path.name}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise RecipeError(f"{what} {path.name}: top level must be a mapping")
    parent = data.pop("extends", None)
    # A shipped file's parent is looked up as before (./recipes/ may shadow it); a user's file looks beside itself.
    near = None if here.parent == Path(shipped).resolve() else here.parent
    chain = (read_yaml_chain(find(str(parent), "extends", near), find, shipped, what, seen + (here,))
             if parent else [])
    return chain + [(path, data)]


def parse_overrides(overrides: list[str]) -> DictConfig:
    """Turn ``["render.samples=16", "seed=3"]`` into a config; values are parsed as YAML scalars/lists.

    Example: ``parse_overrides(["views.r_min=500"])``.
    """
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise RecipeError(f"override '{item}': expected key=value")
    try:
        return OmegaConf.from_dotlist(list(overrides))
    except OmegaConfBaseException as exc:
        raise RecipeError(f"override: {str(exc).splitlines()[0]}") from None


def _check_override_keys(overrides) -> None:
    known = set(all_keys())
    sections = {k.rsplit(".", 1)[0] for k in known if "." in k}
    for item in overrides:
        key = item.split("=", 1)[0]
        if key.startswith("splits."):
            continue  # checked against the recipe's split names in load_recipe
        if key in sections:
            raise RecipeError(f"override: '{key}' is a section; set one of its keys, e.g. '{key}.{_first_leaf(key)}'")
        if key not in known and key.split(".")[0] in sections | {k for k in known if "." not in k}:
            if not key.startswith("objects.obj_ids"):
                raise RecipeError(f"override: unknown key '{key}'{did_you_mean(key, all_keys())}")


def _check_split_overrides(overrides, split_names: list) -> None:
    fields = set(all_keys(OmegaConf.structured(SplitConfig)))
    for item in overrides:
        key = item.split("=", 1)[0]
        if not key.startswith("splits."):
            continue
        parts = key.split(".")
        if len(parts) != 3 or parts[1] not in split_names:
            known = ", ".join(split_names) or "none"
            raise RecipeError(f"override: unknown split key '{key}' (the recipe's splits: {known}; set "
                              f"splits.NAME.num_images, .quadrant_weights, .recipe or .overrides)")
        if parts[2] not in fields:
            hint = difflib.get_close_matches(parts[2], sorted(fields), n=1)
            did = f" (did you mean 'splits.{parts[1]}.{hint[0]}'?)" if hint else ""
            raise RecipeError(f"override: unknown key '{key}'{did}")


def _first_leaf(section: str) -> str:
    return next(k for k in all_keys() if k.startswith(section + ".")).split(".")[-1]


def _merge_overrides(cfg: DictConfig, overrides, origin: str) -> DictConfig:
    """``cfg`` with dotted ``key=value`` overrides merged in; bad keys (``splits.NAME.*`` checked against
    ``cfg``'s splits) or values raise :class:`RecipeError`."""
    _check_override_keys(overrides)
    _check_split_overrides(overrides, list(cfg.splits))
    try:
        return OmegaConf.merge(cfg, parse_overrides(list(overrides)))
    except OmegaConfBaseException as exc:
        raise RecipeError(f"{origin}: {config_error_message(exc, all_keys())}") from None


def _merge_data(cfg: DictConfig, data: dict, origin: str) -> DictConfig:
    """``cfg`` with the nested settings ``data`` (a recipe file's) merged in; a bad key or value raises
    :class:`RecipeError` starting with ``origin``."""
    try:
        return OmegaConf.merge(cfg, OmegaConf.create(data))
    except OmegaConfBaseException as exc:
        raise RecipeError(f"{origin}: {config_error_message(exc, all_keys())}") from None


def _imply_scene_kind(cfg: DictConfig) -> None:
    """``scene.blend=PATH`` means the user's scene replaces ours (:func:`synthgen.blender_scenes.implied_kind`)."""
    from synthgen.blender_scenes import implied_kind  # the scene kinds' planners import this module

    cfg.scene.kind = implied_kind(cfg.scene)


def load_recipe(name: str, overrides: list[str] = ()) -> DictConfig:
    """Load, merge, override and validate a recipe; returns a read-only typed config.

    Example: ``cfg = load_recipe("linemod", ["num_images=4", "camera.width=96"])``.
    """
    cfg = OmegaConf.structured(Recipe)
    for path, data in read_yaml_chain(find_recipe(name)):
        cfg = _merge_data(cfg, data, f"recipe {path.name}")
    cfg = _merge_overrides(cfg, overrides, "override")
    if OmegaConf.is_missing(cfg, "name"):
        cfg.name = Path(name).stem
    if not cfg.out:
        cfg.out = str(Path("out") / cfg.name)
    _imply_scene_kind(cfg)
    check_values(cfg)
    for split in cfg.splits:
        split_recipe(cfg, split)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def require(cond: bool, key: str, message: str) -> None:
    """Raise :class:`RecipeError` naming ``key`` unless ``cond`` holds.

    Example: ``require(cfg.scene.layouts >= 1, "scene.layouts", "must be >= 1")``.
    """
    if not cond:
        raise RecipeError(f"bad value for '{key}': {message}")


def check_values(cfg: DictConfig) -> None:
    """Semantic checks beyond types: ranges, orderings and choices. Raises :class:`RecipeError`.

    Example: ``check_values(OmegaConf.structured(Recipe(name="x")))``.
    """
    for key, choices in CHOICES.items():
        value = OmegaConf.select(cfg, key)
        require(value in choices, key, f"'{value}' is not one of {', '.join(choices)}")
    for key in ("num_images", "frames_per_shard", "workers", "camera.width", "camera.height", "pose_groups.size",
                "render.samples", "render.background_samples", "views.max_tries", "lights.count_max", "labels.n_aspects"):
        require(OmegaConf.select(cfg, key) >= 1, key, "must be >= 1")
    for key in ("seed", "render.recycle_after", "render.worker_retries", "views.margin_px", "pose_groups.max_rotation_deg", "pose_groups.max_translation_mm", "render.region_margin_px", "render.threads",
                "render.max_bounces", "render.diffuse_bounces", "render.glossy_bounces", "render.transmission_bounces",
                "render.transparent_bounces", "render.adaptive_min_samples", "render.filter_glossy", "render.clamp_indirect", "lights.count_min", "views.lookat_jitter_mm",
                "lights.energy_min", "lights.ambient_min", "render.adaptive_threshold"):
        require(OmegaConf.select(cfg, key) >= 0, key, "must be >= 0")
    for key in ("camera.fx", "camera.fy", "views.r_min", "output.depth_scale", "lights.distance_min"):
        require(OmegaConf.select(cfg, key) > 0, key, "must be > 0")
    for low, high in (("views.r_min", "views.r_max"), ("views.elevation_min", "views.elevation_max"),
                      ("views.azimuth_min", "views.azimuth_max"), ("lights.count_min", "lights.count_max"),
                      ("lights.energy_min", "lights.energy_max"), ("lights.distance_min", "lights.distance_max"),
                      ("lights.ambient_min", "lights.ambient_max"),
                      ("backgrounds.color_min", "backgrounds.color_max")):
        require(OmegaConf.select(cfg, low) <= OmegaConf.select(cfg, high), low,
                 f"{OmegaConf.select(cfg, low)} > {high} = {OmegaConf.select(cfg, high)}")
    v = cfg.views
    require(-90 <= v.elevation_min and v.elevation_max <= 90, "views.elevation_max", "elevations lie in [-90, 90]")
    require(v.azimuth_max - v.azimuth_min <= 360, "views.azimuth_max", "azimuth range exceeds 360 degrees")
    require(0 <= v.inplane_rot_max <= 180, "views.inplane_rot_max", "must lie in [0, 180]")
    require(v.source_bandwidth > 0, "views.source_bandwidth", "must be > 0")
    if v.source:
        from synthgen.generate.view_source import source_scenes  # it reads datasets, which import this module

        source_scenes(v.source)  # a path that does not exist or holds no GT fails here
    require(0 <= cfg.backgrounds.color_min and cfg.backgrounds.color_max <= 1, "backgrounds.color_max",
             "colours lie in [0, 1]")
    require(0 <= cfg.backgrounds.color_match <= 1, "backgrounds.color_match", "must lie in [0, 1]")
    if cfg.backgrounds.dir:
        # With splits, the photo folder serves the splits that use photos (see split_recipe).
        require(cfg.backgrounds.kind == "photos" or bool(cfg.splits), "backgrounds.dir",
                 "needs backgrounds.kind=photos")
        require(Path(cfg.backgrounds.dir).is_dir(), "backgrounds.dir", f"folder '{cfg.backgrounds.dir}' does not exist")
    require(1 <= cfg.output.jpeg_quality <= 100, "output.jpeg_quality", "must lie in [1, 100]")
    require(0 < cfg.labels.theta <= 1, "labels.theta", "must lie in (0, 1]")
    require(cfg.ray.num_cpus_per_task > 0, "ray.num_cpus_per_task", "must be > 0")
    require(cfg.ray.num_gpus_per_task >= 0, "ray.num_gpus_per_task", "must be >= 0")
    require(cfg.ray.max_retries >= 0, "ray.max_retries", "must be >= 0")
    require(cfg.ray.local_num_cpus is None or cfg.ray.local_num_cpus >= 1, "ray.local_num_cpus", "must be >= 1")
    require(cfg.labels.views >= cfg.labels.n_aspects, "labels.views", "must be >= labels.n_aspects")
    require(cfg.labels.image_size >= 32, "labels.image_size", "must be >= 32")
    require(cfg.output.visib_delta_mm >= 0, "output.visib_delta_mm", "must be >= 0")
    require(cfg.render.exposure > 0, "render.exposure", "must be > 0")
    require(not cfg.render.targets_first or cfg.render.background_samples <= cfg.render.samples,
            "render.background_samples", f"must be <= render.samples = {cfg.render.samples}")
    require(cfg.render.adaptive_threshold < 1, "render.adaptive_threshold", "must be < 1 (0 disables)")
    if cfg.objects.obj_ids is not None:
        require(len(cfg.objects.obj_ids) > 0 and min(cfg.objects.obj_ids) >= 1, "objects.obj_ids",
                 "must be a non-empty list of ids >= 1")
    _check_scene_values(cfg)
    if cfg.objects.source.startswith("builtin:"):
        from synthgen.builtin_objects import EXTRA_BUILDERS

        require(cfg.objects.source.split(":", 1)[1] in EXTRA_BUILDERS, "objects.source",
                 f"'{cfg.objects.source}' is not a built-in object (have: "
                 + ", ".join(f"builtin:{n}" for n in sorted(EXTRA_BUILDERS)) + ")")
    elif cfg.objects.source != "builtin":
        require(Path(cfg.objects.source).exists(), "objects.source", f"path '{cfg.objects.source}' does not exist")


SPLIT_FIXED_SECTIONS = ("objects", "camera", "splits", "out", "workers", "executor", "ray", "overwrite", "progress")


def _check_scene_values(cfg: DictConfig) -> None:
    """Checks of the clutter, occlusion, material, light-type, scene and split sections."""
    from synthgen.blender_scenes import scene_kind  # the scene kinds' planners import this module

    kind = scene_kind(cfg.scene.kind)
    for light in cfg.lights.types:
        require(light in LIGHT_TYPES, "lights.types", f"'{light}' is not one of {', '.join(LIGHT_TYPES)}")
    require(len(cfg.lights.types) > 0, "lights.types", "needs at least one light type")
    require(0 <= cfg.lights.tint <= 1, "lights.tint", "must lie in [0, 1]")
    m = cfg.materials
    require(0 <= m.hue_jitter <= 0.5, "materials.hue_jitter", "must lie in [0, 0.5]")
    for key in ("saturation_jitter", "value_jitter"):
        require(0 <= m[key] < 1, f"materials.{key}", "must lie in [0, 1)")
    for low, high, lo_ok, hi_ok in (("roughness_min", "roughness_max", 0, 1), ("specular_min", "specular_max", 0, 1)):
        require(lo_ok <= m[low] <= m[high] <= hi_ok, f"materials.{low}",
                 f"needs {lo_ok} <= materials.{low} <= materials.{high} <= {hi_ok}")
    for section in ("distractors", "occluders"):
        c = cfg[section]
        require(0 <= c.count_min <= c.count_max, f"{section}.count_min", "needs 0 <= count_min <= count_max")
        require(0 < c.size_min <= c.size_max, f"{section}.size_min", "needs 0 < size_min <= size_max")
    o = cfg.occluders
    require(0 <= o.visib_min <= o.visib_max <= 1, "occluders.visib_min", "needs 0 <= visib_min <= visib_max <= 1")
    require(0 < o.position_min <= o.position_max < 1, "occluders.position_min",
             "needs 0 < position_min <= position_max < 1")
    require(o.max_tries >= 1, "occluders.max_tries", "must be >= 1")
    sc = cfg.scene
    require(1 <= sc.targets_min <= sc.targets_max, "scene.targets_min", "needs 1 <= targets_min <= targets_max")
    require(sc.instances_per_object >= 0, "scene.instances_per_object", "needs >= 0 (0: as many as targets_max needs)")
    require(sc.views_per_scene >= 1, "scene.views_per_scene", "must be >= 1")
    if sc.views_per_scene > 1:
        require(cfg.pose_groups.size == 1, "scene.views_per_scene", "cannot be combined with pose_groups.size > 1")
        require(cfg.frames_per_shard == sc.views_per_scene, "frames_per_shard",
                 f"must equal scene.views_per_scene={sc.views_per_scene} (one BOP scene folder per arrangement)")
    require(sc.layouts >= 1, "scene.layouts", "must be >= 1")
    require(sc.physics_frames >= 1, "scene.physics_frames", "must be >= 1")
    require(sc.max_drops >= 1, "scene.max_drops", "must be >= 1 (1: no re-drops)")
    require(0 < sc.support_min_normal_z <= 1, "scene.support_min_normal_z", "must lie in (0, 1]")
    kind.validate(cfg)
    require(cfg.objects.diameter_mm >= 0, "objects.diameter_mm", "must be >= 0 (0 keeps the models' size)")
    if cfg.splits:  # imported here: bop_io loads OpenCV, which render --help and recipes do without
        from synthgen.dataset.bop_io import MODELS_DIR, MODELS_EVAL_DIR
    for name, split in cfg.splits.items():
        key = f"splits.{name}"
        require(re.fullmatch(r"[a-z][a-z0-9_]*", name) is not None and name not in (MODELS_DIR, MODELS_EVAL_DIR),
                 key, f"split names are lowercase letters, digits and _ (like train_pbr), not {MODELS_DIR} or "
                      f"{MODELS_EVAL_DIR}")
        require(split.num_images >= 1, f"{key}.num_images", "must be >= 1")
        w = list(split.quadrant_weights)
        require(not w or (len(w) == 4 and min(w) >= 0 and sum(w) > 0), f"{key}.quadrant_weights",
                 "needs four weights >= 0 (x+y+, x-y+, x-y-, x+y- quadrants) with a positive sum")
        for item in split.overrides:
            head = item.split("=", 1)[0].split(".")[0]
            require(head not in SPLIT_FIXED_SECTIONS, f"{key}.overrides",
                     f"'{item}': {head} is shared by all splits and cannot be overridden per split")


def composed_settings(ref: str, key: str = "recipe") -> dict:
    """What ``splits.NAME.recipe: ref`` puts over a split's recipe: the settings recipe ``ref`` adds to the
    recipe its ``extends:`` chain starts from (all it sets when it extends nothing), less its name,
    description and the keys all splits share (:data:`SPLIT_FIXED_SECTIONS`). Errors name ``key``.

    Example: ``composed_settings("junkshop")["scene"]["kind"]  # 'junkshop'``.
    """
    chain = read_yaml_chain(find_recipe(ref, key))
    if any(data.get("splits") for _, data in chain):
        raise RecipeError(f"{key}: recipe '{ref}' has splits of its own; a split composes only a recipe without splits")
    added = OmegaConf.merge(*(OmegaConf.create(data) for _, data in chain[1:] or chain))
    settings = OmegaConf.to_container(added)
    for shared in ("name", "description", *SPLIT_FIXED_SECTIONS):
        settings.pop(shared, None)
    return settings


def split_recipe(cfg: DictConfig, name: str) -> DictConfig:
    """The recipe of split ``name`` of ``cfg``: the recipe it composes (``recipe:``, see :func:`composed_settings`)
    and its overrides applied, its size, its own seed and folder.

    The split's seed is derived from the recipe seed and the split name, so each split is reproducible
    alone and adding a split does not change the others.

    Example: ``val_cfg = split_recipe(load_recipe("cars"), "val")``.
    """
    split = cfg.splits[name]
    base = OmegaConf.to_container(cfg, resolve=True)
    base["splits"] = {}
    sub = OmegaConf.merge(OmegaConf.structured(Recipe), base)
    if split.recipe:
        key = f"splits.{name}.recipe"
        sub = _merge_data(sub, composed_settings(split.recipe, key), f"{key} ({split.recipe})")
    sub = _merge_overrides(sub, split.overrides, f"splits.{name}.overrides")
    sub.num_images = split.num_images
    sub.output.split = name
    if sub.backgrounds.kind != "photos":
        sub.backgrounds.dir = ""  # a recipe-wide photo folder is for the photo splits only
    sub.seed = int(hashlib.sha256(f"{cfg.seed}/{name}".encode()).hexdigest()[:8], 16) % (2**31)
    sub.views.quadrant_weights = list(split.quadrant_weights)
    _imply_scene_kind(sub)
    check_values(sub)
    OmegaConf.set_readonly(sub, True)
    return sub


def _saved_container(cfg: DictConfig) -> dict:
    """``cfg`` resolved to plain data, without the ``recipe`` of splits that compose none (so a recipe
    that composes nothing saves and fingerprints as it did before splits could compose)."""
    data = OmegaConf.to_container(cfg, resolve=True)
    for split in data.get("splits", {}).values():
        if not split["recipe"]:
            del split["recipe"]
    return data


def to_yaml(cfg: DictConfig) -> str:
    """The fully resolved recipe as YAML text (what is saved next to the dataset); a split's ``recipe`` is
    written by name, and only where it is set.

    Example: ``Path("recipe.yaml").write_text(to_yaml(cfg))``.
    """
    return OmegaConf.to_yaml(OmegaConf.create(_saved_container(cfg)), sort_keys=False)


def content_fingerprint(cfg: DictConfig) -> str:
    """Hash of everything that determines dataset content (ignores out, workers, threads...); a split that
    composes a recipe counts with that recipe's settings (:func:`composed_settings`), so editing it counts too,
    and a ``views.source`` with the hash of its GT files
    (:func:`synthgen.generate.view_source.recipe_view_sources`), so editing them does too.

    Example: ``content_fingerprint(cfg)[:12]``.
    """
    from synthgen.generate.view_source import recipe_view_sources  # it reads datasets, which import this module

    data = _saved_container(cfg)
    sources = recipe_view_sources(cfg)
    if sources:
        data["views_source"] = sources
    else:  # without a source its keys change nothing: such a recipe fingerprints as before they existed
        for key in ("source", "source_bandwidth"):
            del data["views"][key]
    for name, split in data.get("splits", {}).items():
        if "recipe" in split:
            split["recipe"] = {"name": split["recipe"],
                               "settings": composed_settings(split["recipe"], f"splits.{name}.recipe")}
    for dotted in NON_CONTENT_KEYS:
        node = data
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node[p]
        node.pop(leaf, None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()
