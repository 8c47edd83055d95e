"""Whole-run behaviour of ``synthgen render``: determinism, resume after a kill, bad input."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from synthgen.generate.config import NON_CONTENT_KEYS
from synthgen.dataset.shards import lock_path
from synthgen.dataset.validate import validate_dataset

from .conftest import ROOT, run_cli, tiny_overrides, worker_pids

pytestmark = pytest.mark.bpy

SAME_AS_TINY = ("num_images=6", "frames_per_shard=4")


def dataset_digest(root: Path) -> dict:
    """sha256 of every file under ``root``; the saved recipe is compared without run-only keys."""
    digest = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        data = path.read_bytes()
        if path.name == "synthgen_recipe.yaml":
            recipe = yaml.safe_load(data)
            for key in NON_CONTENT_KEYS:
                *parents, leaf = key.split(".")
                node = recipe
                for p in parents:
                    node = node[p]
                node.pop(leaf, None)
            data = json.dumps(recipe, sort_keys=True).encode()
        digest[str(path.relative_to(root))] = hashlib.sha256(data).hexdigest()
    return digest


def test_two_workers_give_identical_dataset(tiny_dataset, tmp_path):
    out = tmp_path / "w2"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY, "workers=2"))
    assert result.returncode == 0, result.stderr
    assert dataset_digest(out) == dataset_digest(tiny_dataset)


def test_rerun_of_complete_dataset_renders_nothing(tiny_dataset):
    before = dataset_digest(tiny_dataset)
    result = run_cli("render", "recipe=linemod", *tiny_overrides(tiny_dataset, *SAME_AS_TINY))
    assert result.returncode == 0, result.stderr
    assert "0 rendered now" in result.stdout
    assert dataset_digest(tiny_dataset) == before


def wait_until_written(path: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    """Until ``path`` (a frame's fragment) exists, the run ``proc`` has ended, or ``timeout`` seconds passed."""
    deadline = time.time() + timeout
    while not path.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.005)


def test_kill_mid_run_then_resume_is_identical(tiny_dataset, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "synthgen.cli", "render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    partial = out / ".synthgen_tmp" / "train_pbr" / "000001" / "frag" / "000000.json"
    wait_until_written(partial, proc)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its Blender workers, mid-way through shard 1
    proc.wait()
    visible = sorted(p.name for p in (out / "train_pbr").iterdir())
    assert visible in (["000000"], ["000000", "000001"])
    if visible == ["000000"]:
        assert partial.exists()  # half of shard 1 exists, but only in the hidden temporary tree
    assert lock_path(out).is_file()  # a dead run's lock file: no lock is held on it, the re-run takes it
    assert validate_dataset(out) == []
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY))
    assert result.returncode == 0, result.stderr
    assert dataset_digest(out) == dataset_digest(tiny_dataset)


def segfault_first_worker_after_its_first_frame(out: Path, proc: subprocess.Popen) -> list[int]:
    """SIGSEGV, once, the Blender worker of ``out``'s run as soon as shard 0's first frame is written."""
    wait_until_written(out / ".synthgen_tmp" / "train_pbr" / "000000" / "frag" / "000000.json", proc)
    pids = worker_pids((out / ".synthgen_tmp" / "logs").resolve())
    for pid in pids:
        os.kill(pid, signal.SIGSEGV)  # what a crash in Blender does
    return pids


