"""``synthgen export-coco``: COCO instance annotations of a BOP split.

The command line only: the work is done by :mod:`synthgen.dataset.coco`.
"""

from __future__ import annotations


from pathlib import Path
from synthgen.cli.args import OneLineParser, usage_error
from synthgen.errors import SynthgenError
from synthgen.dataset.coco import export_coco
from synthgen.dataset.shards import declared_splits


def main(argv=None) -> int:
    """``synthgen export-coco DIR OUT.json [--split NAME]``; returns the exit code (2 on bad input).

    Example: ``main(["out/lm", "out/lm_coco.json", "--split", "train_pbr"])``.
    """
    parser = OneLineParser(prog="synthgen export-coco",
                           description="Export a BOP split as COCO instance annotations (for 2D detectors).")
    parser.add_argument("dataset", metavar="DIR")
    parser.add_argument("out", metavar="OUT.json")
    parser.add_argument("--split", default=None, help="split folder (default: the dataset's first split)")
    args = parser.parse_or_exit_code(argv, "export-coco")
    if isinstance(args, int):
        return args
    try:
        split = args.split or declared_splits(args.dataset)[0]
        summary = export_coco(args.dataset, args.out, split=split)
    except SynthgenError as exc:
        return usage_error("export-coco", exc)
    print(f"coco: {Path(summary['out']).resolve()} (images relative to {Path(args.dataset).resolve()})")
    print(f"images: {summary['num_images']}, annotations: {summary['num_annotations']}, "
          f"categories: {summary['num_categories']}, instances with nothing visible left out: {summary['left_out']}")
    print(f"time: {summary['seconds']:.2f} s")
    return 0
