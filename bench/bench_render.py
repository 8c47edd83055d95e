"""Rendering throughput and worker memory of the ``linemod`` recipe at 640x480.

    python bench/bench_render.py [--frames 20] [--rss-frames 300] [--workers 1] [--samples 64]

Prints images/s and s/image for full-frame vs region rendering (same frames, same settings), then
the RSS of one worker over a long run (after frame 1, 10%, 50%, 100% and the peak). Process start
and scene build are included in the wall time, as a user sees them.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.generate.config import load_recipe  # noqa: E402
from synthgen.labels.prepare import prepare_labels  # noqa: E402
from synthgen.models import load_models  # noqa: E402
from synthgen.generate.render import render_dataset  # noqa: E402


def run(out: Path, frames: int, extra: list[str]):
    cfg = load_recipe("linemod", [f"out={out}", f"num_images={frames}", "progress=false", *extra])
    return render_dataset(cfg)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--rss-frames", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--denoise", default="true")
    ap.add_argument("--rss-samples", type=int, default=None, help="samples for the long RSS run (default: --samples)")
    ap.add_argument("--labels", action="store_true", help="also time the one-time aspect/keypoint labels")
    ap.add_argument("--recycle-after", type=int, default=None, help="render.recycle_after for the long run")
    ap.add_argument("--skip-compare", action="store_true", help="only the long RSS run")
    args = ap.parse_args()
    # Labels are a one-time, cached cost per object: timed on their own below, off for throughput.
    common = [f"workers={args.workers}", f"render.samples={args.samples}", f"render.denoise={args.denoise}",
              "labels.enabled=false"]
    with tempfile.TemporaryDirectory() as tmp:
        if args.labels:
            os.environ["SYNTHGEN_CACHE"] = str(Path(tmp) / "cache")
            cfg = load_recipe("linemod", [f"out={tmp}/labels"])
            models = load_models(cfg.objects.source)
            t0 = time.perf_counter()
            prepare_labels(models, cfg.labels, Path(tmp) / "labels", processes=os.cpu_count() or 1)
            print(f"labels (64 aspects + keypoint sets) for {len(models)} builtin objects: "
                  f"{time.perf_counter() - t0:.1f} s, once per object (cached)")
        print(f"linemod 640x480, {args.samples} spp, denoise={args.denoise}, workers={args.workers}")
        results = {}
        for name, region in (() if args.skip_compare else (("full-frame", "false"), ("region", "true"))):
            s = run(Path(tmp) / name, args.frames, common + [f"render.region={region}"])
            results[name] = s
            print(f"{name:>10}: {s.images_rendered} images in {s.seconds:.1f} s -> "
                  f"{s.images_per_second:.2f} images/s, {s.seconds / s.images_rendered:.3f} s/image, "
                  f"peak worker RSS {s.peak_worker_rss_mb:.0f} MiB")
        if results:
            speedup = results["region"].images_per_second / results["full-frame"].images_per_second
            print(f"region speed-up: {speedup:.1f}x")
        if args.rss_frames:
            samples = args.rss_samples or args.samples
            extra = [] if args.recycle_after is None else [f"render.recycle_after={args.recycle_after}"]
            s = run(Path(tmp) / "long", args.rss_frames, common + ["workers=1", "render.region=true",
                                                                   f"render.samples={samples}", *extra])
            rss = s.worker_rss_mb[0]
            marks = sorted({0, len(rss) // 10, len(rss) // 4, len(rss) // 2, 3 * len(rss) // 4, len(rss) - 1})
            trail = ", ".join(f"frame {i + 1}: {rss[i]:.0f}" for i in marks)
            print(f"worker RSS over {len(rss)} frames at {samples} spp (MiB): {trail}; peak {max(rss):.0f}; "
                  f"{s.images_per_second:.2f} images/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
