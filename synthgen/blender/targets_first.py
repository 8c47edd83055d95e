"""Targets-first rendering (``render.targets_first``): the full frame at ``render.background_samples``, then the
targets' regions at ``render.samples`` in the same scene, blended in (:mod:`synthgen.generate.regions`).

The frame's depth and object-index passes, and so its ground truth, come from the full-frame render: Cycles
writes those passes from a pixel's first sample, which does not depend on the sample count. Cycles keeps its
synced scene (persistent data) from the full-frame render to the last region render of the same frame, where
only the sample count and the render border change; it is freed before the next frame, whose first render
syncs afresh (see :func:`synthgen.blender.scene.keeps_synced_scene`).
"""

from __future__ import annotations

from synthgen.generate.regions import blend_region, target_regions


def feather_px(margin: int) -> int:
    """Width of the blend ramp inside a region's edges: half its margin, so target pixels are never blended.

    Example: ``feather_px(16)  # 8``.
    """
    return max(0, margin // 2)


def render_targets_first(scene, spec, read):
    """Render the posed frame ``spec`` of ``scene`` (a :class:`~synthgen.blender.scene.BlenderScene` after
    ``apply``) targets-first; ``read()`` renders once and returns ``(rgba, depth_m, index)``. Returns the same
    triple: blended RGBA, the full-frame render's depth and index.

    Example: ``rgba, depth_m, index = render_targets_first(scene, spec, scene.render_once)``.
    """
    sc, r = scene.scene, scene.cfg.render
    kept = sc.render.use_persistent_data
    try:
        sc.cycles.samples = r.background_samples
        sc.render.use_persistent_data = True
        rgba, depth_m, index = read()
        regions = target_regions(index, r.region_margin_px)
        sc.cycles.samples = r.samples
        for k, region in enumerate(regions):
            # The last render of the frame frees the synced scene (Blender frees it after a render without it).
            sc.render.use_persistent_data = kept or k < len(regions) - 1
            scene.set_border(region, spec.width, spec.height)
            rendered = scene.border_pixels()  # Blender's box can be a row off the planned one: blend what it made
            rgba = blend_region(rgba, read()[0], rendered, feather_px(r.region_margin_px))
    finally:
        sc.cycles.samples = r.samples
        sc.render.use_border = sc.render.use_crop_to_border = False
        # Setting it (to what the recipe keeps between frames) frees a synced scene no render freed.
        sc.render.use_persistent_data = kept
    return rgba, depth_m, index

