"""PyTorch trainers for the thesis' three methods: one core, three methods that are its leaves.

Core (no method imported; :mod:`trainers.registry` picks a method by name, e.g. the one a checkpoint names):

* :mod:`trainers.config`: the trainer config (one base of the shared keys; Augment, Eval, Detect, PnP sections),
  loaded by the recipe engine (``extends:`` included) with its one-line errors; each method's own keys and their
  checks in :mod:`trainers.configs` (``configs/METHOD.py``, beside the shipped presets ``configs/NAME.yaml``);
* :mod:`trainers.cli`: the one command line, ``python -m synthgen.trainers.METHOD [train|eval] key=value ...``;
* :mod:`trainers.nets` and :mod:`trainers.mobilenetv2`: the networks' shared parts (backbone, segmentation head
  and its loss); :mod:`trainers.geometry`: rotations, projection and the one PnP call;
* :mod:`trainers.data` (datasets, crops, augmentation), :mod:`trainers.inference` (detection on full images, BOP
  splits), :mod:`trainers.evaluation` (the GT-box and detected-crop loops, one results writer and summary schema),
  :mod:`trainers.loop` (the training loop), :mod:`trainers.common` (checkpoints, logs, held-out split, seeding);
* :mod:`trainers.hard_samples`: hard samples of a keypoint regressor (occluders on keypoints or on the loss's
  saliency, keypoints left out of the loss, pose groups whose estimates disagree).

Methods (each its network, losses, targets, batch composition and decoding): :mod:`trainers.direct_pose`
(thesis ch. 3), :mod:`trainers.aspect_keypoints` (ch. 4), :mod:`trainers.curriculum` (ch. 5).

Example: ``python -m synthgen.trainers.direct_pose data=out/lm epochs=2``.
"""
