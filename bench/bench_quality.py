"""Image quality at a recipe's render settings: PSNR on the object pixels against a high-sample reference.

    python bench/bench_quality.py [--recipes linemod,clutter,junkshop] [--frames 3] [--width 640]
                                  [--ref-samples 1024] [key=value ...]

For each recipe, the first ``--frames`` frames are planned as the renderer plans them and rendered in one
Blender scene twice: at the recipe's settings (plus any ``key=value`` overrides: what a dataset gets; the
wall time of that render is the s/image printed) and as a reference at ``--ref-samples`` spp without
denoising or adaptive sampling, restricted to the targets' box (Cycles samples a pixel the same way
inside a render border, so the reference costs the box, not the frame). PSNR is computed on the
annotated targets' pixels (object-index pass), after the frame's exposure, in display sRGB in [0, 1].
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.color import auto_exposure, linear_to_srgb  # noqa: E402
from synthgen.config import load_recipe  # noqa: E402
from synthgen.models import load_models, rescale_to_diameter  # noqa: E402
from synthgen.render import hull_vertices, split_jobs  # noqa: E402

REFERENCE_MARGIN_PX = 4


def camera(width: int) -> list[str]:
    """LINEMOD intrinsics scaled to ``width`` (4:3 images)."""
    s = width / 640.0
    return [f"camera.width={width}", f"camera.height={int(width * 3 / 4)}", f"camera.fx={572.4114 * s}",
            f"camera.fy={573.57043 * s}", f"camera.cx={325.2611 * s}", f"camera.cy={242.04899 * s}"]


def psnr(test: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) of two images in [0, 1] over the ``mask`` pixels. Example: ``psnr(a, b, index > 0)``."""
    mse = float(np.mean((test[mask] - reference[mask]) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def display(rgba: np.ndarray, exposure: float) -> np.ndarray:
    """Linear premultiplied render -> exposed display sRGB in [0, 1] (what the JPEG stores, before quantisation)."""
    return linear_to_srgb(np.clip(rgba[..., :3] * exposure, 0.0, 1.0))


def reference_region(index: np.ndarray, width: int, height: int) -> list[int]:
    """The targets' pixel box plus a margin, as a render region ``[x0, y0, x1, y1]`` (x1, y1 exclusive)."""
    ys, xs = np.nonzero(index > 0)
    m = REFERENCE_MARGIN_PX
    return [max(0, int(xs.min()) - m), max(0, int(ys.min()) - m), min(width, int(xs.max()) + 1 + m),
            min(height, int(ys.max()) + 1 + m)]


def reference_settings(scene, samples: int) -> dict:
    """Switch ``scene`` (a BlenderScene) to reference sampling; returns the settings to restore."""
    c = scene.scene.cycles
    saved = {"samples": c.samples, "use_adaptive_sampling": c.use_adaptive_sampling, "use_denoising": c.use_denoising}
    c.samples, c.use_adaptive_sampling, c.use_denoising = samples, False, False
    return saved


def measure(recipe: str, frames: int, width: int, ref_samples: int, overrides: list[str]) -> dict:
    """Render ``frames`` frames of ``recipe`` at its settings and at the reference; per-frame s and PSNR."""
    from synthgen.blender.scene import BlenderScene

    cfg = load_recipe(recipe, [f"num_images={frames}", "progress=false", "labels.enabled=false", *camera(width),
                               *overrides])
    models = rescale_to_diameter(load_models(cfg.objects.source, obj_ids=cfg.objects.obj_ids), cfg.objects.diameter_mm)
    job = split_jobs(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models})[0]
    layouts = [env.layout for env in job.planner.envs] if job.planner.envs[0] is not None else []
    scene = BlenderScene(cfg, models, threads=cfg.render.threads or 2, layouts=layouts)
    seconds, scores = [], []
    for i in range(frames):
        spec = job.planner.plan(i)
        ref_spec = copy.deepcopy(spec)  # before rendering: physics settles ``spec`` in place
        t0 = time.perf_counter()
        rgba, _, index = scene.render(spec)
        seconds.append(time.perf_counter() - t0)
        exposure = cfg.render.exposure * (auto_exposure(rgba) if cfg.render.auto_exposure else 1.0)
        ref_spec.region = reference_region(index, spec.width, spec.height)
        saved = reference_settings(scene, ref_samples)
        ref, _, ref_index = scene.render(ref_spec)
        for key, value in saved.items():
            setattr(scene.scene.cycles, key, value)
        mask = (np.rint(index) > 0) & (np.rint(ref_index) > 0)
        scores.append(psnr(display(rgba, exposure), display(ref, exposure), mask))
        print(f"  {recipe} frame {i}: {seconds[-1]:.2f} s, PSNR {scores[-1]:.2f} dB on {int(mask.sum())} px",
              flush=True)
    scene.close()
    return {"seconds": seconds, "psnr": scores}


def main() -> int:
    """Print s/image and object-pixel PSNR per recipe. Example: ``python bench/bench_quality.py --frames 2``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", default="linemod,clutter,junkshop")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--ref-samples", type=int, default=1024)
    ap.add_argument("overrides", nargs="*", help="recipe overrides key=value for the settings under test")
    args = ap.parse_args()
    for recipe in args.recipes.split(","):
        r = measure(recipe, args.frames, args.width, args.ref_samples, args.overrides)
        # The first frame includes Cycles' first scene sync; the mean over the others is the steady cost.
        steady = r["seconds"][1:] or r["seconds"]
        print(f"{recipe} {' '.join(args.overrides)}: {np.mean(steady):.2f} s/image (first {r['seconds'][0]:.2f}), "
              f"PSNR mean {np.mean(r['psnr']):.2f} dB (min {np.min(r['psnr']):.2f}) vs {args.ref_samples} spp",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
