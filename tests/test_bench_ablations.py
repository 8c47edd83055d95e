"""bench/bench_ablations.py's pure parts: whether an arm has converged, and the verdict's scope."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ablations():
    sys.path.insert(0, str(ROOT / "bench"))  # it imports bench_learning beside it
    spec = importlib.util.spec_from_file_location("bench_ablations", ROOT / "bench" / "bench_ablations.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _rows(*curves, key="val_median_re_deg"):
    return [{"log": [{"epoch": e, key: v, "loss": 1.0} for e, v in enumerate(curve)]} for curve in curves]


def test_last_quarter_drop(ablations):
    assert ablations.last_quarter_drop([9, 6, 5, 4]) == (pytest.approx(0.2), 2, 3)
    assert ablations.last_quarter_drop([40, 30, 20, 19, 19, 19, 19, 19]) == (0.0, 5, 7)


def test_an_arm_still_improving_has_not_converged_and_the_verdict_says_so(ablations):
    flat = _rows([80, 40, 30, 30, 30, 30, 30, 30], [80, 42, 31, 30, 30, 30, 30, 30])
    falling = _rows([80, 60, 50, 45, 40, 35, 30, 25], [80, 60, 50, 45, 40, 35, 30, 26])
    assert ablations.converged(ablations.convergence({"a": flat}))
    assert not ablations.converged(ablations.convergence({"a": flat, "b": falling}))
    what, drop, first, last = ablations.convergence({"b": falling})["b"]
    assert what == "held-out median rotation error" and (first, last) == (5, 7) and drop == pytest.approx(10 / 35, abs=0.02)
    # Without a held-out value per epoch the training loss is the judge.
    assert ablations.convergence({"c": _rows([3.0, 2.0], key="other")})["c"][0] == "training loss"
    lines = ablations.convergence_lines("regularizer", ablations.convergence({"a": flat, "b": falling}), {})
    assert "`a` held-out median rotation error fell 0% over epochs 5-7 (converged)" in lines[0]
    assert "(not converged)" in lines[0] and len(lines) == 1  # no learning benchmark results: no comparison line
