"""Only synthgen.blender imports bpy: every other module imports in a process without it."""

import pkgutil
import subprocess
import sys

import synthgen


def test_no_module_outside_synthgen_blender_imports_bpy():
    names = [m.name for m in pkgutil.walk_packages(synthgen.__path__, "synthgen.")
             if not m.name.startswith("synthgen.blender")]
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "assert 'bpy' not in sys.modules, 'bpy imported'\n"
            "print(len(sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "synthgen.render" in names and "synthgen.aspects" in names
