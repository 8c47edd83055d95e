# The chapter-5 training set (thesis §5.4) in one command: pose groups of three (the sampled pose and two
# copies perturbed by <= 3 deg and <= 3 cm), the objects taken in turn, split one third on uniform
# backgrounds, one third on photos (procedural clutter without backgrounds.dir), one third in the junk-shop
# interior with occluders. Chapter 1 trains on train_uniform + train_photos, chapters 2 and 3 add
# train_junkshop (trainers/curriculum.py selects splits by chapter).
extends: linemod
name: curriculum
description: Chapter-5 curriculum set - pose groups split into uniform, photo and junk-shop thirds
objects: {selection: cycle}
pose_groups: {size: 3, max_rotation_deg: 3.0, max_translation_mm: 30.0}
backgrounds: {save_object_rgba: true}
splits:
  train_uniform: {num_images: 99, overrides: [backgrounds.kind=uniform]}
  train_photos: {num_images: 99, overrides: [backgrounds.kind=photos]}
  train_junkshop:
    num_images: 99
    overrides: [scene.kind=junkshop, scene.resting_pose=stable, scene.layouts=3, render.region=false, views.r_min=450, views.r_max=1200, views.elevation_min=5,
                views.elevation_max=60, views.inplane_rot_max=15, occluders.count_max=1, occluders.visib_min=0.3,
                lights.count_min=0, lights.ambient_min=0.5, lights.ambient_max=1.5,
                output.depth_scale=0.25, render.auto_exposure=true]
