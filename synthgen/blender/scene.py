"""Build a Blender scene once and re-pose it per frame (the only bpy user, with ``worker``).

Blender units are metres; synthgen's mm values are converted here. Every scene object is parented
to a root empty that carries the fy/fx anisotropy (see ``geometry.blender_camera_intrinsics``).
That stretch along the camera's y axis is a shear in world coordinates, which an object's own
loc/rot/scale cannot hold (Blender drops it: millimetres of error a few metres from the origin), so
the root hangs under a second empty: the outer one holds ``camera @ scale``, the root's parent
inverse holds the camera's inverse, and their product is the exact stretch.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import bpy
import numpy as np
import OpenEXR
from mathutils import Matrix

from synthgen.blender_scenes import scene_kind
from synthgen.generate.color import srgb_to_linear
from synthgen.errors import SynthgenError
from synthgen.geometry import blender_camera_intrinsics, look_at_rotation, opencv_to_blender_camera
from synthgen.generate.lights import LightSpec
from synthgen.generate.sampling import FrameSpec, MaterialJitter, record_dict
from synthgen.generate.textures import find_texture_sets
from synthgen.blender.pbr import HdriWorld
from synthgen.blender.physics import settle
from synthgen.blender.props import PropBuilder, object_scale
from synthgen.blender.scene_builders import scene_builder
from synthgen.blender.targets_first import render_targets_first

MM = 0.001
DEFAULT_LIGHT_RADIUS_M = 0.05
GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")
# What Blender's render result holds outside a render border (and so what an uncropped EXR has there):
# transparent black, object index 0 and this depth (a miss inside the border is Cycles' 1e10).
DEPTH_OUTSIDE_BORDER = np.float32(1e11)


class RenderSetupError(SynthgenError, RuntimeError):
    """The renderer cannot be configured as the recipe asks (e.g. no GPU for render.device=gpu)."""


def _pose_matrix(R, t_mm) -> Matrix:
    M = np.eye(4)
    M[:3, :3] = np.asarray(R, float).reshape(3, 3)
    M[:3, 3] = np.asarray(t_mm, float).reshape(3) * MM
    return Matrix(M.tolist())


def keeps_synced_scene(light_tree: bool, background_2d: bool) -> bool:
    """Whether Cycles keeps its synced scene between a worker's frames (``render.use_persistent_data``).

    Only where that leaves every frame a pure function of its own plan: targets over a 2D background with
    the light tree on. Cycles 5.0 keeps the scene by deleting the objects a frame hides and appending those
    it shows again, so its object order, and the light tree built over it, follow the frames rendered
    before. In the junk shop, which shows another layout each frame, whole frames then came out with other
    noise: a fresh worker, a worker that had rendered other frames first, and two runs of the same command
    differed (with the layouts' lamp lights, or their emissive shades, left out, they did not). Without the
    light tree, a kept scene also keeps the previous frame's light distribution.
    A 3D frame is a full-frame render, so syncing it afresh costs little of its time.

    Example: ``keeps_synced_scene(cfg.render.light_tree, scene_kind(cfg.scene.kind).background_2d)``.
    """
    return light_tree and background_2d


def enable_gpu() -> str:
    """Switch Cycles to the first GPU backend that has a device; returns the backend name.

    Example: ``enable_gpu()  # 'OPTIX' on an NVIDIA machine``.
    """
    prefs = bpy.context.preferences.addons["cycles"].preferences
    for backend in GPU_BACKENDS:
        try:
            prefs.compute_device_type = backend
        except TypeError:
            continue
        prefs.get_devices()
        gpus = [d for d in prefs.devices if d.type == backend]
        if gpus:
            for d in prefs.devices:
                d.use = d.type == backend
            return backend
    raise RenderSetupError("render.device=gpu: Cycles found no GPU (tried " + ", ".join(GPU_BACKENDS) + ")")


class BlenderScene:
    """A reusable scene: models loaded once, camera/objects/lights/region updated per frame.

    ``builder``: the scene kind's :mod:`synthgen.blender.scene_builders` builder, which adds the static scene
    (default: :func:`~synthgen.blender.scene_builders.scene_builder` of ``cfg`` with an empty setup).

    Example::

        scene = BlenderScene(cfg, models, threads=2)
        rgba, depth_m, index = scene.render(spec)
    """

    def __init__(self, cfg, models: list, threads: int, max_lights: int | None = None, builder=None):
        self.builder = builder or scene_builder(cfg)
        self.builder.open()
        self.cfg = cfg
        self.scene = bpy.context.scene
        self.exr_path = Path(tempfile.mkdtemp(prefix="synthgen-exr-")) / "frame.exr"
        self._configure_render(threads)
        self.scene.render.film_transparent = scene_kind(cfg.scene.kind).background_2d
        self.stretch = bpy.data.objects.new("synthgen_stretch", None)
        self.root = bpy.data.objects.new("synthgen_root", None)
        self.scene.collection.objects.link(self.stretch)
        self.scene.collection.objects.link(self.root)
        self.root.parent = self.stretch
        self._build_camera()
        self.world_bg = None
        self._settled = None  # (start of the last simulation, its rest poses, its props, its support)
        if self.builder.needs_world(self.scene):
            self._build_world()
        self.models_by_id = {m.obj_id: m for m in models}
        self.objects = {m.obj_id: self._add_model(m) for m in models}
        self.instances = {obj_id: [obj] for obj_id, obj in self.objects.items()}  # grown per frame on demand
        self.lights = [self.add_light(i) for i in range(max_lights or cfg.lights.count_max)]
        textures_dir = cfg.materials.textures_dir
        self.props = PropBuilder(self.scene, self.root, self.objects,
                                 find_texture_sets(textures_dir) if textures_dir else [], textures_dir)
        self.hdri = HdriWorld(self.scene.world, self.world_bg, cfg.lights.hdri_dir) \
            if cfg.lights.hdri_dir and self.world_bg is not None else None
        self.builder.build(self)

    # -- one-time setup -------------------------------------------------------------------------
    def _configure_render(self, threads: int) -> None:
        sc, r = self.scene, self.cfg.render
        sc.render.engine = "CYCLES"
        sc.cycles.device = "CPU"
        if r.device == "gpu":
            enable_gpu()
            sc.cycles.device = "GPU"
        sc.cycles.samples = r.samples
        sc.cycles.use_adaptive_sampling = r.adaptive_threshold > 0
        if r.adaptive_threshold > 0:
            sc.cycles.adaptive_threshold = r.adaptive_threshold
        sc.cycles.use_denoising = r.denoise
        if r.denoise:
            sc.cycles.denoiser = "OPENIMAGEDENOISE"
            sc.cycles.denoising_quality = r.denoise_quality.upper()
            sc.cycles.denoising_prefilter = r.denoise_prefilter.upper()
        c = sc.cycles
        c.max_bounces = r.max_bounces
        c.diffuse_bounces, c.glossy_bounces = r.diffuse_bounces, r.glossy_bounces
        c.transmission_bounces, c.transparent_max_bounces = r.transmission_bounces, r.transparent_bounces
        c.caustics_reflective = c.caustics_refractive = r.caustics
        c.blur_glossy = r.filter_glossy
        c.use_light_tree = r.light_tree
        c.adaptive_min_samples = r.adaptive_min_samples
        c.use_guiding = r.path_guiding and r.device == "cpu"
        c.sample_clamp_indirect = r.clamp_indirect
        if r.denoise:
            c.denoising_input_passes = "RGB_ALBEDO_NORMAL" if r.denoise_guides else "RGB"
        sc.render.threads_mode = "FIXED"
        sc.render.threads = max(1, threads)
        sc.render.use_persistent_data = keeps_synced_scene(r.light_tree, scene_kind(self.cfg.scene.kind).background_2d)
        sc.render.film_transparent = True
        sc.render.resolution_x = self.cfg.camera.width
        sc.render.resolution_y = self.cfg.camera.height
        sc.render.resolution_percentage = 100
        sc.render.pixel_aspect_x = sc.render.pixel_aspect_y = 1.0
        sc.render.use_crop_to_border = False
        sc.view_settings.view_transform = "Standard"
        layer = sc.view_layers[0]
        layer.use_pass_z = True
        layer.use_pass_object_index = True
        im = sc.render.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.file_format = "OPEN_EXR_MULTILAYER"
        im.color_depth = "32"
        im.exr_codec = "NONE"  # a scratch file read back at once: compressing it only costs time
        sc.render.filepath = str(self.exr_path)

    def _build_camera(self) -> None:
        cam_data = bpy.data.cameras.new("synthgen_camera")
        self.camera = bpy.data.objects.new("synthgen_camera", cam_data)
        self.scene.collection.objects.link(self.camera)
        self.scene.camera = self.camera
        cam_data.clip_start = 0.01
        cam_data.clip_end = 1000.0

    def _build_world(self) -> None:
        world = bpy.data.worlds.new("synthgen_world")
        world.use_nodes = True
        self.scene.world = world
        self.world_bg = world.node_tree.nodes["Background"]

    def _add_model(self, model):
        mesh = bpy.data.meshes.new(f"obj_{model.obj_id:06d}")
        mesh.from_pydata((np.asarray(model.vertices) * MM).tolist(), [], np.asarray(model.faces).tolist())
        mesh.update()
        if hasattr(mesh, "shade_smooth"):
            mesh.shade_smooth()
        mat = bpy.data.materials.new(f"mat_{model.obj_id:06d}")
        mat.use_nodes = True
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        bsdf = nodes["Principled BSDF"]
        bsdf.inputs["Roughness"].default_value = 0.6
        # Material jitter (hue/saturation/value, roughness, specular) acts on the model's own colours.
        hsv = nodes.new("ShaderNodeHueSaturation")
        hsv.name = "synthgen_jitter"
        hsv.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
        links.new(hsv.outputs["Color"], bsdf.inputs["Base Color"])
        if model.uv is not None and model.texture is not None:
            self._attach_texture(mesh, model, nodes, links, hsv)
        elif model.vertex_colors is not None:
            attr = mesh.color_attributes.new(name="Col", type="FLOAT_COLOR", domain="POINT")
            lin = srgb_to_linear(np.asarray(model.vertex_colors, float)[:, :3] / 255.0)
            rgba = np.concatenate([lin, np.ones((len(lin), 1))], axis=1).astype(np.float32)
            attr.data.foreach_set("color", rgba.ravel())
            node = nodes.new("ShaderNodeAttribute")
            node.attribute_name = "Col"
            links.new(node.outputs["Color"], hsv.inputs["Color"])
        mesh.materials.append(mat)
        obj = bpy.data.objects.new(f"obj_{model.obj_id:06d}", mesh)
        self.scene.collection.objects.link(obj)
        obj.parent = self.root
        obj.hide_render = True
        return obj

    @staticmethod
    def _attach_texture(mesh, model, nodes, links, color_in) -> None:
        uv_layer = mesh.uv_layers.new(name="UVMap")
        loop_vertex = np.empty(len(mesh.loops), dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", loop_vertex)
        uv_layer.data.foreach_set("uv", np.asarray(model.uv, np.float32)[loop_vertex].ravel())
        tex = np.asarray(model.texture)
        h, w = tex.shape[:2]
        image = bpy.data.images.new(f"tex_{model.obj_id:06d}", width=w, height=h, alpha=True)
        rgba = np.concatenate([tex[..., :3] / 255.0, np.ones((h, w, 1))], axis=2)
        # Blender images store rows bottom-up.
        image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).astype(np.float32).ravel())
        image.pack()
        node = nodes.new("ShaderNodeTexImage")
        node.image = image
        links.new(node.outputs["Color"], color_in.inputs["Color"])

    def add_light(self, i):
        """A hidden point light ``synthgen_light_{i}`` under the root, posed by :meth:`pose_light`.

        Example: ``lamp = scene.add_light("layout_0_1")``.
        """
        data = bpy.data.lights.new(f"synthgen_light_{i}", type="POINT")
        data.shadow_soft_size = DEFAULT_LIGHT_RADIUS_M
        obj = bpy.data.objects.new(f"synthgen_light_{i}", data)
        self.scene.collection.objects.link(obj)
        obj.parent = self.root
        obj.hide_render = True
        return obj

    @staticmethod
    def pose_light(light, spec_light: LightSpec) -> None:
        """Type, pose (facing ``aim``), energy, colour and size of one light.

        Example: ``scene.pose_light(lamp, LightSpec(position=[0, 0, 2000]))``.
        """
        data = light.data
        kind = spec_light.kind.upper()
        if data.type != kind:
            data.type = kind
            data = light.data  # the RNA type (PointLight, AreaLight...) changes with the light type
        R = np.eye(3)
        if spec_light.aim is not None:  # Blender lights shine along their local -z
            R = opencv_to_blender_camera(look_at_rotation(np.asarray(spec_light.position, float),
                                                          np.asarray(spec_light.aim, float)), np.zeros(3))[:3, :3]
        light.matrix_parent_inverse = Matrix.Identity(4)
        light.matrix_basis = _pose_matrix(R, spec_light.position)
        light.hide_render = False
        data.energy = spec_light.energy
        data.color = spec_light.color
        # Every size a light type keeps is set each frame: a pooled light that was a point light before
        # would otherwise carry that radius into its area-light frames (frames would depend on history).
        if kind == "AREA":
            data.shape = "SQUARE"
            data.size = spec_light.size * MM
            data.shadow_soft_size = DEFAULT_LIGHT_RADIUS_M
        else:
            data.shadow_soft_size = spec_light.size * MM

    # -- per frame -------------------------------------------------------------------------------
    def apply(self, spec: FrameSpec) -> None:
        """Pose camera, objects and lights, and set region and seed for ``spec``.

        Example: ``scene.apply(spec)``.
        """
        K = np.asarray(spec.K, float)
        params = blender_camera_intrinsics(K, spec.width, spec.height)
        cam = self.camera.data
        cam.sensor_fit = params["sensor_fit"]
        cam.sensor_width = params["sensor_width"]
        cam.lens = params["lens"]
        cam.shift_x = params["shift_x"]
        cam.shift_y = params["shift_y"]
        cam_matrix = opencv_to_blender_camera(np.asarray(spec.R_w2c), np.asarray(spec.t_w2c) * MM)
        self.camera.matrix_world = Matrix(cam_matrix.tolist())
        self._set_stretch(cam_matrix, params["y_scale"])
        targets = self._target_objects(spec)
        for objs in self.instances.values():
            for obj in objs:
                obj.hide_render = True
                # Distractor copies of a model share its mesh and material: a jitter left from a frame where
                # it was a target would otherwise colour them (frames would depend on the worker's history).
                self._jitter_material(obj, None)
        for gt_id, (placement, obj) in enumerate(zip(spec.objects, targets)):
            obj.hide_render = False
            obj.matrix_parent_inverse = Matrix.Identity(4)
            obj.matrix_basis = _pose_matrix(placement.R_m2w, placement.t_m2w)
            obj.pass_index = gt_id + 1
            self._jitter_material(obj, placement.material)
        self.props.place(spec.props)
        self.builder.show(self, spec)
        for light, spec_light in zip(self.lights, spec.lights + [None] * len(self.lights)):
            light.hide_render = spec_light is None
            if spec_light is not None:
                self.pose_light(light, spec_light)
        if self.world_bg is not None:
            self.world_bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            ambient = spec.ambient if spec.world is None else spec.world.strength
            self.world_bg.inputs["Strength"].default_value = self.builder.world_strength(spec, ambient)
        if self.hdri is not None:
            self.hdri.apply(spec.world)
        self._set_region(spec)
        self.scene.cycles.seed = spec.render_seed

    def _set_stretch(self, cam_matrix: np.ndarray, y_scale: float) -> None:
        """World matrix of the root = ``camera_anisotropy_matrix(cam_matrix, y_scale)``, shear included."""
        outer = np.asarray(cam_matrix, float) @ np.diag([1.0, float(y_scale), 1.0, 1.0])
        self.stretch.matrix_world = Matrix(outer.tolist())  # rotation times axis scale: no shear
        self.root.matrix_parent_inverse = Matrix(np.linalg.inv(cam_matrix).tolist())
        self.root.matrix_basis = Matrix.Identity(4)

    def _target_objects(self, spec: FrameSpec) -> list:
        """One Blender object per annotated instance, in gt order: the k-th instance of a model in the frame
        is the model's k-th object (created on first need, sharing the mesh, with its own material so each
        instance has its own jitter)."""
        out, used = [], {}
        for placement in spec.objects:
            k = used.get(placement.obj_id, 0)
            used[placement.obj_id] = k + 1
            objs = self.instances[placement.obj_id]
            if k == len(objs):
                first = objs[0]
                obj = bpy.data.objects.new(f"{first.name}_instance_{k}", first.data)
                self.scene.collection.objects.link(obj)
                obj.parent = self.root
                slot = obj.material_slots[0]
                slot.link = "OBJECT"
                slot.material = first.data.materials[0].copy()
                objs.append(obj)
            out.append(objs[k])
        return out

    @staticmethod
    def _jitter_material(obj, material: MaterialJitter | None) -> None:
        """Set ``obj``'s jitter nodes to ``material`` (None: :class:`MaterialJitter`'s defaults, no jitter)."""
        material = MaterialJitter() if material is None else material
        nodes = obj.material_slots[0].material.node_tree.nodes
        hsv, bsdf = nodes["synthgen_jitter"], nodes["Principled BSDF"]
        hsv.inputs["Hue"].default_value = 0.5 + material.hue_shift
        hsv.inputs["Saturation"].default_value = material.saturation
        hsv.inputs["Value"].default_value = material.value
        bsdf.inputs["Roughness"].default_value = material.roughness
        bsdf.inputs["Specular IOR Level"].default_value = material.specular

    def simulate(self, spec: FrameSpec) -> None:
        """Settle the frame's targets and distractors on its static props as its scene kind settles them
        (tabletop: re-dropped until the targets stay on the table, ``spec.support``) and store where they come
        to rest in ``spec`` (targets' ``R_m2w``/``t_m2w``, props' ``R``/``t``).

        Example: ``scene.simulate(spec); scene.render(spec)``.
        """
        scene_kind(self.cfg.scene.kind).settle(spec, self.drop_once, self.models_by_id)

    def drop_once(self, spec: FrameSpec) -> None:
        """Drop the frame's targets and distractors onto its static props (rigid bodies) once and store where
        they come to rest in ``spec``. Example: ``scene.drop_once(spec)``.
        """
        self._set_stretch(np.eye(4), 1.0)  # simulate in the world frame, no camera anisotropy
        props = [replace(p) for p in spec.props]  # rest poses go into copies: the spec's list is replaced
        prop_objects = self.props.place(props)
        active, passive = [], []
        for placement, obj in zip(spec.objects, self._target_objects(spec)):
            obj.matrix_parent_inverse = Matrix.Identity(4)
            obj.matrix_basis = _pose_matrix(placement.R_m2w, placement.t_m2w)
            active.append(obj)
        for prop, obj in zip(props, prop_objects):
            (passive if prop.role == "scene" else active).append(obj)
        rest = settle(self.scene, active, passive, self.cfg.scene.physics_frames)
        for placement, M in zip(spec.objects, rest[:len(spec.objects)]):
            placement.R_m2w, placement.t_m2w = M[:3, :3].tolist(), (M[:3, 3] / MM).tolist()
        dynamic = [p for p in props if p.role != "scene"]
        for prop, M in zip(dynamic, rest[len(spec.objects):]):
            prop.R = (M[:3, :3] / object_scale(prop)).tolist()  # columns carry the object's scale
            prop.t = (M[:3, 3] / MM).tolist()
        spec.props = props

    def _settle_once(self, spec: FrameSpec) -> None:
        """:meth:`simulate`, or the rest poses of the last simulation when it started from the same bodies (the
        next view of an arrangement): settling is a pure function of the start, so reuse changes no pixel."""
        start = json.dumps([[p.to_dict() for p in spec.objects], [p.to_dict() for p in spec.props],
                            record_dict(spec.support)], sort_keys=True)
        if self._settled is None or self._settled[0] != start:
            self.simulate(spec)
            self._settled = (start, [(p.R_m2w, p.t_m2w) for p in spec.objects], spec.props, spec.support)
        for placement, (R, t) in zip(spec.objects, self._settled[1]):
            placement.R_m2w, placement.t_m2w = R, t
        spec.props, spec.support = self._settled[2], self._settled[3]

    def _set_region(self, spec: FrameSpec) -> None:
        if spec.region is None:
            self.scene.render.use_border = self.scene.render.use_crop_to_border = False
            return
        self.set_border(spec.region, spec.width, spec.height)

    def set_border(self, region: list, width: int, height: int) -> None:
        """Render only ``region`` ``[x0, y0, x1, y1]`` (px, x1/y1 exclusive) of the ``width`` x ``height`` frame;
        only the border is written to the EXR, and :func:`read_passes` puts it into the frame.

        Example: ``scene.set_border([40, 30, 100, 90], 160, 120)``.
        """
        r = self.scene.render
        x0, y0, x1, y1 = region
        r.use_border = r.use_crop_to_border = True
        r.border_min_x, r.border_max_x = x0 / width, x1 / width
        # Blender's border y runs bottom-up.
        r.border_min_y, r.border_max_y = 1.0 - y1 / height, 1.0 - y0 / height

    def border_pixels(self) -> list | None:
        """The pixel box ``[x0, y0, x1, y1)`` (top-down) Blender renders for the current render border, None
        without one: its border fractions (float32) times the image size, truncated, as Blender computes it, so
        a box whose edge is not exactly representable may be a row larger or smaller than the planned region.

        Example: ``scene.apply(spec); scene.border_pixels()  # e.g. [40, 44, 117, 93]``.
        """
        r = self.scene.render
        if not r.use_border:
            return None
        W, H = np.float32(r.resolution_x), np.float32(r.resolution_y)
        x0, x1 = (int(np.float32(b) * W) for b in (r.border_min_x, r.border_max_x))
        ymin, ymax = (int(np.float32(b) * H) for b in (r.border_min_y, r.border_max_y))
        return [x0, int(H) - ymax, x1, int(H) - ymin]

    def render(self, spec: FrameSpec):
        """Render ``spec``; returns ``(rgba (H,W,4) linear premultiplied, depth_m (H,W), index (H,W))``.

        Example: ``rgba, depth_m, index = scene.render(spec)``.
        """
        if spec.physics:
            self._settle_once(spec)
        self.apply(spec)
        if self.cfg.render.targets_first and spec.region is None:
            return render_targets_first(self, spec, lambda: self.render_once(spec))
        return self.render_once(spec)

    def render_once(self, spec: FrameSpec):
        """One Cycles render of the posed scene; returns :meth:`render`'s triple. Example: see :meth:`render`."""
        bpy.ops.render.render(write_still=True)
        return read_passes(self.exr_path, spec.width, spec.height, self.border_pixels())

    def close(self) -> None:
        """Remove the temporary EXR folder. Example: ``scene.close()``."""
        if self.exr_path.exists():
            os.remove(self.exr_path)
        os.rmdir(self.exr_path.parent)


