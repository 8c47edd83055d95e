"""bench/keypoint_precision.py on a one-epoch aspect_keypoints network of the tiny dataset."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["image_size=64", "backbone.width_mult=0.35", "decoder.channels=[32,16,16,16]", "decoder.aspect_hidden=32",
         "voting.n_hypotheses=64", "progress=false", "workers=0", "threads=1"]


def _bench():
    spec = importlib.util.spec_from_file_location("keypoint_precision", ROOT / "bench" / "keypoint_precision.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.bpy
def test_keypoint_precision_reports_the_network_and_exact_pnp(tiny_dataset, tmp_path, capsys):
    from synthgen.trainers.aspect_keypoints import main

    run = tmp_path / "ak"
    assert main([f"data={tiny_dataset}", f"out={run}", "epochs=1", "batch_size=2", "holdout=0", *SMALL]) == 0
    capsys.readouterr()
    assert _bench().main([str(run / "checkpoints" / "last.pt"), str(tiny_dataset), "--shard", "1", "--crops", "3",
                          "--noise", "0,4"]) == 0
    out = capsys.readouterr().out
    angle = float(re.search(r"field angle error ([0-9.]+) deg", out).group(1))
    assert 0.0 <= angle <= 180.0
    assert "aspect right:" in out and "aspect wrong:" in out
    # The true keypoints give PnP the exact pose; noise of 4 px moves them by about 4.7 px (the median of |N(0, 4)^2|).
    exact = re.search(r"sigma 0 px \(median keypoint error 0.00 px\): [23] crops, median re ([0-9.]+) deg, te ([0-9.]+) mm, "
                      r"ADD\(-S\)@0.1d 1.00", out)
    assert exact, out
    assert float(exact.group(1)) < 0.1 and float(exact.group(2)) < 0.1
    noisy = float(re.search(r"sigma 4 px \(median keypoint error ([0-9.]+) px\)", out).group(1))
    assert 1.0 < noisy < 10.0
