# The chapter-5 training set (thesis §5.4) in one command: pose groups of three (the sampled pose and two
# copies perturbed by <= 3 deg and <= 3 cm), the objects taken in turn, split one third on uniform
# backgrounds, one third on photos (procedural clutter without backgrounds.dir), one third in the junk-shop
# interior with occluders. Chapter 1 trains on train_uniform + train_photos, chapters 2 and 3 add
# train_junkshop (trainers/curriculum.py selects splits by chapter).
# train_junkshop composes the junkshop recipe (its scene, views, lights, materials, render and output
# settings, with this recipe's objects, camera and pose groups); the chapter adds the one procedural
# occluder between objects and camera (§5.4.1: "a procedural placement of 3D objects between the objects
# and the camera") and keeps one annotated object per image, so each pose group is one object's poses.
extends: linemod
name: curriculum
description: Chapter-5 curriculum set - pose groups split into uniform, photo and junk-shop thirds
objects: {selection: cycle}
pose_groups: {size: 3, max_rotation_deg: 3.0, max_translation_mm: 30.0}
backgrounds: {save_object_rgba: true}
splits:
  train_uniform: {num_images: 99, overrides: [backgrounds.kind=uniform]}
  train_photos: {num_images: 99, overrides: [backgrounds.kind=photos]}
  train_junkshop: {num_images: 99, recipe: junkshop, overrides: [occluders.count_max=1, scene.targets_max=1]}
