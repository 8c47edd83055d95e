"""The installed layout: every package and data file of the checkout is in pyproject's package list."""

from __future__ import annotations

import fnmatch
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

from synthgen.generate.config import find_recipe, shipped_recipes_dir
from synthgen.trainers.configs import shipped_config, shipped_configs

from .conftest import ROOT

SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _folders() -> dict[str, Path]:
    """Import name -> checkout folder of every top-level package root pyproject maps."""
    return {"synthgen": ROOT / "synthgen", **{name: ROOT / d for name, d in SETUPTOOLS["package-dir"].items()}}


def test_every_package_of_the_checkout_is_listed_under_synthgen():
    found = set()
    for name, folder in _folders().items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder)
            found.add(".".join((name, *rel.parts)) if rel.parts else name)
    assert sorted(found) == sorted(SETUPTOOLS["packages"])
    assert all(p == "synthgen" or p.startswith("synthgen.") for p in SETUPTOOLS["packages"])


def test_every_data_file_is_shipped_as_package_data():
    patterns = SETUPTOOLS["package-data"]
    for package in SETUPTOOLS["packages"]:
        folder = _folders()[package] if package in _folders() else None
        if folder is None:  # a subpackage inside its parent's folder
            parent = max((n for n in _folders() if package.startswith(n + ".")), key=len)
            folder = _folders()[parent].joinpath(*package[len(parent) + 1:].split("."))
        for path in folder.iterdir():
            if path.is_file() and path.suffix not in (".py", ".pyc"):
                assert any(fnmatch.fnmatch(path.name, pat) for pat in patterns.get(package, [])), \
                    f"{path.relative_to(ROOT)} is not package data of {package}"


def test_shipped_recipes_and_configs_resolve_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no ./recipes here: the names resolve through importlib.resources
    recipes = sorted((ROOT / "recipes").glob("*.yaml"))
    assert recipes and shipped_recipes_dir().resolve() == (ROOT / "recipes").resolve()
    for path in recipes:
        assert find_recipe(path.stem).resolve() == path.resolve()
    configs = sorted((ROOT / "trainers" / "configs").glob("*.yaml"))
    assert shipped_configs() == [p.stem for p in configs]
    for path in configs:
        assert shipped_config(path.stem).resolve() == path.resolve()
    assert shipped_config("nope") is None and shipped_config("configs/direct_pose") is None


def test_a_checkout_on_pythonpath_maps_its_own_folders(tmp_path):
    """PYTHONPATH=other-checkout imports that checkout's trainers/, not the installed (editable) one's."""
    other = tmp_path / "other"
    for rel in ("pyproject.toml", "synthgen/__init__.py", *(f"{d}/__init__.py" for d in SETUPTOOLS["package-dir"].values())):
        (other / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, other / rel)
    code = "import synthgen.trainers, synthgen.recipes; print(synthgen.trainers.__file__); print(synthgen.recipes.__file__)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                            env={**os.environ, "PYTHONPATH": str(other)})
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [str(other / "trainers" / "__init__.py"), str(other / "recipes" / "__init__.py")]
