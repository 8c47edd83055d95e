"""Only synthgen.blender imports bpy: every other module imports in a process without it."""

import pkgutil
import subprocess
import sys

import synthgen
import synthgen.blender_scenes
import synthgen.trainers


def test_no_module_outside_synthgen_blender_imports_bpy():
    """The scene kinds (``blender_scenes/``) and the trainers (``trainers/``), checkout folders of their own, included."""
    names = [m.name for package in (synthgen, synthgen.blender_scenes, synthgen.trainers)
             for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
             if not m.name.startswith("synthgen.blender.") and m.name != "synthgen.blender"]
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "assert 'bpy' not in sys.modules, 'bpy imported'\n"
            "print(len(sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "synthgen.generate.render" in names and "synthgen.labels.aspects" in names and "synthgen.blender_scenes.junkshop" in names \
        and "synthgen.trainers.aspect_keypoints" in names


def _relative_imports(path, level: int = 1) -> set[str]:
    """The ``synthgen.trainers`` modules a trainers/ file imports (``from .x import``, ``from . import x``,
    ``synthgen.trainers.x``), at any depth of the file (function-level imports too); ``level``: the dots that reach
    ``synthgen.trainers`` from the file's package (2 in ``trainers/configs/``)."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == level:
                found |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
            elif node.module and node.module.startswith("synthgen.trainers."):
                found.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[2] for a in node.names if a.name.startswith("synthgen.trainers.")}
    return found


def test_trainer_methods_are_leaves_of_one_core():
    """No method module imports another, and no core module imports a method: the registry picks one by name."""
    from pathlib import Path

    from synthgen.trainers.registry import METHODS

    folder = Path(synthgen.trainers.__path__[0])
    files = {p.stem: p for p in folder.glob("*.py") if p.stem != "__init__"}
    assert set(METHODS) <= set(files), METHODS
    for name, path in files.items():
        imported = _relative_imports(path) & set(METHODS) - {name}
        role = "method" if name in METHODS else "core module"
        assert not imported, f"{role} {name} imports method(s) {sorted(imported)}"


def test_method_config_schemas_import_no_method():
    """A method's keys (``trainers/configs/METHOD.py``) are read by the core's config engine: they import no method."""
    from pathlib import Path

    from synthgen.trainers.registry import METHODS

    folder = Path(synthgen.trainers.__path__[0]) / "configs"
    schemas = {p.stem: p for p in folder.glob("*.py") if p.stem != "__init__"}
    assert set(METHODS) <= set(schemas), sorted(schemas)
    for name, path in schemas.items():
        imported = _relative_imports(path, level=2) & set(METHODS)
        assert not imported, f"configs/{name}.py imports method(s) {sorted(imported)}"
