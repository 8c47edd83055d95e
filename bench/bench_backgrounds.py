"""Milliseconds per 640x480 background: photo crops (50 temporary JPEGs), procedural, uniform; compositing.

    python bench/bench_backgrounds.py [--n 100] [--width 640] [--height 480]

The photos are 50 procedural images saved as JPEG (quality 90) at COCO-like sizes in a temp dir.
"photo" uses the default 32-image cache (so some draws decode, some hit), "photo, no cache" decodes
every draw (a 100k-image COCO folder behaves like this).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.generate.backgrounds import (  # noqa: E402
    PhotoBackgrounds,
    composite,
    object_rgba,
    paste_object,
    procedural_background,
    uniform_background,
)


def ms_per_call(fn, n: int) -> float:
    fn(0)  # warm-up
    t0 = time.perf_counter()
    for i in range(n):
        fn(i + 1)
    return (time.perf_counter() - t0) / n * 1000.0


def make_photos(folder: Path, count: int = 50):
    sizes = [(640, 480), (480, 640), (500, 375), (640, 427), (427, 640)]
    for i in range(count):
        w, h = sizes[i % len(sizes)]
        img = procedural_background(np.random.default_rng(1000 + i), w, h)
        cv2.imwrite(str(folder / f"{i:012d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 90])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="backgrounds per measurement")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    W, H, n = args.width, args.height, args.n

    def rng(i):
        return np.random.default_rng(i)

    with tempfile.TemporaryDirectory() as tmp:
        make_photos(Path(tmp))
        photos = PhotoBackgrounds(tmp)
        cold = PhotoBackgrounds(tmp, cache_size=1)
        rows = [
            ("photo (50 JPEGs, cache 32)", ms_per_call(lambda i: photos.background(rng(i), W, H), n)),
            ("photo, no cache (decode each)", ms_per_call(lambda i: cold.background(rng(i), W, H), n)),
            ("procedural", ms_per_call(lambda i: procedural_background(rng(i), W, H), n)),
            ("uniform", ms_per_call(lambda i: uniform_background(rng(i), W, H), n)),
        ]
        t0 = time.perf_counter()
        photos.check()
        check_ms = (time.perf_counter() - t0) * 1000.0 / len(photos)

    a = np.zeros((H, W), np.float32)
    cv2.circle(a, (W // 2, H // 2), min(W, H) // 3, 1.0, -1)
    a = cv2.GaussianBlur(a, (0, 0), 2.0)
    rgba = np.dstack([a * 0.5, a * 0.3, a * 0.1, a])
    png = object_rgba(rgba)
    bg = procedural_background(rng(0), W, H)
    rows += [
        ("composite (premult linear over bg)", ms_per_call(lambda i: composite(rgba, bg), 20)),
        ("paste_object (straight RGBA PNG over bg)", ms_per_call(lambda i: paste_object(png, bg), 20)),
    ]
    print(f"{W}x{H}, {n} backgrounds each")
    for name, ms in rows:
        print(f"  {name:42s} {ms:7.2f} ms")
    print(f"  {'check() per file':42s} {check_ms:7.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
