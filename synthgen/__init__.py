"""synthgen: synthetic BOP-format training data for 6-DoF pose estimation, rendered with headless Blender.

Everything under ``synthgen`` except ``synthgen.blender`` is plain Python/numpy and imports without bpy.
Subpackages by concern: ``synthgen.generate`` (the dataset generator: recipe schema, planning, the per-frame
pipeline, executors), ``synthgen.dataset`` (BOP datasets on disk: I/O, the reader, shard layout, sidecar, checks,
exports), ``synthgen.labels`` (viewpoint aspects and keypoints), ``synthgen.pose`` (metrics, PnP, voting, BOP19
for the trainers), ``synthgen.cli`` (the ``synthgen`` command) and ``synthgen.blender`` (the bpy layer). The
modules at this level (``geometry``, ``raster``, ``models``, ``builtin_objects``, ``errors``, ``schema_help``)
are what they all share.

Example::

    from synthgen.generate.config import load_recipe
    from synthgen.generate.render import render_dataset

    render_dataset(load_recipe("linemod", ["out=out/lm", "num_images=4"]))

The repository's top-level ``recipes/``, ``trainers/`` and ``blender_scenes/`` are the subpackages
``synthgen.recipes``, ``synthgen.trainers`` and ``synthgen.blender_scenes`` (pyproject's ``package-dir``).
An install maps them; imported from a source checkout (``PYTHONPATH=checkout``, or another checkout's
editable install on the path), this package maps them to the folders of its own checkout.
"""

from __future__ import annotations

import sys
from importlib.machinery import ModuleSpec
from importlib.util import spec_from_file_location
from pathlib import Path

__version__ = "0.1.0"


def checkout_packages() -> dict[str, Path]:
    """``{import name: folder}`` of pyproject's ``package-dir`` when synthgen runs from a checkout, else ``{}``.

    Example: ``checkout_packages()["synthgen.trainers"]  # PosixPath('/src/synthgen/trainers')``.
    """
    pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
    if not pyproject.is_file():
        return {}
    import tomllib

    try:
        table = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-dir"]
    except (KeyError, TypeError, ValueError):
        return {}
    return {name: pyproject.parent / folder for name, folder in table.items() if name.startswith(__name__ + ".")}


class _CheckoutFinder:
    """Finds the mapped subpackages in the checkout this synthgen was imported from (ahead of any install)."""

    def __init__(self, folders: dict[str, Path]):
        self.folders = folders

    def find_spec(self, fullname: str, path=None, target=None) -> ModuleSpec | None:
        folder = self.folders.get(fullname)
        if folder is None or not (folder / "__init__.py").is_file():
            return None
        return spec_from_file_location(fullname, folder / "__init__.py", submodule_search_locations=[str(folder)])


_FOLDERS = checkout_packages()
if _FOLDERS and not any(isinstance(f, _CheckoutFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _CheckoutFinder(_FOLDERS))
