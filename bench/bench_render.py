"""Rendering throughput and worker memory of the ``linemod`` recipe at 640x480.

    python bench/bench_render.py [--frames 20] [--rss-frames 300] [--workers 1] [--samples 64]
    python bench/bench_render.py --mesh PART.ply --peer BPROC_DIR [--frames 40] [--peer-frames 6] [--repeats 2] \
        --skip-compare --rss-frames 0

Prints images/s and s/image for full-frame vs region rendering (same frames, same settings), then
the RSS of one worker over a long run (after frame 1, 10%, 50%, 100% and the peak). Process start
and scene build are included in the wall time, as a user sees them.

``--mesh`` renders that object (a PLY in mm) instead of the builtin ones; ``--peer`` (a BlenderProc 2.8
folder set up by ``../shared/peers/blenderproc/recipe.sh``) then also runs BlenderProc's linemod-shaped scene
(``bench_linemod.py``, same mesh, LINEMOD camera and pose range, 64 spp, its render time only) after each
synthgen run, ``--repeats`` times interleaved, and prints the medians and the ratio of images/s.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.generate.config import load_recipe  # noqa: E402
from synthgen.labels.prepare import prepare_labels  # noqa: E402
from synthgen.models import load_models  # noqa: E402
from synthgen.generate.render import render_dataset  # noqa: E402


PEER_SCRIPT = Path(__file__).resolve().parent.parent.parent / "shared" / "peers" / "blenderproc" / "bench_linemod.py"


def run(out: Path, frames: int, extra: list[str]):
    cfg = load_recipe("linemod", [f"out={out}", f"num_images={frames}", "progress=false", *extra])
    return render_dataset(cfg)


def run_peer(peer: Path, mesh: Path, out: Path, frames: int, samples: int) -> float:
    """BlenderProc's linemod-shaped scene on ``mesh``: its printed render-only s/image.

    Example: ``run_peer(Path("bproc"), Path("part.ply"), Path("/tmp/bp"), 6, 64)``.
    """
    cmd = [str(peer / "cli" / "bin" / "blenderproc"), "run", str(PEER_SCRIPT), str(mesh), str(out), str(frames),
           str(samples), "--custom-blender-path", str(peer)]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=out.parent)
    found = re.search(r"BPBENCH .*s_per_image=([0-9.]+)", result.stdout)
    if result.returncode != 0 or not found:
        raise SystemExit(f"BlenderProc run failed (exit {result.returncode}): {result.stderr.strip()[-500:]}")
    return float(found.group(1))


def side_by_side(args, common: list[str], tmp: Path) -> None:
    """``--peer``: synthgen's whole pipeline and BlenderProc's render, interleaved ``--repeats`` times."""
    ours, theirs = [], []
    for k in range(args.repeats):
        s = run(tmp / f"ours{k}", args.frames, common + ["render.region=true"])
        ours.append(s.seconds / s.images_rendered)
        theirs.append(run_peer(args.peer, args.mesh, tmp / f"peer{k}", args.peer_frames, args.samples))
        print(f"round {k + 1}: synthgen {ours[-1]:.3f} s/image (whole pipeline, {s.images_rendered} images), "
              f"BlenderProc {theirs[-1]:.3f} s/image (render only, {args.peer_frames} images)")
    a, b = statistics.median(ours), statistics.median(theirs)
    print(f"median: synthgen {a:.3f} s/image, BlenderProc {b:.3f} s/image -> {b / a:.1f}x BlenderProc's images/s")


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
    ap.add_argument("--mesh", type=Path, default=None, help="render this PLY (mm) instead of the builtin objects")
    ap.add_argument("--peer", type=Path, default=None, help="BlenderProc 2.8 folder: also time its linemod scene")
    ap.add_argument("--peer-frames", type=int, default=6, help="BlenderProc frames per run")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved synthgen/BlenderProc rounds (--peer)")
    args = ap.parse_args()
    # Labels are a one-time, cached cost per object: timed on their own below, off for throughput.
    common = [f"workers={args.workers}", f"render.samples={args.samples}", f"render.denoise={args.denoise}",
              "labels.enabled=false"]
    if args.mesh is not None:
        common += [f"objects.source={args.mesh.resolve()}", "objects.unit=mm"]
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
        if args.peer is not None:
            if args.mesh is None:
                raise SystemExit("--peer needs --mesh (the same object for both)")
            side_by_side(args, common, Path(tmp))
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
