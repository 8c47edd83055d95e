# LINEMOD-style objects over a uniform random colour, LINEMOD camera and pose range
# (distance 600-1100 mm, elevation 0-90 deg: the ranges of the LM test images listed on the BOP datasets page,
# https://bop.felk.cvut.cz/datasets/; the file layout is bop_toolkit's docs/bop_datasets_format.md).
name: linemod
description: LINEMOD-style objects on uniform random-colour backgrounds, LINEMOD intrinsics and pose range
num_images: 100
frames_per_shard: 1000
camera: {width: 640, height: 480, fx: 572.4114, fy: 573.57043, cx: 325.2611, cy: 242.04899}
views:
  r_min: 600
  r_max: 1100
  elevation_min: 0
  elevation_max: 90
  direction_sampling: uniform_area
objects: {source: builtin, unit: mm}
backgrounds: {kind: uniform}
render: {samples: 64, denoise: true, region: true}
output: {depth_scale: 0.1, jpeg_quality: 95, visib_delta_mm: 15}
