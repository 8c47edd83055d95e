"""Image quality at a recipe's render settings: PSNR on the object pixels against a high-sample reference.

    python bench/bench_quality.py [--recipes linemod,clutter,junkshop] [--frames 3] [--width 640]
        [--ref-samples N] [--arm "NAME: key=value ..."] [--whole-frame] ...
    python bench/bench_quality.py --peer TEST_DIR REF_A_DIR REF_B_DIR     # a peer's PNGs, scored the same way

For each recipe, the first ``--frames`` frames are planned as the renderer plans them. Each ``--arm``
(default: one arm, the recipe's own settings) renders them in its own Blender scene at the recipe's settings
plus the arm's overrides: what a dataset gets; the wall time of that render is the s/image printed (the
first frame, with Cycles' first scene sync, is printed apart). The reference is rendered once per frame
and cached: ``--ref-samples`` spp (default 1024, junkshop 4096: :data:`REFERENCE_SAMPLES`), no denoising, no
adaptive sampling, generous light transport (8 bounces of every kind, caustics, light tree), restricted to
the targets' box (Cycles samples a pixel the same way inside a render border, so the reference costs the box,
not the frame). PSNR is computed on the annotated targets' opaque pixels (object-index pass, alpha ~1),
after the frame's exposure, in display sRGB in [0, 1] (BlenderProc's side,
``../shared/peers/blenderproc/bench_quality.py``, is scored on the same pixels). ``--whole-frame`` renders the
reference over the whole frame instead and prints a second line, the PSNR on every pixel (what ``render.targets_first``
trades: the background at fewer samples).

A reference is itself noisy, and its noise caps every PSNR measured against it (a 1024-spp junk-shop
reference hid 1.7 dB of the default's PSNR on the frames it could judge). So it is rendered as two halves
of ``--ref-samples / 2`` spp with seeds independent of each other and of the tested frame's; the reference
is the mean of the two displayed halves, whose noise is a quarter of their mean squared difference. That
noise is printed as the reference's noise floor and taken out of the error for the corrected PSNR. A frame
whose floor is within ``FLOOR_MARGIN_DB`` of its raw PSNR is not judged (its corrected PSNR would be mostly
the noise estimate's own error): it is left out of the corrected mean, with a warning to raise
``--ref-samples``.

``--peer`` scores BlenderProc's side the same way: its frames from ``../shared/peers/blenderproc/bench_quality.py
MESH TEST N 64 1`` and two ``N 512 0`` halves. That script leaves Cycles' seed at 0, which would give both halves
(and the tested frames) the same samples, so the halves come from a copy that sets
``bpy.context.scene.cycles.seed`` (1 and 2) before its render call.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.generate.color import auto_exposure, linear_to_srgb  # noqa: E402
from synthgen.generate.config import load_recipe  # noqa: E402
from synthgen.models import load_models, rescale_to_diameter  # noqa: E402
from synthgen.generate.render import hull_vertices, split_jobs  # noqa: E402

from bench_scenes import camera  # noqa: E402  (LINEMOD intrinsics scaled to a width: one home, bench_scenes)

REFERENCE_MARGIN_PX = 4
# The junk shop's lamps and enclosed bounces need 4x the samples for a reference that judges every frame
# (at 1024 spp one of its first three frames had a 31.8 dB floor; at 4096 all three are judged, mean floor 44.1 dB).
REFERENCE_SAMPLES = {"junkshop": 4096}
DEFAULT_REFERENCE_SAMPLES = 1024
FLOOR_MARGIN_DB = 3.0  # a frame whose reference noise floor is closer than this to its PSNR is not judged
REFERENCE_TRANSPORT = ["render.max_bounces=8", "render.diffuse_bounces=8", "render.glossy_bounces=8",
                       "render.transmission_bounces=8", "render.caustics=true", "render.light_tree=true",
                       "render.denoise=false", "render.adaptive_threshold=0"]
CACHE = Path(os.environ.get("SYNTHGEN_CACHE", Path.home() / ".cache" / "synthgen")) / "bench_quality"


def psnr(test: np.ndarray, reference: np.ndarray, mask: np.ndarray, reference_noise: float = 0.0) -> float:
    """PSNR (dB) of two images in [0, 1] over the ``mask`` pixels; ``reference_noise``: the reference's own mean
    squared noise there, taken out of the error (nan when nothing is left). Example: ``psnr(a, b, index > 0)``."""
    mse = float(np.mean((test[mask] - reference[mask]) ** 2)) - reference_noise
    if mse <= 0:
        return float("inf") if reference_noise == 0 else float("nan")
    return 10.0 * np.log10(1.0 / mse)


def reference_noise(half_a: np.ndarray, half_b: np.ndarray, mask: np.ndarray) -> float:
    """Mean squared noise over ``mask`` of the average of two independent half-sample renders: a quarter of
    their mean squared difference. Example: ``reference_noise(display(a, e), display(b, e), mask)``."""
    return float(np.mean((half_a[mask] - half_b[mask]) ** 2)) / 4.0


def target_pixels(rgba: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Opaque pixels of annotated targets (object index > 0, alpha ~1: edge pixels blend with the film).

    Example: ``mask = target_pixels(rgba, index)``.
    """
    return (np.rint(index) > 0) & opaque(rgba)