def read_passes(path: Path, width: int, height: int, region: list | None = None):
    """Read Combined RGBA, Depth and Object Index from Blender's multilayer EXR (one part per pass).

    ``region`` ``[x0, y0, x1, y1)``: the EXR holds only that render border (cropped); it is placed into
    a ``width`` x ``height`` frame filled as Blender fills an uncropped border render, so the arrays are
    the same as without the crop.

    Example: ``rgba, z, idx = read_passes(Path("frame.exr"), 640, 480, [40, 44, 117, 93])``.
    """
    channels = {}
    with OpenEXR.File(str(path), separate_channels=False) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                channels[name] = ch.pixels
    rgba = np.asarray(_find(channels, "Combined"), np.float32)
    depth = np.asarray(_find(channels, "Depth"), np.float32)
    index = np.asarray(_find(channels, "Object Index"), np.float32)
    x0, y0, x1, y1 = region if region is not None else (0, 0, width, height)
    if rgba.shape[:2] != (y1 - y0, x1 - x0):
        raise RuntimeError(f"EXR {path} has size {rgba.shape[1]}x{rgba.shape[0]}, expected {x1 - x0}x{y1 - y0}")
    depth, index = depth.reshape(y1 - y0, x1 - x0), index.reshape(y1 - y0, x1 - x0)
    if region is None:
        return rgba, depth, index
    return (_embed(rgba, region, width, height, 0.0), _embed(depth, region, width, height, DEPTH_OUTSIDE_BORDER),
            _embed(index, region, width, height, 0.0))


def _embed(crop: np.ndarray, region: list, width: int, height: int, fill) -> np.ndarray:
    x0, y0, x1, y1 = region
    frame = np.full((height, width) + crop.shape[2:], fill, np.float32)
    frame[y0:y1, x0:x1] = crop
    return frame


def _find(channels: dict, pass_name: str) -> np.ndarray:
    for name, pixels in channels.items():
        if pass_name in name and "Noisy" not in name:
            return pixels
    raise RuntimeError(f"render pass '{pass_name}' missing from EXR (have {sorted(channels)})")
