"""``synthgen inspect``: contact sheet, pose histograms and summary of a dataset.

The command line only: the work is done by :mod:`synthgen.dataset.inspection`.
"""

from __future__ import annotations

import sys

from synthgen.cli.args import OneLineParser
from synthgen.errors import SynthgenError
from synthgen.dataset.inspection import inspect_dataset
from synthgen.dataset.shards import declared_splits


def main(argv=None) -> int:
    """``synthgen inspect DIR [--out DIR] [--images N] [--seed S] [--split S] [--keypoints SET]``.

    Returns the exit code.

    Prints the summary and the paths written; a missing or invalid dataset prints one line
    ``synthgen: error: inspect: ...`` on stderr and returns 2.

    Example: ``main(["out/lm", "--images", "25"])``.
    """
    parser = OneLineParser(prog="synthgen inspect",
                     description="Contact sheet, pose histograms and summary of a BOP dataset.")
    parser.add_argument("dataset", metavar="DIR")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (default DIR/inspect)")
    parser.add_argument("--images", type=int, default=16, metavar="N", help="images on the contact sheet")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed for picking the images")
    parser.add_argument("--split", default=None, metavar="S",
                        help="split folder (default: the dataset's first split, usually train_pbr)")
    parser.add_argument("--keypoints", default=None, metavar="SET",
                        help="sidecar keypoint set to draw (default: thesis when present)")
    args = parser.parse_or_exit_code(argv, "inspect")
    if isinstance(args, int):
        return args
    try:
        split = args.split or declared_splits(args.dataset)[0]
        res = inspect_dataset(args.dataset, args.out, n_images=args.images, seed=args.seed, split=split,
                              keypoint_set=args.keypoints)
    except (SynthgenError, OSError) as exc:  # OSError: the output folder cannot be written
        print(f"synthgen: error: inspect: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
              file=sys.stderr)
        return 2
    print(res["summary_text"], end="")
    print(f"contact sheet: {res['contact_sheet']}")
    print(f"distributions: {res['distributions']}")
    print(f"summary: {res['summary']}")
    return 0
