"""Local render workers lost to a signal: which failures count as lost, and how a chunk goes on after a restart.

No Blender here: a fake worker stands in for :class:`WorkerProcess` in :func:`render_with_restarts`, and tiny
Python processes stand in for a crashed or failing Blender worker; the whole-run test with real Blender is in
``test_render_runs.py``.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest

from synthgen.dataset.shards import write_fragment
from synthgen.generate.executor import Chunk, WorkerError, WorkerLost, WorkerProcess, render_with_restarts


class FakeWorker:
    """Renders a chunk by writing each frame's fragment, then reporting it, as a Blender worker does.

    The first ``deaths`` calls die (:class:`WorkerLost`) at their frame number ``die_at``; with
    ``written_when_dying`` that frame's fragment is already on disk, its event lost with the worker.
    """

    def __init__(self, die_at: int, deaths: int, written_when_dying: bool = False, error=WorkerLost):
        self.die_at, self.deaths, self.written_when_dying, self.error = die_at, deaths, written_when_dying, error
        self.calls: list[list[int]] = []
        self.restarts = 0

    def render(self, chunk: Chunk, on_frame) -> None:
        self.calls.append(list(chunk.indices))
        for n, frame in enumerate(chunk.frames):
            dies = self.deaths and n == self.die_at
            if not dies or self.written_when_dying:
                write_fragment(chunk.shard_dir, frame["im_id"], {})
            if dies:
                self.deaths -= 1
                raise self.error("render worker lost: worker exited with code -11 (SIGSEGV) (log: worker-0.log)")
            on_frame(frame["index"])

    def restart(self) -> None:
        self.restarts += 1


def chunk_of(tmp_path: Path, n: int) -> Chunk:
    """Shard 1's first ``n`` frames (global indices 10...) planned, with a temporary folder in ``tmp_path``."""
    frames = [{"index": 10 + i, "im_id": i} for i in range(n)]
    return Chunk(1, str(tmp_path / "000001"), [f["index"] for f in frames], frames)


def test_a_lost_worker_is_restarted_and_renders_only_the_frames_it_had_not_reported(tmp_path):
    worker, reported = FakeWorker(die_at=2, deaths=1), []
    with pytest.warns(UserWarning, match=r"SIGSEGV.*restarting it \(1 of render.worker_retries=2\), shard 000001"):
        render_with_restarts(worker, chunk_of(tmp_path, 5), reported.append, retries=2)
    assert worker.calls == [[10, 11, 12, 13, 14], [12, 13, 14]] and worker.restarts == 1
    assert reported == [10, 11, 12, 13, 14]


def test_a_frame_written_before_the_worker_died_is_reported_without_rendering_it_again(tmp_path):
    worker, reported = FakeWorker(die_at=2, deaths=1, written_when_dying=True), []
    with pytest.warns(UserWarning, match="restarting it"):
        render_with_restarts(worker, chunk_of(tmp_path, 5), reported.append, retries=2)
    assert worker.calls == [[10, 11, 12, 13, 14], [13, 14]]
    assert sorted(reported) == [10, 11, 12, 13, 14] and len(reported) == 5


def test_a_worker_lost_more_often_than_the_retries_allow_fails_the_chunk(tmp_path):
    worker = FakeWorker(die_at=0, deaths=10)
    with pytest.warns(UserWarning, match="1 of render.worker_retries=1"), pytest.raises(WorkerLost):
        render_with_restarts(worker, chunk_of(tmp_path, 3), lambda index: None, retries=1)
    assert len(worker.calls) == 2 and worker.restarts == 1


@pytest.mark.parametrize("case", ["stopping", "reported error", "no retries"])
def test_no_restart_while_stopping_after_a_reported_error_or_with_no_retries(tmp_path, case):
    worker = FakeWorker(die_at=1, deaths=1, error=WorkerError if case == "reported error" else WorkerLost)
    stop = threading.Event()
    if case == "stopping":
        stop.set()
    with pytest.raises(WorkerError):
        render_with_restarts(worker, chunk_of(tmp_path, 3), lambda index: None, 0 if case == "no retries" else 2, stop)
    assert worker.restarts == 0 and len(worker.calls) == 1


def dead_worker(tmp_path: Path, code: str) -> WorkerProcess:
    """A :class:`WorkerProcess` whose process ran the Python ``code`` (instead of a Blender worker) and ended."""
    worker = WorkerProcess.__new__(WorkerProcess)
    worker.log_path = tmp_path / "worker-0.log"
    worker.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    worker.proc.wait()
    return worker


def test_a_worker_killed_by_a_signal_is_lost_one_that_exits_with_an_error_is_not(tmp_path):
    crashed = dead_worker(tmp_path, "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)")
    with pytest.raises(WorkerLost, match=r"code -11 \(SIGSEGV\) \(log: .*worker-0.log\)"):
        crashed._next_event()
    failed = dead_worker(tmp_path, "raise SystemExit(1)")
    with pytest.raises(WorkerError) as info:
        failed._next_event()
    assert not isinstance(info.value, WorkerLost) and "code 1 " in str(info.value)
