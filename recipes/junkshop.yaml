# Targets on the support surfaces of a cluttered shop interior (thesis §5.4). The embedded interior is
# procedural (blender_scenes/junkshop.py); scene.blend=PATH renders inside your own .blend instead (e.g. the
# real Junk Shop demo file): supports are found by ray casting and cameras keep a free line of sight.
extends: linemod
name: junkshop
description: LINEMOD-style objects on shelves and tables of a cluttered shop interior (procedural, or scene.blend=PATH)
scene: {kind: junkshop, targets_min: 1, targets_max: 3, resting_pose: stable, layouts: 3}
views: {r_min: 450, r_max: 1200, elevation_min: 5, elevation_max: 60, inplane_rot_max: 15, lookat_jitter_mm: 40}
occluders: {visib_min: 0.3}
lights: {count_min: 0, count_max: 2, types: [point, spot, area], energy_min: 20, energy_max: 150, tint: 0.3,
         size_min: 20, size_max: 300, ambient_min: 0.5, ambient_max: 1.5}
materials: {hue_jitter: 0.02, saturation_jitter: 0.1, value_jitter: 0.1, roughness_min: 0.3, roughness_max: 0.9}
# 2 glossy bounces: same PSNR against a 1024-spp reference, ~10 % less time; the light tree stays on (its
# many lamps: off costs 1.5 dB).
render: {region: false, auto_exposure: true, glossy_bounces: 2}
output: {depth_scale: 0.25}
