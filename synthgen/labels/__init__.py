"""Viewpoint-aspect classes and keypoints of object models, and their per-dataset label files.
"""
