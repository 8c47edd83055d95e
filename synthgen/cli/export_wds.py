"""``synthgen export-wds``: a BOP split as imagewise webdataset shards.

The command line only: the work is done by :mod:`synthgen.dataset.wds`.
"""

from __future__ import annotations


from pathlib import Path
from synthgen.cli.args import OneLineParser, usage_error
from synthgen.errors import SynthgenError
from synthgen.dataset.shards import declared_splits
from synthgen.dataset.wds import export_wds


def main(argv=None) -> int:
    """``synthgen export-wds DIR OUT [--split S] [--per-shard N]``; returns the exit code (2 on bad input).

    Example: ``main(["out/lm", "out/lm_wds", "--per-shard", "500"])``.
    """
    parser = OneLineParser(prog="synthgen export-wds", description="Export a BOP split as webdataset tar shards.")
    parser.add_argument("dataset", metavar="DIR")
    parser.add_argument("out", metavar="OUT")
    parser.add_argument("--split", default=None, help="split folder (default: the dataset's first split)")
    parser.add_argument("--per-shard", type=int, default=1000, dest="per_shard", metavar="N")
    args = parser.parse_or_exit_code(argv, "export-wds")
    if isinstance(args, int):
        return args
    try:
        split = args.split or declared_splits(args.dataset)[0]
        summary = export_wds(args.dataset, args.out, split=split, max_samples_per_shard=args.per_shard)
    except SynthgenError as exc:
        return usage_error("export-wds", exc)
    print(f"webdataset: {Path(summary['out_dir']).resolve()}")
    print(f"samples: {summary['num_samples']} in {summary['num_shards']} shard(s) of up to {args.per_shard}")
    print(f"key_to_shard: {summary['key_to_shard']}")
    print(f"time: {summary['seconds']:.2f} s")
    return 0