def opaque(rgba: np.ndarray) -> np.ndarray:
    """Pixels with alpha ~1 (edge pixels blend with the transparent film). Example: ``opaque(rgba).sum()``."""
    return rgba[..., 3] >= 0.999


def display(rgba: np.ndarray, exposure: float) -> np.ndarray:
    """Linear premultiplied render -> exposed display sRGB in [0, 1] (what the JPEG stores, before quantisation)."""
    return linear_to_srgb(np.clip(rgba[..., :3] * exposure, 0.0, 1.0))


def reference_region(index: np.ndarray, width: int, height: int, whole_frame: bool = False) -> list[int]:
    """The targets' pixel box plus a margin, as a render region ``[x0, y0, x1, y1]`` (x1, y1 exclusive); the
    whole frame with ``whole_frame``. Example: ``reference_region(frame["index"], 320, 240)``."""
    if whole_frame:
        return [0, 0, width, height]
    ys, xs = np.nonzero(index > 0)
    m = REFERENCE_MARGIN_PX
    return [max(0, int(xs.min()) - m), max(0, int(ys.min()) - m), min(width, int(xs.max()) + 1 + m),
            min(height, int(ys.max()) + 1 + m)]


def _planned(recipe: str, frames: int, width: int, overrides: list[str]):
    cfg = load_recipe(recipe, [f"num_images={frames}", "progress=false", "labels.enabled=false", *camera(width),
                               *overrides])
    models = rescale_to_diameter(load_models(cfg.objects.source, obj_ids=cfg.objects.obj_ids), cfg.objects.diameter_mm)
    job = split_jobs(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models})[0]
    return cfg, models, job.planner


def _scene(cfg, models, planner):
    from synthgen.blender.scene import BlenderScene
    from synthgen.blender.scene_builders import scene_builder

    return BlenderScene(cfg, models, threads=cfg.render.threads or 2, builder=scene_builder(cfg, planner.blender_setup()))


def render_arm(recipe: str, frames: int, width: int, overrides: list[str]) -> list[dict]:
    """Render the frames at the recipe's settings plus ``overrides``: per frame ``spec``, seconds, rgba, index
    and exposure. Example: ``render_arm("linemod", 2, 320, ["render.samples=128"])``."""
    cfg, models, planner = _planned(recipe, frames, width, overrides)
    scene = _scene(cfg, models, planner)
    out = []
    for i in range(frames):
        spec = planner.plan(i)
        planned = copy.deepcopy(spec)  # before rendering: physics settles ``spec`` in place
        t0 = time.perf_counter()
        rgba, _, index = scene.render(spec)
        seconds = time.perf_counter() - t0
        exposure = cfg.render.exposure * (auto_exposure(rgba) if cfg.render.auto_exposure else 1.0)
        out.append({"spec": planned, "seconds": seconds, "rgba": rgba, "index": index, "exposure": exposure})
    scene.close()
    return out


