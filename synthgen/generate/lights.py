"""A light of a frame or of a scene layout, as plain data (pure: no bpy).

:func:`synthgen.generate.sampling.sample_lights` draws a frame's lights; a scene kind's layout carries its own
practical lamps (:attr:`synthgen.generate.props.SceneLayout.lights`); the Blender layer poses both.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LightSpec:
    """One light: ``kind`` point, spot or area, position in the world frame (mm), energy (W), linear RGB
    colour, ``size`` (mm: soft-shadow radius, area side) and ``aim`` (world point spot/area lights face)."""

    position: list
    energy: float
    color: list
    kind: str = "point"
    size: float = 50.0
    aim: list | None = None
