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
