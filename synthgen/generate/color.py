"""Colour encoding and compositing in linear light (pure numpy).

Blender renders scene-linear premultiplied RGBA; images on disk are 8-bit sRGB. Compositing is done
in linear light so anti-aliased edges show no dark or bright fringes.
"""

from __future__ import annotations

import numpy as np


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear light.

    Example: ``srgb_to_linear(np.array([0.5]))``.
    """
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] to sRGB encoding (Blender's "Standard" view transform).

    Example: ``linear_to_srgb(np.array([0.214]))``.
    """
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


def composite_over(rgba_premult_linear: np.ndarray, background_linear: np.ndarray) -> np.ndarray:
    """Composite premultiplied linear RGBA over a linear background (H,W,3 or 3,) and encode 8-bit sRGB.

    Compositing in linear light with premultiplied colour leaves no dark fringe at anti-aliased edges.

    Example: ``rgb = composite_over(rgba, srgb_to_linear(np.array([0.2, 0.4, 0.6])))``.
    """
    rgb = rgba_premult_linear[..., :3].astype(np.float64)
    alpha = np.clip(rgba_premult_linear[..., 3:4].astype(np.float64), 0.0, 1.0)
    out = rgb + (1.0 - alpha) * np.asarray(background_linear, np.float64)
    return np.round(linear_to_srgb(out) * 255.0).astype(np.uint8)


def auto_exposure(rgba_premult_linear: np.ndarray, percentile: float = 97.0, target: float = 0.8,
                  limits: tuple = (0.25, 4.0)) -> float:
    """Exposure factor a camera's auto-exposure would pick: the ``percentile`` of linear luminance over
    the covered pixels is brought to ``target`` (so highlights stop clipping and dim rooms brighten),
    clamped to ``limits``.

    Example: ``rgba[..., :3] *= auto_exposure(rgba)``.
    """
    rgba = np.asarray(rgba_premult_linear)
    covered = rgba[..., 3] > 0.5
    if not covered.any():
        return 1.0
    luminance = rgba[..., :3][covered].astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    level = float(np.percentile(luminance, percentile))
    if level <= 0:
        return float(limits[1])
    return float(np.clip(target / level, *limits))
