"""``synthgen validate``: check a dataset against the BOP layout and semantics.

The command line only: the work is done by :mod:`synthgen.dataset.validate`.
"""

from __future__ import annotations

import sys

from synthgen.cli.args import OneLineParser
from synthgen.dataset.geometry_check import MIN_PIXELS, check_geometry
from synthgen.dataset.shards import declared_splits
from synthgen.dataset.validate import validate_split


def main(argv=None) -> int:
    """CLI: ``validate DIR [--split train_pbr] [--geometry]``; prints problems and a summary, returns 0 if valid else 1.

    Example: ``sys.exit(main(["out/lm_pbr"]))``.
    """
    ap = OneLineParser(prog="synthgen validate", description="Check a scenewise BOP dataset.")
    ap.add_argument("root", help="dataset folder (holds camera.json, models/, <split>/)")
    ap.add_argument("--split", default=None,
                    help="split folder to check (default: every split of a synthgen dataset, else train_pbr)")
    ap.add_argument("--geometry", action="store_true",
                    help="also compare every instance's mask/ (and depth) with the silhouette its scene_gt pose "
                         "gives the models/ mesh (IoU, centroid offset, depth error)")
    ap.add_argument("--min-pixels", type=int, default=MIN_PIXELS,
                    help=f"--geometry holds instances of at least this many mask pixels to the limits "
                         f"(default {MIN_PIXELS})")
    args = ap.parse_or_exit_code(argv, "validate")
    if isinstance(args, int):
        return args
    problems, stats = [], {"shards": 0, "images": 0, "annotations": 0}
    for split in [args.split] if args.split else declared_splits(args.root):
        found, counts = validate_split(args.root, split)
        problems += found
        stats = {k: stats[k] + counts[k] for k in stats}
        if args.geometry and not found:
            report = check_geometry(args.root, split)
            problems += [f"{split}/{line}" for line in report.failures(args.min_pixels)]
            print(f"geometry {split}: {report.summary(args.min_pixels)}")
    for line in problems:
        print(line)
    summary = f"{stats['shards']} shard(s), {stats['images']} image(s), {stats['annotations']} annotation(s)"
    if problems:
        print(f"INVALID: {len(problems)} problem(s) in {args.root} ({summary})", file=sys.stdout)
        return 1
    print(f"OK: {args.root} is a valid BOP dataset ({summary})")
    return 0
