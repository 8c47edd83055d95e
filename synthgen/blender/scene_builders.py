"""Blender builders of the scene kinds: what a worker's scene holds besides the targets, camera and lights.

A scene kind (:mod:`synthgen.blender_scenes`) names its builder (``SceneKind.builder``); :func:`scene_builder`
resolves the name in :data:`BUILDERS` and hands the builder what the kind's planner sent in the worker's setup
(``ScenePlanner.blender_setup()``). :class:`synthgen.blender.scene.BlenderScene` calls it at four points:
``open`` (the file the scene starts from), ``needs_world`` (whether synthgen adds its own world),
``build`` (static content, once) and, per frame, ``show`` and ``world_strength``.

* ``empty`` (kinds none, tabletop): Blender's empty factory scene, nothing static;
* ``layouts`` (junkshop): every layout of the setup's ``"layouts"`` built once, the frame's shown;
* ``blend_file`` (blend): the user's ``scene.blend`` opened as it is, with its own world if it has one.

Example::

    builder = scene_builder(cfg, {"layouts": [layout.to_dict()]})   # cfg.scene.kind == "junkshop"
    scene = BlenderScene(cfg, models, threads=2, builder=builder)
"""

from __future__ import annotations

from pathlib import Path

import bpy

from synthgen.blender_scenes import scene_kind
from synthgen.generate.props import SceneLayout
from synthgen.generate.sampling import FrameSpec


class EmptyScene:
    """Builder ``empty``: Blender's empty factory scene; targets, props and lights are all per frame.

    Example: ``EmptyScene(cfg, {}).open()``.
    """

    def __init__(self, cfg, setup: dict):
        self.cfg = cfg

    def open(self) -> None:
        """Start from Blender's empty factory settings. Example: ``builder.open()``."""
        bpy.ops.wm.read_factory_settings(use_empty=True)

    def needs_world(self, scene) -> bool:
        """Whether synthgen adds its own (uniform or HDRI) world to ``scene``. Example: ``builder.needs_world(scene)``."""
        return True

    def build(self, blender_scene) -> None:
        """Add the static content to ``blender_scene`` (here: none). Example: ``builder.build(blender_scene)``."""

    def show(self, blender_scene, spec: FrameSpec) -> None:
        """Show what frame ``spec`` sees of the static content (here: none). Example: ``builder.show(scene, spec)``."""

    def world_strength(self, spec: FrameSpec, ambient: float) -> float:
        """The world light of frame ``spec`` with ambient strength ``ambient``. Example: ``builder.world_strength(spec, 0.4)``."""
        return ambient


class LayoutScene(EmptyScene):
    """Builder ``layouts``: the setup's ``"layouts"`` (:meth:`synthgen.generate.props.SceneLayout.to_dict`), each built
    once (props and lamps); a frame shows the layout ``spec.layout``, hides the others, and lights it with that
    layout's ``world_strength``.

    Example: ``LayoutScene(cfg, {"layouts": [junkshop_layout(0).to_dict()]}).layouts[0].world_strength``.
    """

    def __init__(self, cfg, setup: dict):
        super().__init__(cfg, setup)
        self.layouts = [SceneLayout.from_dict(layout) for layout in setup["layouts"]]
        self.layout_objects = []

    def build(self, blender_scene) -> None:
        """Build every layout's props and lamps, hidden until a frame shows them. Example: ``builder.build(scene)``."""
        for k, layout in enumerate(self.layouts):
            objects = blender_scene.props.build_static(layout.props)
            for i, light in enumerate(layout.lights):
                lamp = blender_scene.add_light(f"layout_{k}_{i}")
                blender_scene.pose_light(lamp, light)
                objects.append(lamp)
            self.layout_objects.append(objects)

    def show(self, blender_scene, spec: FrameSpec) -> None:
        """Show layout ``spec.layout`` (with the frame's texture sets, if any) and hide the others.

        Example: ``builder.show(scene, spec)``.
        """
        for k, objects in enumerate(self.layout_objects):
            for obj in objects:
                obj.hide_render = k != spec.layout
        if spec.layout_textures:
            blender_scene.props.retexture(self.layout_objects[spec.layout], self.layouts[spec.layout].props,
                                          spec.layout_textures)

    def world_strength(self, spec: FrameSpec, ambient: float) -> float:
        """The frame's layout's world strength times ``ambient``. Example: ``builder.world_strength(spec, 1.0)``."""
        return self.layouts[spec.layout].world_strength * ambient


class BlendFileScene(EmptyScene):
    """Builder ``blend_file``: the user's ``scene.blend``, its objects never annotated, its world kept.

    Example: ``BlendFileScene(cfg, {}).open()``.
    """

    def open(self) -> None:
        """Open ``scene.blend``; its objects get pass index 0 (never a target). Example: ``builder.open()``."""
        bpy.ops.wm.open_mainfile(filepath=str(Path(self.cfg.scene.blend).resolve()))
        for obj in bpy.data.objects:  # the user's objects are never annotated
            obj.pass_index = 0

    def needs_world(self, scene) -> bool:
        """Only a file without a world gets synthgen's. Example: ``builder.needs_world(bpy.context.scene)``."""
        return scene.world is None


BUILDERS = {"empty": EmptyScene, "layouts": LayoutScene, "blend_file": BlendFileScene}


def scene_builder(cfg, setup: dict | None = None) -> EmptyScene:
    """The builder of ``cfg``'s scene kind, given the kind's planner's ``blender_setup()`` (``setup``).

    Example: ``scene_builder(cfg, planner.blender_setup())``.
    """
    return BUILDERS[scene_kind(cfg.scene.kind).builder](cfg, setup or {})
