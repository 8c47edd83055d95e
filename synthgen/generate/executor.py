"""Executors: who renders the chunks of frames. One interface, chosen in one place (:func:`executor_for`).

An :class:`Executor` renders a list of :class:`Chunk` and calls ``on_frame(shard, index)`` in the
calling thread (under a lock) as frames complete, which is where :mod:`synthgen.generate.render` updates its one
progress bar and completes shards; it returns each worker's RSS (MiB) after every frame. Two exist:

* :class:`LocalExecutor` (``executor=local``, :func:`run_local`): W long-lived Blender worker processes
  here. Each worker builds its scene once and renders every chunk it is given; chunks come from a shared
  queue so fast workers take more.
* :class:`synthgen.generate.ray_executor.RayExecutor` (``executor=ray``): every chunk a Ray task on some node.

Output does not depend on the executor or on W, because every frame is a pure function of (seed,
index) and is written to its own files.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

from synthgen.dataset.shards import frame_done
from synthgen.errors import SynthgenError
from synthgen.generate.worker_setup import WorkerSetup


class WorkerError(SynthgenError, RuntimeError):
    """A render worker failed; the message carries the worker's one-line reason and its log path.

    The run had started, so the CLI exits with 1 (not 2, which means bad input).
    """

    exit_code = 1


class WorkerLost(WorkerError):
    """The Blender worker was killed by a signal (a crash in Blender, the OOM killer, ``kill -9``, a lost node),
    not stopped by an error it reported: the same frames are worth rendering again in a fresh worker."""


@dataclass
class Chunk:
    """Frames of one shard for one worker call: their global indices, and their plans once made.

    Plans are made only when a chunk is dispatched (see the ``planner`` arguments), so memory stays
    flat however many images a run has.
    """

    shard: int
    shard_dir: str
    indices: list
    frames: list | None = None


Planner = Callable[[Chunk], Chunk]
OnFrame = Callable[[int, int], None]


class Executor(Protocol):
    """Renders chunks of frames; ``render_threads`` is each Blender worker's Cycles thread count when the
    recipe leaves ``render.threads`` at 0."""

    render_threads: int

    def check(self) -> None:
        """Raise a :class:`synthgen.errors.SynthgenError` now when this executor could never run a chunk;
        called before the output folder is touched."""

    def run(self, chunks: list[Chunk], setup: WorkerSetup, log_dir: Path, on_frame: OnFrame,
            planner: Planner) -> list[list[float]]:
        """Render ``chunks`` (planned by ``planner`` as they are taken); returns per-worker RSS lists."""


@dataclass
class LocalExecutor:
    """``executor=local``: ``workers`` Blender processes on this machine, sharing its CPUs.

    Example: ``LocalExecutor(2).run(chunks, setup, shards.logs_dir(root), on_frame, planner)``.
    """

    workers: int

    @property
    def render_threads(self) -> int:
        """This machine's CPUs split among the workers. Example: ``LocalExecutor(4).render_threads``."""
        return max(1, (os.cpu_count() or 1) // self.workers)

    def check(self) -> None:
        """Nothing to check: local workers share this machine's CPUs. Example: ``LocalExecutor(2).check()``."""

    def run(self, chunks: list[Chunk], setup: WorkerSetup, log_dir: Path, on_frame: OnFrame,
            planner: Planner) -> list[list[float]]:
        """:func:`run_local` on ``workers`` processes. Example: see the class."""
        return run_local(chunks, self.workers, setup, log_dir, on_frame, planner)


def executor_for(cfg) -> Executor:
    """The executor the recipe's ``executor`` key names (``local`` or ``ray``, with its ``ray.*`` keys).

    Example: ``executor_for(load_recipe("linemod", ["executor=ray"])).render_threads  # 2``.
    """
    if cfg.executor == "ray":
        from synthgen.generate.ray_executor import RayExecutor

        r = cfg.ray
        return RayExecutor(address=r.address, num_cpus_per_task=r.num_cpus_per_task,
                           num_gpus_per_task=r.num_gpus_per_task, max_retries=r.max_retries,
                           local_num_cpus=r.local_num_cpus, max_in_flight=cfg.workers)
    return LocalExecutor(cfg.workers)


class WorkerProcess:
    """One ``python -m synthgen.blender.worker`` subprocess speaking the JSON-lines protocol.

    Example::

        w = WorkerProcess(log_path, setup)
        w.render(chunk, on_frame=print)
        w.close()
    """

    def __init__(self, log_path: Path, setup: WorkerSetup):
        self.log_path = Path(log_path)
        self.setup = setup
        self.rss_mb: list[float] = []  # worker RSS after each frame, for memory benchmarks
        # Blender's memory creeps up over long runs; a fresh process every N frames keeps it flat.
        self.recycle_after = int(setup.render.recycle_after or 0)
        self._start()

    def _start(self) -> None:
        env = dict(os.environ, SYNTHGEN_WORKER_LOG=str(self.log_path))
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "synthgen.blender.worker"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=log, env=env, text=True, bufsize=1)
        self.frames_since_start = 0
        self._send(self.setup.to_message())
        self._expect("ready")

    def _send(self, msg: dict) -> None:
        try:
            self.proc.stdin.write(json.dumps(msg) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            self._fail("worker exited unexpectedly")

    def _next_event(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self._fail(f"worker exited with code {code}")
        event = json.loads(line)
        if event.get("event") == "error":
            self._fail(event.get("message", "unknown error"))
        return event

    def _expect(self, name: str) -> None:
        event = self._next_event()
        if event.get("event") != name:
            self._fail(f"protocol error: expected {name}, got {event}")

    def _fail(self, reason: str):
        try:
            code = self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:  # still running after a reported error: not a loss
            code = None
        if code is not None and code < 0:
            raise WorkerLost(f"render worker lost: {reason} ({_signal_name(-code)}) (log: {self.log_path})")
        raise WorkerError(f"render worker failed: {reason} (log: {self.log_path})")

    def restart(self) -> None:
        """Replace the worker process with a fresh one (set up as before), killing the old one if it still runs.

        Example: ``try: w.render(chunk, print) except WorkerLost: w.restart()``.
        """
        self.kill()
        for pipe in (self.proc.stdin, self.proc.stdout):
            try:
                pipe.close()
            except OSError:  # the dead worker's end of the pipe is gone already
                pass
        self._start()

    def render(self, chunk: Chunk, on_frame: Callable[[int], None]) -> None:
        """Render a chunk, calling ``on_frame(index)`` as each frame completes."""
        self._send({"type": "render", "shard_dir": chunk.shard_dir, "frames": chunk.frames})
        while True:
            event = self._next_event()
            if event["event"] == "frame":
                self.rss_mb.append(event.get("rss_mb", 0.0))
                self.frames_since_start += 1
                on_frame(event["index"])
            elif event["event"] == "done":
                if self.recycle_after and self.frames_since_start >= self.recycle_after:
                    self.close()
                    self._start()
                return

    def close(self) -> None:
        """Ask the worker to exit, killing it if it does not within a few seconds."""
        if self.proc.poll() is None:
            try:
                self._send({"type": "exit"})
                self.proc.wait(timeout=10)
            except (WorkerError, subprocess.TimeoutExpired, OSError):
                self.kill()

    def kill(self) -> None:
        """Kill the worker process at once."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def render_with_restarts(proc: WorkerProcess, chunk: Chunk, on_frame: Callable[[int], None], retries: int,
                         stop: threading.Event | None = None) -> None:
    """Render the planned ``chunk`` on ``proc``; when the worker is lost (:class:`WorkerLost`), warn, restart it
    and render the frames it had not reported, at most ``retries`` times, then re-raise.

    A frame whose fragment is on disk (its files complete) although its event was lost with the worker is
    reported without rendering it again. Safe because a frame is a pure function of its plan and writes its
    own files. No restart once ``stop`` is set (the run is being stopped). ``on_frame(index)`` runs once per frame.

    Example: ``render_with_restarts(WorkerProcess(log, setup), planner(chunk), print, retries=2)``.
    """
    reported: set = set()

    def report(index: int) -> None:
        reported.add(index)
        on_frame(index)

    for attempt in range(retries + 1):
        if attempt:  # after a restart: frames the lost worker wrote but could not report
            for frame in chunk.frames:
                if frame["index"] not in reported and frame_done(chunk.shard_dir, frame["im_id"]):
                    report(frame["index"])
        left = [f for f in chunk.frames if f["index"] not in reported]
        if not left:
            return
        try:
            proc.render(Chunk(chunk.shard, chunk.shard_dir, [f["index"] for f in left], left), report)
            return
        except WorkerLost as exc:
            if attempt == retries or (stop is not None and stop.is_set()):
                raise
            warnings.warn(f"{exc}; restarting it ({attempt + 1} of render.worker_retries={retries}), "
                          f"shard {chunk.shard:06d} goes on from its first unwritten frame")
            proc.restart()


def run_local(chunks: list[Chunk], workers: int, setup: WorkerSetup, log_dir: Path,
              on_frame: OnFrame, planner: Planner) -> list[list[float]]:
    """Render ``chunks`` on ``workers`` processes; ``on_frame(shard, index)`` runs under a lock.

    ``planner(chunk)`` returns the chunk with its frame plans; it is called as each chunk is taken.

    Returns each worker's RSS (MiB) after every frame it rendered. A worker killed by a signal is restarted
    (``render.worker_retries`` times per chunk, :func:`render_with_restarts`); any other failure, or a worker
    lost once too often, stops every worker and is re-raised; KeyboardInterrupt kills the workers.

    Example: ``run_local(chunks, 2, setup, Path("out/.synthgen_tmp/logs"), on_frame, planner)``.
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    todo: queue.Queue = queue.Queue()
    for c in chunks:
        todo.put(c)
    lock = threading.Lock()
    errors: list[BaseException] = []
    procs: list[WorkerProcess] = []
    stop = threading.Event()

    def loop(slot: int) -> None:
        try:
            proc = WorkerProcess(log_dir / f"worker-{slot}.log", setup)
            with lock:
                procs.append(proc)
            while not stop.is_set():
                try:
                    chunk = todo.get_nowait()
                except queue.Empty:
                    break

                def report_frame(index: int, shard=chunk.shard) -> None:
                    with lock:
                        on_frame(shard, index)

                render_with_restarts(proc, planner(chunk), report_frame, setup.render.worker_retries, stop)
            proc.close()
        except BaseException as exc:  # collected and re-raised in the calling thread
            with lock:
                errors.append(exc)
            stop.set()

    threads = [threading.Thread(target=loop, args=(i,), daemon=True) for i in range(min(workers, len(chunks)))]
    try:
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():
                t.join(timeout=0.2)
    except KeyboardInterrupt:
        stop.set()
        for p in procs:
            p.kill()
        raise
    if errors:
        for p in procs:
            p.kill()
        raise errors[0]
    return [p.rss_mb for p in procs]
