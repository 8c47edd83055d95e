"""Planning and rendering throughput of the scene recipes (occluded linemod, clutter, junkshop, cars).

    python bench/bench_scenes.py [--frames 8] [--width 640] [--samples N] [--recipes clutter,bop_shaped,junkshop]

For each recipe prints the planning time per frame (pure numpy: occluder re-draws on our z-buffer,
support ray casting, line-of-sight checks), then images/s, s/image and the peak worker RSS of a render
of ``--frames`` images at ``--width`` x 3/4 width (process start and scene build included), at the
recipe's own sample count unless ``--samples`` is given. ``bop_shaped`` is ``clutter`` shaped like
BlenderProc's BOP-challenge PBR scripts (six targets, no distractors, one point light), the scene of
``../shared/peers/blenderproc/bench_bop_pbr.py``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.generate.config import load_recipe  # noqa: E402
from synthgen.models import load_models, rescale_to_diameter  # noqa: E402
from synthgen.generate.render import hull_vertices, render_dataset, split_jobs  # noqa: E402

OCCLUDED = ["occluders.count_min=1", "occluders.count_max=2", "occluders.visib_min=0.4", "occluders.visib_max=0.8",
            "distractors.count_max=3"]
BOP_SHAPED = ["scene.targets_min=6", "scene.targets_max=6", "distractors.count_min=0", "distractors.count_max=0",
              "lights.count_min=1", "lights.count_max=1", "lights.types=[point]"]
RECIPES = {"occluded": ("linemod", OCCLUDED), "clutter": ("clutter", []), "bop_shaped": ("clutter", BOP_SHAPED),
           "junkshop": ("junkshop", []), "cars": ("cars", [])}


def camera(width: int) -> list[str]:
    """LINEMOD intrinsics scaled to ``width`` (cars: square images, its own focal length)."""
    s = width / 640.0
    return [f"camera.width={width}", f"camera.height={int(width * 3 / 4)}", f"camera.fx={572.4114 * s}",
            f"camera.fy={573.57043 * s}", f"camera.cx={325.2611 * s}", f"camera.cy={242.04899 * s}"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--samples", type=int, default=None, help="default: the recipe's own")
    ap.add_argument("--recipes", default=",".join(RECIPES))
    ap.add_argument("overrides", nargs="*", help="recipe overrides key=value for every recipe")
    args = ap.parse_args()
    for name in args.recipes.split(","):
        recipe, extra = RECIPES[name]
        with tempfile.TemporaryDirectory() as tmp:
            size = camera(args.width) if recipe != "cars" else [
                f"camera.width={args.width}", f"camera.height={args.width}", f"camera.fx={0.875 * args.width}",
                f"camera.fy={0.875 * args.width}", f"camera.cx={args.width / 2 - 0.5}", f"camera.cy={args.width / 2 - 0.5}",
                f"splits.train_pbr.num_images={args.frames}", "splits.val.num_images=4", "splits.test.num_images=4"]
            samples = [f"render.samples={args.samples}"] if args.samples else []
            cfg = load_recipe(recipe, [f"out={tmp}/ds", f"num_images={args.frames}", *samples,
                                       "progress=false", "labels.enabled=false", *size, *extra, *args.overrides])
            models = rescale_to_diameter(load_models(cfg.objects.source, obj_ids=cfg.objects.obj_ids), cfg.objects.diameter_mm)
            hulls = {m.obj_id: hull_vertices(m.vertices) for m in models}
            t0 = time.perf_counter()
            job = split_jobs(cfg, models, hulls)[0]
            t1 = time.perf_counter()
            for i in range(args.frames):
                job.planner.plan(i)
            t2 = time.perf_counter()
            summary = render_dataset(cfg)
            print(f"{name} {' '.join(args.overrides)}: environment {t1 - t0:.2f} s, planning {(t2 - t1) / args.frames:.3f} s/frame; "
                  f"render {summary.images_rendered} images {args.width}px {cfg.render.samples} spp in {summary.seconds:.1f} s "
                  f"-> {summary.images_per_second:.2f} images/s, {summary.seconds / max(1, summary.images_rendered):.2f} "
                  f"s/image, peak worker RSS {summary.peak_worker_rss_mb:.0f} MiB", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