def half_samples(samples: int) -> int:
    """spp of each of a ``samples``-spp reference's two halves (so ``2 * half_samples(n)`` is what is rendered)."""
    return max(1, samples // 2)


def references(recipe: str, frames: list[dict], width: int, samples: int, common: list[str],
               whole_frame: bool = False) -> list[tuple]:
    """``(half_a, half_b, index)`` of each frame's reference over its targets' box (``whole_frame``: over the whole
    frame): two renders of ``samples / 2`` spp with independent seeds (their mean is the reference), cached by
    plan, region and samples.

    ``common``: the overrides the frames were planned with (scene kind, light count...).

    Example: ``references("linemod", render_arm("linemod", 2, 320, []), 320, 1024, [])``.
    """
    cfg, models, planner = _planned(recipe, len(frames), width,
                                    [*common, *REFERENCE_TRANSPORT, f"render.samples={half_samples(samples)}"])
    scene, out = None, []
    for frame in frames:
        region = reference_region(frame["index"], frame["spec"].width, frame["spec"].height, whole_frame)
        halves = []
        # Seeds other than the frame's: with the frame's own seed the reference's first samples are the tested
        # render's, and their shared noise would read as quality. Each half starts from the planned frame:
        # rendering settles a frame's physics in place, and a second settling would move the objects.
        for offset in (1, 2):
            half_spec = copy.deepcopy(frame["spec"])
            half_spec.region = region
            half_spec.render_seed = (half_spec.render_seed + offset) % (2**31 - 1)
            halves.append(half_spec)
        key = hashlib.sha256(json.dumps([halves[0].to_dict(), samples, REFERENCE_TRANSPORT, "halves"],
                                        sort_keys=True).encode())
        path = CACHE / f"{recipe}-{key.hexdigest()[:20]}.npz"
        if not path.exists():
            scene = scene or _scene(cfg, models, planner)
            rgba_a, _, index = scene.render(halves[0])
            rgba_b, _, _ = scene.render(halves[1])
            CACHE.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, rgba_a=rgba_a, rgba_b=rgba_b, index=index)
        data = np.load(path)
        out.append((data["rgba_a"], data["rgba_b"], data["index"]))
    if scene is not None:
        scene.close()
    return out


def arm(text: str) -> tuple[str, list[str]]:
    """``"NAME: key=value ..."`` -> ``(NAME, [key=value, ...])``. Example: ``arm("spp128: render.samples=128")``."""
    name, _, rest = text.partition(":")
    return name.strip(), rest.split()


def score_frame(frame: dict, half_a: np.ndarray, half_b: np.ndarray, ref_index: np.ndarray,
                whole_frame: bool = False) -> tuple[float, float, float]:
    """``(raw PSNR, corrected PSNR or nan when not judged, reference noise floor)`` of a rendered ``frame`` (from
    :func:`render_arm`) against its reference halves, on the targets' opaque pixels (the union of their visible
    masks) or, with ``whole_frame`` (a whole-frame reference), on every pixel opaque in both.
    Example: ``score_frame(frames[0], *references(...)[0])``."""
    reference = 0.5 * (half_a + half_b)
    if whole_frame:
        mask = opaque(frame["rgba"]) & opaque(reference)
    else:
        mask = target_pixels(frame["rgba"], frame["index"]) & target_pixels(reference, ref_index)
    test, a, b = (display(x, frame["exposure"]) for x in (frame["rgba"], half_a, half_b))
    return score_display(test, a, b, mask)


def score_display(test: np.ndarray, a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[float, float, float]:
    """:func:`score_frame` on images already in display space: ``test`` against the mean of the reference halves
    ``a`` and ``b`` over ``mask``. Example: ``score_display(test, a, b, alpha == 1)``."""
    reference = 0.5 * (a + b)
    noise = reference_noise(a, b, mask)
    raw = psnr(test, reference, mask)
    floor = 10.0 * np.log10(1.0 / noise) if noise > 0 else float("inf")
    corrected = psnr(test, reference, mask, noise) if floor >= raw + FLOOR_MARGIN_DB else float("nan")
    return raw, corrected, floor


def score_peer(test_dir: Path, half_a_dir: Path, half_b_dir: Path) -> list[tuple[float, float, float]]:
    """:func:`score_frame` for a peer's frames saved as display-sRGB RGBA PNGs (the BlenderProc side,
    ``../shared/peers/blenderproc/bench_quality.py``): each PNG of ``test_dir`` against the same-named PNGs of the
    two reference-half folders, over the pixels opaque in all three (its one object on transparent film).
    Example: ``score_peer(Path("bp/test"), Path("bp/ref_a"), Path("bp/ref_b"))``."""
    import cv2  # only the peer side reads PNGs

    def read(path: Path) -> np.ndarray:
        bgra = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if bgra is None or bgra.ndim != 3 or bgra.shape[2] != 4:
            raise SystemExit(f"bench_quality: {path} is not an RGBA PNG")
        return cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA).astype(np.float64) / 255.0

    scores = []
    for path in sorted(test_dir.glob("*.png")):
        test, a, b = (read(d / path.name) for d in (test_dir, half_a_dir, half_b_dir))
        mask = opaque(test) & opaque(a) & opaque(b)
        scores.append(score_display(test[..., :3], a[..., :3], b[..., :3], mask))
    if not scores:
        raise SystemExit(f"bench_quality: no PNG in {test_dir}")
    return scores


