# Physically plausible tabletop clutter (like BOP PBR): several LINEMOD-style targets and distractors
# (other models, random primitives) dropped onto a textured table by Blender rigid-body simulation,
# random light types and colours, material jitter. Targets may occlude each other and be truncated.
# Light tree off and 2 glossy bounces: same PSNR against a 1024-spp reference, ~20 % less time with a
# handful of lights (bench/bench_quality.py).
extends: linemod
name: clutter
description: Several targets and distractors dropped onto a table with rigid-body physics, randomised lights and materials
scene: {kind: tabletop, targets_min: 3, targets_max: 5, drop_radius_mm: 220, physics_frames: 90}
distractors: {count_min: 3, count_max: 8, size_min: 40, size_max: 160}
views: {r_min: 700, r_max: 1300, elevation_min: 25, elevation_max: 85, inplane_rot_max: 20, lookat_jitter_mm: 80}
lights: {count_min: 1, count_max: 4, types: [point, spot, area], energy_min: 15, energy_max: 120, tint: 0.35,
         size_min: 20, size_max: 400, ambient_min: 0.1, ambient_max: 0.5}
materials: {hue_jitter: 0.03, saturation_jitter: 0.15, value_jitter: 0.15, roughness_min: 0.3, roughness_max: 0.9,
            specular_min: 0.2, specular_max: 0.8}
render: {region: false, auto_exposure: true, light_tree: false, glossy_bounces: 2}
output: {depth_scale: 0.25}
