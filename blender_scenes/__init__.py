"""Scene builders for recipes (Python run inside the Blender worker).

The single-object recipes (``linemod``, ``voc``) need no builder: ``synthgen.blender.scene`` poses
the object, camera and lights itself. The cluttered-scene builders of the scenes issue (tabletop
physics clutter, the procedural ``junkshop`` interior, user ``.blend`` files) will live here.
"""
