"""What a scene kind is: the interface every module of :mod:`synthgen.blender_scenes` implements.

Example: see :mod:`synthgen.blender_scenes` (the registry, and how to add a kind).
"""

from __future__ import annotations

from typing import Callable

from synthgen.generate.config import require
from synthgen.generate.planning import ScenePlanner


class SceneKind:
    """One value of ``scene.kind``, which owns everything that differs between kinds.

    * ``name``: the ``scene.kind`` value; ``planner``: its :class:`synthgen.generate.planning.ScenePlanner` subclass,
      built by :func:`synthgen.blender_scenes.frame_planner` with what :meth:`environment` returned;
    * ``builder``: the name of the Blender builder (``synthgen.blender.scene_builders.BUILDERS``) that sets up
      the worker's scene from :meth:`synthgen.generate.planning.ScenePlanner.blender_setup`;
    * ``background_2d``: targets float over a 2D background (a transparent film, composited afterwards,
      so an object-only RGBA can be kept); ``replaced_by_blend_file``: ``scene.blend=PATH`` turns this kind
      into ``blend`` (the user's scene stands in for ours).

    Example: ``scene_kind("junkshop").environment(cfg, models_by_id)``.
    """

    name = ""
    planner: type[ScenePlanner]
    builder = "empty"
    background_2d = False
    replaced_by_blend_file = False

    def validate(self, cfg) -> None:
        """The kind's checks of a recipe, beyond the schema's (raises :class:`synthgen.generate.config.RecipeError`);
        only ``blend`` takes a ``scene.blend`` file. Example: ``scene_kind("tabletop").validate(cfg)``."""
        require(not cfg.scene.blend, "scene.blend", f"needs scene.kind=blend, not '{cfg.scene.kind}'")

    def environment_key(self, cfg) -> tuple:
        """The recipe values :meth:`environment` depends on: splits with equal keys share one environment
        (default: the whole ``scene`` section). Example: ``scene_kind("junkshop").environment_key(cfg)  # (0, 3, 0.95)``."""
        return tuple(cfg.scene.values())

    def settle(self, spec, drop: Callable, models_by_id: dict) -> None:
        """Settle a physics frame (``spec.physics``) in place; ``drop(spec)`` runs the rigid-body simulation once
        and stores the rest poses in ``spec``. Default: one drop (tabletop re-drops until its targets stay on
        the table). Example: ``scene_kind("tabletop").settle(spec, blender_scene.drop_once, models_by_id)``."""
        drop(spec)

    def environment(self, cfg, models_by_id: dict):
        """The planning view of the kind's static scene, built once per run in the parent (None: no static
        scene). Example: ``scene_kind("none").environment(cfg, models_by_id) is None``."""
        return None