@pytest.mark.parametrize("retries", [2, 0])
def test_a_crashed_worker_is_restarted_or_the_run_stops_in_one_line_and_resumes(tiny_dataset, tmp_path, retries):
    out = tmp_path / "crashed"
    cmd = [sys.executable, "-m", "synthgen.cli", "render", "recipe=linemod",
           *tiny_overrides(out, *SAME_AS_TINY, "workers=1", f"render.worker_retries={retries}")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = segfault_first_worker_after_its_first_frame(out, proc)
    stdout, stderr = proc.communicate(timeout=600)
    assert killed, "no Blender worker was found to crash"
    if retries:
        assert proc.returncode == 0, stderr
        assert "synthgen: warning: render worker lost" in stderr and "SIGSEGV" in stderr, stderr
    else:
        lines = stderr.strip().splitlines()
        assert proc.returncode == 1 and len(lines) == 1, stderr
        assert lines[0].startswith("synthgen: error: render worker lost") and "SIGSEGV" in lines[0]
        log = Path(lines[0].rsplit("(log: ", 1)[1].rstrip(")"))
        assert "Fatal Python error: Segmentation fault" in log.read_text(errors="replace")  # each thread's stack
        assert not (out / "train_pbr" / "000000").exists()  # the crashed shard is not visible
        result = run_cli("render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY, "workers=1"))
        assert result.returncode == 0, result.stderr
    assert dataset_digest(out) == dataset_digest(tiny_dataset)


@pytest.mark.parametrize("override, needle", [
    ("render.sampels=4", "render.samples"),
    ("render.samples=lots", "render.samples"),
    ("render.samples=-3", "render.samples"),
    ("views.r_min=900 views.r_max=700", "views.r_min"),
    ("objects.source=/no/such/folder", "objects.source"),
    ("recipe=linemd", "linemod"),
    ("views.r_min=1 views.r_max=2 views.max_tries=3", "views.max_tries"),
    ("objects.obj_ids=[99]", "99"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, override, needle):
    out = tmp_path / "never"
    result = run_cli("render", *([] if override.startswith("recipe=") else ["recipe=linemod"]),
                     *override.split(), f"out={out}", "progress=false")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("synthgen: error:") and needle in lines[0], result.stderr
    assert not out.exists()


def test_refuses_other_recipe_and_foreign_folders(tiny_dataset, tmp_path):
    before = dataset_digest(tiny_dataset)
    result = run_cli("render", "recipe=linemod", *tiny_overrides(tiny_dataset, *SAME_AS_TINY, "seed=5"))
    assert result.returncode == 2 and "different recipe" in result.stderr and "overwrite=true" in result.stderr
    assert dataset_digest(tiny_dataset) == before
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"not ours")
    result = run_cli("render", "recipe=linemod", *tiny_overrides(foreign, "num_images=1", "overwrite=true"))
    assert result.returncode == 2 and "not empty" in result.stderr
    assert (foreign / "holiday.jpg").read_bytes() == b"not ours"


def test_overwrite_replaces_a_synthgen_dataset(tmp_path):
    out = tmp_path / "ds"
    assert run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=1")).returncode == 0
    first = dataset_digest(out)
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=1", "seed=3", "overwrite=true"))
    assert result.returncode == 0, result.stderr
    assert dataset_digest(out) != first and validate_dataset(out) == []


def test_gpu_request_without_gpu_fails_before_writing(tmp_path):
    from synthgen.generate.render import DeviceError, check_gpu

    try:
        backend = check_gpu()
    except DeviceError:
        backend = None
    if backend:
        pytest.skip(f"this machine has a GPU ({backend})")
    out = tmp_path / "never"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=1", "render.device=gpu"))
    assert result.returncode == 2 and "render.device=gpu" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not out.exists()


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while not path.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)


def test_ctrl_c_stops_cleanly_and_resumes(tiny_dataset, tmp_path):
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "synthgen.cli", "render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    wait_for(out / ".synthgen_tmp" / "train_pbr" / "000000" / "frag" / "000000.json", proc)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C sends to the terminal's foreground group
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt arrived")
    assert proc.returncode == 130 and "re-run the same command to resume" in err
    assert err.strip().splitlines()[-1].startswith("synthgen: error:")
    assert not (out / "train_pbr").exists() or validate_dataset(out) == []
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, *SAME_AS_TINY))
    assert result.returncode == 0, result.stderr
    assert dataset_digest(out) == dataset_digest(tiny_dataset)


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MiB tmpfs (root only); skipped where mounting is not allowed."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_gives_clear_error_and_keeps_complete_shards(small_disk):
    out = small_disk / "ds"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=60", "frames_per_shard=2",
                                                                  "labels.enabled=false"))
    assert result.returncode == 1, result.stdout
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("synthgen: error:") and "No space left on device" in last, result.stderr
    assert "Traceback" not in result.stderr
    shards = sorted((out / "train_pbr").iterdir()) if (out / "train_pbr").exists() else []
    assert len(shards) < 30
    assert validate_dataset(out) == [] or not shards


def test_recycled_workers_give_identical_dataset(tiny_dataset, tmp_path, monkeypatch):
    from synthgen.generate import executor
    from synthgen.generate.config import load_recipe
    from synthgen.generate.render import render_dataset

    starts = []
    original = executor.WorkerProcess._start

    def counting_start(self):
        starts.append(1)
        original(self)

    monkeypatch.setattr(executor.WorkerProcess, "_start", counting_start)
    out = tmp_path / "recycled"
    render_dataset(load_recipe("linemod", tiny_overrides(out, *SAME_AS_TINY, "render.recycle_after=2")))
    assert len(starts) >= 3  # 6 frames in chunks of <= 4, a fresh Blender after every 2 frames
    assert dataset_digest(out) == dataset_digest(tiny_dataset)
