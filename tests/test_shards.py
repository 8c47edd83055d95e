"""Output-folder ownership rules of ``shards.prepare_output`` and the render lock (pure: no rendering)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synthgen import __version__
from synthgen.generate.config import load_recipe
from synthgen.dataset.shards import (META_FILE, TMP_DIR, OutputError, OutputLocked, cleanup_tmp, declared_splits, lock_path,
                             output_lock, prepare_output)

from .conftest import ROOT, run_cli, tiny_overrides


def test_resume_refuses_another_recipe_and_another_synthgen_version(tmp_path):
    out = tmp_path / "ds"
    cfg = load_recipe("linemod", [f"out={out}", "num_images=4"])
    assert prepare_output(out, cfg) == "new"
    assert prepare_output(out, cfg) == "resume"
    with pytest.raises(OutputError, match="different recipe"):
        prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=5"]))
    meta = json.loads((out / META_FILE).read_text())
    (out / META_FILE).write_text(json.dumps({**meta, "synthgen_version": "0.0.1"}))
    with pytest.raises(OutputError, match=f"synthgen 0.0.1 \\(this is {__version__}\\)"):
        prepare_output(out, cfg)
    assert prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=4", "overwrite=true"])) == "new"


def test_declared_splits(tmp_path):
    out = tmp_path / "cars"
    prepare_output(out, load_recipe("cars", [f"out={out}"]))
    assert declared_splits(out) == ["train_pbr", "val", "test"]
    assert declared_splits(tmp_path / "nothing") == ["train_pbr"]


def folder_state(root: Path) -> dict:
    """Every entry under ``root`` with its size, mtime and content: what "nothing touched" compares."""
    state = {}
    for p in sorted(root.rglob("*")):
        st = p.stat()
        state[str(p.relative_to(root))] = (st.st_mtime_ns, st.st_size, p.read_bytes() if p.is_file() else None)
    return state


@pytest.fixture
def lock_holder():
    """Start a process that takes ``output_lock(folder)`` and sleeps; yields a starter returning the Popen."""
    procs = []

    def start(folder: Path) -> subprocess.Popen:
        code = ("import sys, time\nfrom synthgen.dataset.shards import output_lock\n"
                f"with output_lock({str(folder)!r}):\n    print('locked', flush=True)\n    time.sleep(600)\n")
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def test_second_render_on_a_locked_folder_exits_2_and_touches_nothing(tmp_path, lock_holder):
    out = tmp_path / "ds"
    prepare_output(out, load_recipe("linemod", tiny_overrides(out, "num_images=2")))
    holder = lock_holder(out)
    before = folder_state(out)
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=2"))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"synthgen: error: out={out}: another synthgen render (pid {holder.pid}) is writing this folder; "
        "wait for it to finish or choose another out="]
    assert folder_state(out) == before
    with pytest.raises(OutputLocked, match=f"pid {holder.pid}"):
        with output_lock(out):
            pass
    assert folder_state(out) == before


def test_kill_9_of_the_holder_leaves_no_stale_lock(tmp_path, lock_holder):
    out = tmp_path / "ds"
    holder = lock_holder(out)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert lock_path(out).is_file()  # the file stays behind; the kernel dropped the lock with the process
    with output_lock(out):
        assert lock_path(out).read_text() == f"{os.getpid()}\n"
        assert prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=2"])) == "new"
    assert not (out / TMP_DIR).exists()
    assert sorted(p.name for p in out.iterdir()) == [META_FILE, "synthgen_recipe.yaml"]


def test_overwrite_and_cleanup_keep_the_held_lock(tmp_path, lock_holder):
    out = tmp_path / "ds"
    prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=2"]))
    with output_lock(out):
        inode = lock_path(out).stat().st_ino
        (out / TMP_DIR / "train_pbr" / "000000" / "frag").mkdir(parents=True)
        assert prepare_output(out, load_recipe("linemod", [f"out={out}", "num_images=3", "overwrite=true"])) == "new"
        assert not (out / TMP_DIR / "train_pbr").exists() and lock_path(out).stat().st_ino == inode
        cleanup_tmp(out)
        assert lock_path(out).stat().st_ino == inode
        with pytest.raises(OutputLocked, match=f"pid {os.getpid()}"):
            with output_lock(out):
                pass
    holder = lock_holder(out)  # released: another process gets it at once
    assert lock_path(out).read_text() == f"{holder.pid}\n"


def test_lock_refuses_foreign_folders_before_creating_anything(tmp_path):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"not ours")
    with pytest.raises(OutputError, match="not empty"):
        with output_lock(foreign):
            pass
    assert [p.name for p in foreign.iterdir()] == ["holiday.jpg"]


def test_a_shard_killed_mid_write_is_published_without_the_dead_writers_temporary(tmp_path):
    from synthgen.dataset import bop_io
    from synthgen.dataset.shards import final_shard_dir, finalize_shard, tmp_shard_dir, write_fragment

    tmp = tmp_shard_dir(tmp_path, "train_pbr", 0)
    (tmp / "mask_visib").mkdir(parents=True)
    # what a kill -9 inside bop_io.atomic_path leaves behind, named as atomic_path names it
    (tmp / "mask_visib" / ".000000_000004.png.i1gqe7o4.tmp").write_bytes(b"half a png")
    bop_io.save_mask(tmp / "mask_visib" / "000000_000000.png", np.ones((4, 4), bool))
    fragment = {"scene_camera": {}, "scene_gt": [], "scene_gt_info": [], "labels": {}}
    write_fragment(tmp, 0, fragment)
    final = finalize_shard(tmp_path, "train_pbr", 0, [0])
    assert final == final_shard_dir(tmp_path, "train_pbr", 0)
    published = sorted(p.relative_to(final).as_posix() for p in final.rglob("*") if p.is_file())
    assert published == ["mask_visib/000000_000000.png", "scene_camera.json", "scene_gt.json",
                         "scene_gt_info.json", "synthgen_labels.json"]


def test_remove_atomic_temporaries_keeps_everything_else(tmp_path):
    from synthgen.dataset import bop_io

    with bop_io.atomic_path(tmp_path / "a.json") as t:
        t.write_text("{}")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".b.json.x1.tmp").write_text("dead")
    (tmp_path / ".c.png.x2.tmp").write_text("dead")
    (tmp_path / "d.tmp").write_text("a user's file")
    assert bop_io.remove_atomic_temporaries(tmp_path) == 1
    assert bop_io.remove_atomic_temporaries(tmp_path, recursive=True) == 1
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["a.json", "d.tmp"]