def report(label: str, scores: list[tuple[float, float, float]], ref_samples: int, seconds: list[float]) -> None:
    """Print one RESULT line (s/image when ``seconds`` are known, raw and corrected PSNR, the reference's floor) and
    a warning per frame the reference cannot judge. Example: ``report("linemod [recipe] 640px", scores, 1024, [])``."""
    raw, corrected, floors = (np.array(v) for v in zip(*scores))
    judged = np.isfinite(corrected)
    steady = seconds[1:] or seconds
    timing = f"{np.mean(steady):.2f} s/image (first frame {seconds[0]:.2f} s), " if seconds else ""
    print(f"RESULT {label}: {timing}PSNR {np.mean(raw):.2f} dB (per frame {' '.join(f'{v:.1f}' for v in raw)}) "
          f"vs {ref_samples} spp, whose noise floor is {np.mean(floors):.1f} dB; without "
          f"the reference's noise {np.mean(corrected[judged]) if judged.any() else float('nan'):.2f} dB "
          f"({judged.sum()} of {len(judged)} frames judged)", flush=True)
    for k in np.flatnonzero(~judged):
        print(f"  frame {k}: the reference's noise floor ({floors[k]:.1f} dB) is within {FLOOR_MARGIN_DB:.0f} dB "
              f"of its PSNR ({raw[k]:.1f} dB), so the reference cannot judge it: raise --ref-samples")


def main() -> int:
    """Print s/image and object-pixel PSNR per recipe and arm. Example: ``python bench/bench_quality.py --frames 2``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", default="linemod,clutter,junkshop")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--ref-samples", type=int, default=None, help="reference spp (default: 1024; junkshop 4096)")
    ap.add_argument("--arm", action="append", default=[], help='"NAME: key=value ..." settings under test')
    ap.add_argument("--common", default="", help="overrides for every arm (e.g. a BOP-shaped scene)")
    ap.add_argument("--whole-frame", action="store_true",
                    help="reference the whole frame and also print the PSNR on every pixel")
    ap.add_argument("--peer", nargs=3, type=Path, metavar=("TEST", "REF_A", "REF_B"),
                    help="score a peer's PNG folders instead: its frames and its two reference halves (own seeds)")
    args = ap.parse_args()
    if args.peer:
        report(f"peer {args.peer[0]}", score_peer(*args.peer), args.ref_samples or DEFAULT_REFERENCE_SAMPLES, [])
        return 0
    arms = [arm(a) for a in args.arm] or [("recipe", [])]
    for recipe in args.recipes.split(","):
        for name, overrides in arms:
            frames = render_arm(recipe, args.frames, args.width, args.common.split() + overrides)
            ref_samples = args.ref_samples or REFERENCE_SAMPLES.get(recipe, DEFAULT_REFERENCE_SAMPLES)
            seconds = [f["seconds"] for f in frames]
            # A whole-frame reference also holds the targets' pixels: one reference scores both.
            refs = references(recipe, frames, args.width, ref_samples, args.common.split(), args.whole_frame)
            for whole in (False, True) if args.whole_frame else (False,):
                scores = [score_frame(frame, *ref, whole) for frame, ref in zip(frames, refs)]
                report(f"{recipe} [{name}] {args.width}px, {'whole frame' if whole else 'target pixels'}", scores,
                       2 * half_samples(ref_samples), seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
