"""Are datasets byte-identical before and after a change? Hashes a tiny render of every shipped recipe.

    python bench/check_identical.py --write manifest.json              # before the change
    python bench/check_identical.py --compare manifest.json            # after it: exit 1 listing differences
    python bench/check_identical.py --source /tmp/base --write base.json   # render with another checkout

Each recipe is rendered with the same small overrides (a few images at 160x120 or 64x64, few samples, no
denoiser, small label settings, one worker) into a temporary folder with its own label cache, so labels are
computed, not read from ``~/.cache/synthgen``. The manifest maps ``RECIPE/relative/path`` to the sha256 of
every output file. Two renders of the same checkout differ in one place only: ``synthgen_recipe.yaml`` records
the output folder, so each file's copies of the output folder's path are replaced by ``<out>`` before hashing
(timings are printed, not written, and the worker logs under ``.synthgen_tmp/`` are removed when a run
completes, so no file is left out).
``--source DIR`` renders with the synthgen package of checkout ``DIR`` (default: this repository).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# 160x120 with LINEMOD's intrinsics scaled, the camera closer so objects still cover pixels (tests/conftest.py).
SMALL_CAMERA = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
                "camera.cy=60.3"]
COMMON = ["render.samples=4", "render.denoise=false", "progress=false", "workers=1", "labels.n_aspects=16",
          "labels.views=600", "labels.image_size=64"]

# Per shipped recipe: the overrides that keep its render small (same before and after a change).
RECIPE_OVERRIDES = {
    "linemod": [*SMALL_CAMERA, "views.r_min=330", "views.r_max=450", "num_images=2"],
    "voc": [*SMALL_CAMERA, "views.r_min=330", "views.r_max=450", "num_images=2"],
    "clutter": [*SMALL_CAMERA, "num_images=2", "scene.physics_frames=30"],
    "junkshop": [*SMALL_CAMERA, "num_images=2", "scene.layouts=1"],
    "cars": ["camera.width=64", "camera.height=64", "camera.fx=56", "camera.fy=56", "camera.cx=31.5",
             "camera.cy=31.5", "splits.train_pbr.num_images=2", "splits.val.num_images=1",
             "splits.test.num_images=1"],
    "curriculum": [*SMALL_CAMERA, "views.r_min=330", "views.r_max=450", "splits.train_uniform.num_images=3",
                   "splits.train_photos.num_images=3", "splits.train_junkshop.num_images=3"],
}


def shipped_recipes(source: Path) -> list[str]:
    """Names of the recipes shipped in checkout ``source``, sorted."""
    return sorted(p.stem for p in (source / "recipes").glob("*.yaml"))


def render_recipe(source: Path, recipe: str, out: Path, cache: Path) -> float:
    """Render ``recipe`` small into ``out`` with checkout ``source``'s synthgen; returns the wall time in s."""
    if recipe not in RECIPE_OVERRIDES:
        raise SystemExit(f"check_identical: no small overrides for shipped recipe '{recipe}'; add it to RECIPE_OVERRIDES")
    env = dict(os.environ, PYTHONPATH=str(source), SYNTHGEN_CACHE=str(cache))
    command = [sys.executable, "-m", "synthgen.cli", "render", f"recipe={recipe}", f"out={out}",
               *COMMON, *RECIPE_OVERRIDES[recipe]]
    start = time.perf_counter()
    # cwd=source: ``python -m`` puts the working folder ahead of PYTHONPATH, so run from the checkout that renders
    result = subprocess.run(command, env=env, cwd=source, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"check_identical: rendering {recipe} failed:\n{result.stderr}")
    return time.perf_counter() - start


def hash_tree(root: Path, prefix: str) -> dict[str, str]:
    """``prefix/relative/path`` -> sha256 of every file under ``root``, with ``root``'s path replaced by ``<out>``."""
    root_path = str(root).encode()
    return {f"{prefix}/{path.relative_to(root).as_posix()}":
            hashlib.sha256(path.read_bytes().replace(root_path, b"<out>")).hexdigest()
            for path in sorted(root.rglob("*")) if path.is_file()}


def build_manifest(source: Path, recipes: list[str]) -> dict[str, str]:
    """Render every recipe of ``recipes`` with checkout ``source`` and hash its outputs."""
    manifest = {}
    with tempfile.TemporaryDirectory(prefix="check-identical-") as tmp:
        for recipe in recipes:
            out = Path(tmp) / recipe
            seconds = render_recipe(source, recipe, out, Path(tmp) / f"cache-{recipe}")
            files = hash_tree(out, recipe)
            print(f"{recipe}: {len(files)} files in {seconds:.0f} s", flush=True)
            manifest.update(files)
    return manifest


def differences(expected: dict[str, str], actual: dict[str, str]) -> list[str]:
    """One line per file that is missing, new or different between two manifests."""
    lines = [f"missing: {name}" for name in sorted(expected.keys() - actual.keys())]
    lines += [f"new: {name}" for name in sorted(actual.keys() - expected.keys())]
    lines += [f"differs: {name}" for name in sorted(expected.keys() & actual.keys()) if expected[name] != actual[name]]
    return lines


def main() -> int:
    """Write or compare a manifest; exit 0 when identical (or written), 1 listing the differing files."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--write", type=Path, metavar="MANIFEST", help="render and write the manifest")
    action.add_argument("--compare", type=Path, metavar="MANIFEST", help="render and compare with the manifest")
    parser.add_argument("--source", type=Path, default=REPO, help="checkout whose synthgen renders (default: this one)")
    parser.add_argument("--recipes", nargs="*", help="only these recipes (default: every shipped recipe)")
    args = parser.parse_args()
    source = args.source.resolve()
    manifest = build_manifest(source, args.recipes or shipped_recipes(source))
    if args.write:
        args.write.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        print(f"wrote {len(manifest)} hashes to {args.write}")
        return 0
    expected = json.loads(args.compare.read_text())
    if args.recipes:
        expected = {name: digest for name, digest in expected.items() if name.split("/", 1)[0] in args.recipes}
    problems = differences(expected, manifest)
    print("\n".join(problems) if problems else f"identical: {len(manifest)} files")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
