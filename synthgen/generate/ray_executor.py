"""Ray executor (``executor=ray``): every chunk is one Ray task rendered by a Blender worker on some node.

:class:`RayExecutor` is the :class:`synthgen.generate.executor.Executor` of ``executor=ray`` (same contract as the
local one; :func:`synthgen.generate.executor.executor_for` chooses); install with ``pip install 'synthgen[ray]'``.
When the run starts, :func:`check_task_fits` stops it with one line naming ``ray.num_cpus_per_task``
(or ``ray.num_gpus_per_task``) when no node of the cluster could ever run a chunk task, which Ray would
otherwise keep pending forever.

Why tasks, not one actor per worker slot: a task is the unit Ray retries. When a node, a Ray worker
or the Blender process under it dies, Ray re-runs the task elsewhere; an actor would need restart
logic and per-slot bookkeeping of which chunk it held. Blender start-up (~1.7 s: imports, models,
scene build) is still paid once per Ray worker process, not per chunk: the task leaves its Blender
worker running in the Ray worker process (see :class:`_WarmWorker`) and the next task with the same
setup reuses it. (GPU tasks: Ray's default ``max_calls=1`` restarts the Ray worker after each one,
so there Blender starts once per chunk.)

Retries are safe because output never depends on which process rendered a frame: a frame writes its
own files and then its JSON fragment atomically, so a retried chunk skips frames whose fragment
exists and re-renders only the rest. Only a Blender process killed by a signal (OOM killer, lost node,
``kill -9``) is retried as :class:`WorkerLost`; an error reported by the worker itself (a bad mesh,
a Python exception) is deterministic and fails at once with its one-line :class:`WorkerError`.

Cluster requirements (``address`` other than ``"local"``): every node runs the same Python with
synthgen installed (``python -m synthgen.blender.worker`` must work there), and the output folder
(``chunk.shard_dir``, ``log_dir``, the dataset's ``models/``, a photo ``backgrounds.dir``) lies on
a filesystem every node mounts at the same absolute path (NFS, Lustre, a shared volume); relative
``shard_dir``/``models_dir``/``log_dir`` are made absolute against the driver's working directory. ``on_frame`` only ever runs in
the driver, in the calling thread, as task results arrive; frames of one chunk are reported together
when the chunk is done.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
from dataclasses import dataclass
from pathlib import Path

from synthgen.errors import SynthgenError
from synthgen.generate.executor import Chunk, OnFrame, Planner, WorkerError, WorkerLost, WorkerProcess
from synthgen.dataset.shards import frame_done
from synthgen.generate.worker_setup import WorkerSetup

WAIT_S = 0.5  # ray.wait timeout: how often the driver loop wakes (and notices Ctrl-C)
IDLE_CLOSE_S = 30.0  # a warm Blender worker with no chunk for this long is closed


class RayNotInstalled(SynthgenError, ImportError):
    """``executor=ray`` was asked for but Ray cannot be imported."""


class ClusterTooSmall(SynthgenError, RuntimeError):
    """No node of the Ray cluster has the CPUs (or GPUs) one chunk task reserves: the tasks would never start."""


def _largest(nodes: list[dict], resource: str) -> float:
    return max((float(n.get("Resources", {}).get(resource, 0)) for n in nodes), default=0.0)


def check_task_fits(nodes: list[dict], num_cpus_per_task: float, num_gpus_per_task: float) -> None:
    """Raise :class:`ClusterTooSmall` unless some live node of ``nodes`` (``ray.nodes()``) can run one task.

    The message is one line naming the recipe key to change.

    Example: ``check_task_fits([{"Alive": True, "Resources": {"CPU": 1.0}}], 2, 0)  # raises: ray.num_cpus_per_task``.
    """
    alive = [n for n in nodes if n.get("Alive", True)]
    need = {"CPU": float(num_cpus_per_task), "GPU": float(num_gpus_per_task)}
    if any(all(float(n.get("Resources", {}).get(r, 0)) >= v for r, v in need.items()) for n in alive):
        return
    keys = {"CPU": "ray.num_cpus_per_task", "GPU": "ray.num_gpus_per_task"}
    short = [r for r, v in need.items() if _largest(alive, r) < v]
    if not short:
        raise ClusterTooSmall(f"ray: no node of the Ray cluster has {need['CPU']:g} CPU and {need['GPU']:g} GPU "
                              "at once; lower ray.num_cpus_per_task or ray.num_gpus_per_task, or add larger nodes")
    parts = [f"{keys[r]}={need[r]:g}, the largest node has {_largest(alive, r):g} {r}" for r in short]
    raise ClusterTooSmall(f"ray: no node of the Ray cluster can run a chunk task ({'; '.join(parts)}); "
                          f"lower {' and '.join(keys[r] for r in short)}, or add larger nodes")


def import_ray():
    """Import and return the ``ray`` module, or raise :class:`RayNotInstalled` with the fix.

    Example: ``ray = import_ray()``.
    """
    try:
        import ray
    except ImportError:
        raise RayNotInstalled("executor=ray needs Ray: pip install 'synthgen[ray]'") from None
    return ray


class _WarmWorker:
    """The Blender worker kept alive between tasks in one Ray worker process.

    Starting Blender and building the scene costs ~1.7 s, 25x a tiny frame; Ray reuses its worker
    processes for later tasks, so the next chunk with the same setup renders at once. The worker is
    closed after ``IDLE_CLOSE_S`` without a chunk, and dies with its Ray worker (stdin EOF) anyway.
    """

    lock = threading.Lock()
    proc: WorkerProcess | None = None
    key: tuple | None = None
    generation = 0

    @classmethod
    def acquire(cls, setup: WorkerSetup, log_dir: str) -> WorkerProcess:
        key = (json.dumps(setup.to_message(), sort_keys=True), str(log_dir), os.environ.get("CUDA_VISIBLE_DEVICES"))
        with cls.lock:
            cls.generation += 1  # disarms a pending idle close
            if cls.proc is not None and (cls.key != key or cls.proc.proc.poll() is not None):
                cls.proc.close()
                cls.proc = None
            if cls.proc is None:
                log = Path(log_dir) / f"ray-{socket.gethostname()}-{os.getpid()}.log"
                cls.proc, cls.key = WorkerProcess(log, setup), key
            return cls.proc

    @classmethod
    def release(cls, ok: bool) -> None:
        with cls.lock:
            if cls.proc is None:
                return
            if not ok:
                cls.proc.kill()
                cls.proc = None
                return
            cls.generation += 1
            timer = threading.Timer(IDLE_CLOSE_S, cls._close_if_idle, args=(cls.generation,))
            timer.daemon = True
            timer.start()

    @classmethod
    def _close_if_idle(cls, generation: int) -> None:
        with cls.lock:
            if cls.proc is not None and cls.generation == generation:
                cls.proc.close()
                cls.proc = None


def render_chunk(chunk: Chunk, setup: WorkerSetup, log_dir: str) -> dict:
    """Render the frames of ``chunk`` that are not done yet; the body of one Ray task.

    Uses this process's warm Blender worker when its setup matches, else starts one logging to
    ``log_dir/ray-HOST-PID.log``. Returns ``{"indices": [...], "rss_mb": [...]}``: every global frame
    index of the chunk (skipped ones included, in chunk order) and the worker's RSS after each frame
    it rendered now. A Blender process killed by a signal raises :class:`WorkerLost` (retried by
    Ray), any other failure the plain :class:`WorkerError`. Needs no Ray: it runs in any process.

    Example: ``render_chunk(Chunk(0, "/shared/out/.synthgen_tmp/train_pbr/000000", [0, 1], frames), setup, "/shared/logs")``.
    """
    todo = [f for f in chunk.frames if not frame_done(chunk.shard_dir, f["im_id"])]
    rss: list[float] = []
    if todo:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        ok = False
        try:
            proc = _WarmWorker.acquire(setup, log_dir)
            start = len(proc.rss_mb)
            proc.render(Chunk(chunk.shard, chunk.shard_dir, [f["index"] for f in todo], todo),
                        on_frame=lambda index: None)
            rss = proc.rss_mb[start:]
            ok = True
        except WorkerLost as exc:  # re-raised here so Ray's "will be retried" notice stays short
            raise WorkerLost(str(exc)) from None
        finally:
            _WarmWorker.release(ok)
    return {"indices": [f["index"] for f in chunk.frames], "rss_mb": rss}


def _init_ray(ray, address: str, local_num_cpus: int | None) -> bool:
    """Connect to (or start) Ray; True when this call started it and must shut it down."""
    if ray.is_initialized():
        return False
    if address == "local":
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        ray.init(num_cpus=local_num_cpus, include_dashboard=False, ignore_reinit_error=True,
                 log_to_driver=False, logging_level=logging.WARNING)
    else:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, logging_level=logging.WARNING)
    return True


def _unwrap(ray, exc: BaseException) -> BaseException:
    """The task's own exception (a one-line WorkerError) instead of Ray's wrapper with a traceback."""
    cause = getattr(exc, "cause", None)
    if isinstance(exc, ray.exceptions.RayTaskError) and isinstance(cause, Exception):
        return cause
    if isinstance(exc, ray.exceptions.RayError):  # worker or node died more often than max_retries
        return WorkerError(f"render task failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
    return exc


def run_ray(chunks: list[Chunk], setup: WorkerSetup, log_dir: Path, on_frame: OnFrame,
            planner: Planner, address: str = "local", num_cpus_per_task: float = 2,
            num_gpus_per_task: float = 0, max_retries: int = 3, local_num_cpus: int | None = None,
            max_in_flight: int = 2) -> list[list[float]]:
    """Render ``chunks`` as Ray tasks; ``on_frame(shard, index)`` runs in the calling thread.

    ``address="local"`` starts a private single-node Ray (``local_num_cpus`` CPUs, default all; no
    dashboard, no usage stats) and shuts it down at the end; any other address (``"auto"``,
    ``"HOST:6379"``) joins an existing cluster. A Ray session already open in this process is used as
    is and left open. Each task reserves ``num_cpus_per_task`` CPUs and ``num_gpus_per_task`` GPUs
    (pass the same number as the setup's ``threads``); when no node has that much,
    :class:`ClusterTooSmall` is raised before any task is submitted. A task is retried up to ``max_retries`` times when
    its Blender worker, Ray worker or node is lost. Returns each task's worker RSS (MiB) after every
    frame it rendered, in chunk order. At most ``max_in_flight`` tasks are submitted at a time and
    ``planner(chunk)`` makes a chunk's frame plans just before it is submitted, so the driver's memory
    does not grow with the dataset. The first failure cancels every task and is re-raised (a
    :class:`WorkerError`); KeyboardInterrupt force-cancels the tasks and is re-raised.

    Example: ``run_ray(chunks, setup, Path("/shared/out/.synthgen_tmp/logs"), on_frame, planner, address="auto")``.
    """
    ray = import_ray()
    if not chunks:
        return []
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    started = _init_ray(ray, address, local_num_cpus)
    try:
        check_task_fits(ray.nodes(), num_cpus_per_task, num_gpus_per_task)
        task = ray.remote(render_chunk).options(
            num_cpus=num_cpus_per_task, num_gpus=num_gpus_per_task, max_retries=max_retries,
            retry_exceptions=[WorkerLost], name="synthgen-render-chunk")
        # Tasks may run in another working directory (always so on another node): absolute paths only.
        setup = setup.with_absolute_paths()
        log = str(log_dir.resolve())
        refs: dict = {}
        queue = iter(enumerate(chunks))

        def submit_next() -> None:
            for i, c in queue:
                planned = planner(c)
                refs[task.remote(Chunk(c.shard, str(Path(c.shard_dir).resolve()), c.indices, planned.frames),
                                 setup, log)] = i
                return

        for _ in range(max(1, max_in_flight)):
            submit_next()
        rss: list[list[float] | None] = [None] * len(chunks)
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=WAIT_S)
                for ref in ready:
                    before = len(refs)
                    submit_next()
                    pending.extend(list(refs)[before:])
                    i = refs[ref]
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        raise _unwrap(ray, exc) from None
                    rss[i] = result["rss_mb"]
                    for index in result["indices"]:
                        on_frame(chunks[i].shard, index)
        except BaseException:  # first failure or Ctrl-C: stop the rest before re-raising
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    pass
            raise
        return [r for r in rss if r is not None]
    finally:
        if started:
            ray.shutdown()


@dataclass
class RayExecutor:
    """``executor=ray``: chunks as Ray tasks (see :func:`run_ray` for the arguments).

    Example: ``RayExecutor(address="auto", num_cpus_per_task=4).run(chunks, setup, log_dir, on_frame, planner)``.
    """

    address: str = "local"
    num_cpus_per_task: float = 2
    num_gpus_per_task: float = 0
    max_retries: int = 3
    local_num_cpus: int | None = None
    max_in_flight: int = 2

    @property
    def render_threads(self) -> int:
        """The CPUs each task reserves. Example: ``RayExecutor(num_cpus_per_task=4).render_threads  # 4``."""
        return max(1, int(self.num_cpus_per_task))

    def check(self) -> None:
        """Raise :class:`ClusterTooSmall` (or :class:`RayNotInstalled`) before anything is written when no node can
        run a task. A private local Ray without GPUs is checked against this machine's CPUs without starting it;
        otherwise Ray is joined (or started and shut down again) to read ``ray.nodes()``.

        Example: ``RayExecutor(num_cpus_per_task=2, local_num_cpus=1).check()  # raises: ray.num_cpus_per_task``.
        """
        ray = import_ray()
        if self.address == "local" and not self.num_gpus_per_task and not ray.is_initialized():
            cpus = self.local_num_cpus or os.cpu_count() or 1
            check_task_fits([{"Alive": True, "Resources": {"CPU": float(cpus)}}], self.num_cpus_per_task, 0)
            return
        started = _init_ray(ray, self.address, self.local_num_cpus)
        try:
            check_task_fits(ray.nodes(), self.num_cpus_per_task, self.num_gpus_per_task)
        finally:
            if started:
                ray.shutdown()

    def run(self, chunks: list[Chunk], setup: WorkerSetup, log_dir: Path, on_frame: OnFrame,
            planner: Planner) -> list[list[float]]:
        """:func:`run_ray` with this executor's settings. Example: see the class."""
        return run_ray(chunks, setup, log_dir, on_frame, planner, address=self.address,
                       num_cpus_per_task=self.num_cpus_per_task, num_gpus_per_task=self.num_gpus_per_task,
                       max_retries=self.max_retries, local_num_cpus=self.local_num_cpus,
                       max_in_flight=self.max_in_flight)
