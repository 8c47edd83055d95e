"""The dataset generator: recipe schema, frame planning and sampling, scene content, the per-frame
pipeline and ground truth, and the executors that drive the Blender workers.
"""
