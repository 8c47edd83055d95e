"""``executor=ray``: the same dataset as the local executor, also when a Blender worker is killed mid-chunk.

Each test renders the tiny dataset of ``tiny_dataset`` in this process through
:func:`synthgen.generate.render.render_dataset` with the recipe's executor swapped for a :class:`RayExecutor` on a
private local Ray instance (2 CPUs, tasks of 1 CPU), so no CLI wiring is needed.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from synthgen.generate import render
from synthgen.generate.config import load_recipe
from synthgen.generate.executor import Chunk, LocalExecutor, executor_for
from synthgen.generate.ray_executor import ClusterTooSmall, RayExecutor, RayNotInstalled, check_task_fits, run_ray

from .conftest import run_cli, tiny_overrides, wait_dead, worker_pids
from .test_render_runs import SAME_AS_TINY, dataset_digest


@pytest.fixture(scope="session")
def ray_module():
    """The ray module; skips (before the tiny dataset is rendered) when Ray is not installed."""
    return pytest.importorskip("ray")


def render_with_ray(monkeypatch, out: Path, *extra: str) -> tuple[render.RenderSummary, list]:
    """Render the tiny dataset into ``out`` with run_ray; returns the summary and the chunks used."""
    used = []

    class RecordingRay(RayExecutor):
        def run(self, chunks, *args):
            used.extend(chunks)
            return super().run(chunks, *args)

    monkeypatch.setattr(render, "executor_for",
                        lambda cfg: RecordingRay(local_num_cpus=2, num_cpus_per_task=1, max_in_flight=cfg.workers))
    summary = render.render_dataset(load_recipe("linemod", tiny_overrides(out, *SAME_AS_TINY, *extra)))
    return summary, used


@pytest.mark.bpy
def test_ray_gives_identical_dataset(ray_module, tiny_dataset, tmp_path, monkeypatch):
    out = tmp_path / "ray"
    summary, chunks = render_with_ray(monkeypatch, out, "workers=2")
    assert len(chunks) == 3  # [0, 1, 2], [3] of shard 0 and [4, 5] of shard 1: two tasks at a time
    assert summary.images_rendered == 6 and sum(len(r) for r in summary.worker_rss_mb) == 6
    assert dataset_digest(out) == dataset_digest(tiny_dataset)
    assert not ray_module.is_initialized()  # the local instance it started is shut down


@pytest.mark.bpy
def test_killed_worker_is_retried_and_dataset_identical(ray_module, tiny_dataset, tmp_path, monkeypatch):
    if not Path("/proc/self/environ").exists():
        pytest.skip("needs Linux /proc to find the Blender worker")
    out = tmp_path / "killed"
    log_dir = (out / ".synthgen_tmp" / "logs").resolve()
    first = out / ".synthgen_tmp" / "train_pbr" / "000000" / "frag" / "000000.json"
    killed: list[int] = []
    frags_at_kill: list[int] = []
    stop = threading.Event()

    def kill_after_first_frame() -> None:  # once, so only the first attempts die
        while not stop.is_set() and not first.exists():
            time.sleep(0.001)
        for pid in worker_pids(log_dir):  # shard 0's worker mid-chunk, and shard 1's busy or warm one
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
        for pid in killed:
            wait_dead(pid)
        frags_at_kill.append(len(list(first.parent.glob("[0-9]*.json"))))

    killer = threading.Thread(target=kill_after_first_frame, daemon=True)
    killer.start()
    try:
        summary, chunks = render_with_ray(monkeypatch, out, "workers=1")
    finally:
        stop.set()
        killer.join()
    assert [len(c.indices) for c in chunks] == [4, 2]
    assert killed, "no Blender worker was found to kill"
    assert frags_at_kill[0] < 4, "shard 0 finished before the kill; nothing was retried"
    # The retry rendered only the frames whose fragment did not exist yet.
    assert len(summary.worker_rss_mb[0]) == 4 - frags_at_kill[0]
    assert dataset_digest(out) == dataset_digest(tiny_dataset)


def test_missing_ray_is_one_line_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(ImportError) as info:
        run_ray([], {}, Path("unused"), lambda shard, index: None, lambda chunk: chunk)
    assert isinstance(info.value, RayNotInstalled)
    assert str(info.value) == "executor=ray needs Ray: pip install 'synthgen[ray]'"


@pytest.mark.bpy
def test_executor_ray_from_the_command_line(ray_module, tiny_dataset, tmp_path):
    out = tmp_path / "cli"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY, "executor=ray", "workers=2",
                                                                  "ray.local_num_cpus=2", "ray.num_cpus_per_task=1"))
    assert result.returncode == 0, result.stderr
    assert dataset_digest(out) == dataset_digest(tiny_dataset)


def test_a_cluster_too_small_stops_the_render_before_the_output_folder_exists(tmp_path):
    out = tmp_path / "small"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "executor=ray", "ray.local_num_cpus=1",
                                                                  "ray.num_cpus_per_task=2"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("synthgen: error: ") and "ray.num_cpus_per_task=2" in lines[0]
    assert not out.exists()  # no lock, no models, no labels: nothing was written


def test_executor_is_chosen_by_the_recipe():
    local = executor_for(load_recipe("linemod", ["workers=3"]))
    assert local == LocalExecutor(3)
    ray = executor_for(load_recipe("linemod", ["executor=ray", "workers=5", "ray.num_cpus_per_task=4",
                                               "ray.address=auto"]))
    assert ray == RayExecutor(address="auto", num_cpus_per_task=4, max_in_flight=5) and ray.render_threads == 4


def node(cpus: float, gpus: float = 0, alive: bool = True) -> dict:
    """One entry of ``ray.nodes()``."""
    return {"Alive": alive, "Resources": {"CPU": cpus, **({"GPU": gpus} if gpus else {})}}


def test_task_that_fits_no_node_names_the_key_to_change():
    check_task_fits([node(1), node(2)], 2, 0)
    check_task_fits([node(8, 1)], 8, 1)
    cases = [([node(1), node(1)], 2, 0, "ray.num_cpus_per_task=2, the largest node has 1 CPU"),
             ([node(8), node(4, alive=False)], 4, 1, "ray.num_gpus_per_task=1, the largest node has 0 GPU"),
             ([node(8, 0), node(1, 1)], 2, 1, "has 2 CPU and 1 GPU at once"),
             ([node(16, alive=False)], 2, 0, "the largest node has 0 CPU")]
    for nodes, cpus, gpus, words in cases:
        with pytest.raises(ClusterTooSmall, match=words) as info:
            check_task_fits(nodes, cpus, gpus)
        assert len(str(info.value).splitlines()) == 1 and info.value.exit_code == 2


def test_run_ray_stops_at_once_when_no_node_has_the_cpus(ray_module, tmp_path):
    planned = []
    with pytest.raises(ClusterTooSmall, match="ray.num_cpus_per_task=2, the largest node has 1 CPU"):
        run_ray([Chunk(0, str(tmp_path / "000000"), [0])], {}, tmp_path / "logs", lambda shard, index: None,
                planned.append, local_num_cpus=1, num_cpus_per_task=2)
    assert not planned  # nothing was planned or submitted
    assert not ray_module.is_initialized()  # the local instance it started is shut down
