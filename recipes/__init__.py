"""The shipped recipes: one YAML file per recipe, installed as ``synthgen.recipes`` package data.

This folder holds data only: :func:`synthgen.generate.config.shipped_recipes_dir` is where it is installed, and
:func:`synthgen.generate.config.find_recipe` looks recipes up here by name (``recipe=linemod`` is ``linemod.yaml``).
"""
