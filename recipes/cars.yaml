# Direct camera-pose data of thesis §3.3: the camera lies between hemispheres of radius 5 m and 15 m around
# a toy car (builtin:car) scaled to 4.5 m, always seeing it; random 3D occluders between camera and object; the
# hemisphere is split into four x/y quadrants and training takes 540 images from three quadrants and 60
# from the fourth, validation and test are balanced; test images keep a transparent background (rgba/)
# and every image has its silhouette mask (mask/) for the IoU metric. Any mesh: objects.source=PATH.
extends: linemod
name: cars
description: Thesis §3.3 camera-pose splits (quadrant 540/60 train, balanced val/test), radii 5-15 m, occluders
camera: {width: 640, height: 640, fx: 560.0, fy: 560.0, cx: 319.5, cy: 319.5}
objects: {source: "builtin:car", diameter_mm: 4500}
views: {r_min: 5000, r_max: 15000, elevation_min: 0, elevation_max: 90, inplane_rot_max: 0, lookat_jitter_mm: 300,
        margin_px: 4}
occluders: {count_min: 1, count_max: 2, size_min: 0.15, size_max: 0.45, visib_min: 0.6, visib_max: 1.0}
lights: {count_min: 1, count_max: 3, distance_min: 8000, distance_max: 20000, energy_min: 8000, energy_max: 40000}
backgrounds: {kind: uniform, save_object_rgba: true}
splits:
  train_pbr: {num_images: 600, quadrant_weights: [3, 3, 3, 1]}
  val: {num_images: 300, quadrant_weights: [1, 1, 1, 1]}
  test: {num_images: 1000, quadrant_weights: [1, 1, 1, 1], overrides: [occluders.count_min=0, occluders.count_max=0]}
output: {depth_scale: 1.0}
