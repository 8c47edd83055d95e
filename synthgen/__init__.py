"""synthgen: synthetic BOP-format training data for 6-DoF pose estimation, rendered with headless Blender.

Everything under ``synthgen`` except ``synthgen.blender`` is plain Python/numpy and imports without bpy.
"""

__version__ = "0.1.0"
