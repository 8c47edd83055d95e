# LINEMOD-style objects over photo backgrounds (thesis §3.4.3, §4.5.4). Point backgrounds.dir at a
# COCO/VOC-like image folder; left empty, the embedded procedural clutter generator is used, so the
# recipe runs without downloads. The object-only RGBA is kept for re-pasting a new background per batch.
extends: linemod
name: voc
description: LINEMOD-style objects on photo backgrounds (procedural clutter when backgrounds.dir is empty)
backgrounds:
  kind: photos
  dir: ""
  color_match: 0.0
  save_object_rgba: true
