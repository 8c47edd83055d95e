"""``synthgen export-targets``: the BOP test targets (``test_targets_bop19.json``) of a split.

The command line only: the work is done by :mod:`synthgen.dataset.targets`.
"""

from __future__ import annotations

from pathlib import Path

from synthgen.cli.args import OneLineParser, usage_error
from synthgen.dataset.bop_io import TARGETS_FILE
from synthgen.dataset.shards import declared_splits
from synthgen.dataset.targets import VISIB_GT_MIN, export_targets
from synthgen.errors import SynthgenError

DESCRIPTION = (f"Write the BOP test targets of a split, DIR/{TARGETS_FILE}: one entry per (scene, image, object) "
               "with inst_count, the number of that object's instances visible enough. bop_toolkit's evaluation "
               "(eval_bop19_pose.py) and BOP methods' test loaders read it from the dataset root.")

MIN_VISIB_HELP = (f"an object is a target of an image when at least one of its instances has visib_fract >= F, "
                  f"and inst_count counts those instances (default {VISIB_GT_MIN}: what BOP's own {TARGETS_FILE} "
                  "files use, made by bop_toolkit's enumerate_test_targets.py, so scores compare with published "
                  "ones; 0 keeps every annotated instance, hidden ones included)")


def main(argv=None) -> int:
    """``synthgen export-targets DIR [--split NAME] [--min-visib-fract F] [--out PATH]``; returns the exit code
    (2 on bad input, nothing written).

    Example: ``main(["out/lm", "--split", "train_pbr"])``.
    """
    parser = OneLineParser(prog="synthgen export-targets", description=DESCRIPTION)
    parser.add_argument("dataset", metavar="DIR", help="dataset folder (holds camera.json, models/, <split>/)")
    parser.add_argument("--split", default=None,
                        help="split folder (default: the dataset's first split, from its synthgen_dataset.json; "
                             "train_pbr for a dataset synthgen did not write)")
    parser.add_argument("--min-visib-fract", type=float, default=VISIB_GT_MIN, metavar="F", help=MIN_VISIB_HELP)
    parser.add_argument("--out", default=None, metavar="PATH",
                        help=f"where to write the file (default: DIR/{TARGETS_FILE}, where BOP tools look)")
    args = parser.parse_or_exit_code(argv, "export-targets")
    if isinstance(args, int):
        return args
    try:
        summary = export_targets(args.dataset, args.split or declared_splits(args.dataset)[0], args.min_visib_fract,
                                 args.out)
    except SynthgenError as exc:
        return usage_error("export-targets", exc)
    print(f"targets: {Path(summary['out']).resolve()} ({summary['split']})")
    print(f"images: {summary['images']}, targets: {summary['targets']}, instances: {summary['instances']}, "
          f"instances below visib_fract {args.min_visib_fract} left out: {summary['left_out']}")
    return 0
