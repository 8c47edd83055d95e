"""bench/bench_learning.py's pure parts: the shard subset a smaller training set uses and the transfer table."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_learning", ROOT / "bench" / "bench_learning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shard_subset_keeps_the_ids_so_the_last_shard_stays_held_out(bench, tmp_path):
    from synthgen.dataset import bop_io
    from synthgen.trainers.common import split_shards

    data = tmp_path / "lm3"
    for sid in range(6):
        shard = bop_io.shard_dir(data, "train_pbr", sid)
        shard.mkdir(parents=True)
        (shard / "scene_gt.json").write_text("{}")
    (data / "models").mkdir()
    (data / "camera.json").write_text("{}")
    bench.shard_subset(data, tmp_path / "lm3-600", [0, 1, 2, 5])
    bench.shard_subset(data, tmp_path / "lm3-600", [0, 1, 2, 5])  # a second call finds the links
    assert split_shards(tmp_path / "lm3-600") == ([0, 1, 2], [5])
    assert (tmp_path / "lm3-600" / "camera.json").is_symlink() and (tmp_path / "lm3-600" / "models").is_dir()


def test_transfer_table_sets_each_run_beside_the_benchmark_ar_of_its_seed(bench):
    def run(method, seed, ar, steps):
        return {"method": method, "seed": seed, "log": [{"steps": steps, "seconds": 60.0}] * 2,
                "held_out": {"add_s_0.10": 0.3, "median_re_deg": 12.0, "median_te_mm": 30.0, "ar": ar,
                             "box_iou_0.7": 0.9}}

    results = {"direct_pose": {"0": run("direct_pose", 0, 0.5, 63)},
               "transfer": {"lm1-wide": {"constant": {"ar": 0.02}, "direct_pose": {"0": run("direct_pose", 0, 0.38, 60)}}}}
    rows = bench.transfer_table(results).splitlines()
    assert rows[2].startswith("| lm1-wide | constant prediction |")
    assert rows[3] == "| lm1-wide | direct_pose | 0 | 2.0 | 120 | 0.300 | 12.0 | 30.0 | 0.380 | 0.900 | 0.500 | -0.120 |"
    assert "## Datasets the presets were not tuned on" in bench.transfer_section(results)
    assert bench.transfer_section({"direct_pose": {}}) == []


def test_a_runs_test_time_settings_reach_its_evaluations(bench, tmp_path):
    extra = ["threads=1", "detect.merge_gap=0", "voting.min_confidence=0.9", "epochs=3"]
    argv = bench.eval_argv("curriculum", tmp_path / "d", tmp_path / "c.pt", tmp_path / "o", 5, tmp_path / "det.pt", extra)
    assert "detect.merge_gap=0" in argv and "voting.min_confidence=0.9" in argv
    assert "epochs=3" not in argv and "threads=1" not in argv  # training keys stay with training; the bench sets threads
    assert argv.index("detect.merge_gap=0") > argv.index("detect.size=512")  # after the preset's: the run's wins
    assert "detect.merge_gap=0" not in bench.eval_argv("curriculum", tmp_path, tmp_path, tmp_path, 5, tmp_path)
