"""``synthgen render``: plan frames, run Blender workers, complete shards atomically.

Example::

    from synthgen.generate.config import load_recipe
    from synthgen.generate.render import render_dataset
    summary = render_dataset(load_recipe("linemod", ["num_images=10", "out=/tmp/lm"]))
    print(summary.images_per_second)
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from synthgen.dataset import bop_io, shards
from synthgen.blender_scenes import scene_kind
from synthgen.generate.config import split_recipe
from synthgen.errors import SynthgenError
from synthgen.generate.backgrounds import PhotoBackgrounds
from synthgen.generate.executor import Chunk, executor_for
from synthgen.labels.prepare import dataset_labels_dir, prepare_labels
from synthgen.models import load_models, rescale_to_diameter, write_bop_models
from synthgen.generate.worker_setup import WorkerSetup

MAX_CHUNK = 25
MAX_PHOTO_CHECK = 200  # photos decoded up front to fail early on a folder of unreadable files


@dataclass
class RenderSummary:
    """What a render run did."""

    out: Path
    images_total: int
    images_rendered: int
    shards_total: int
    seconds: float
    worker_rss_mb: list = field(default_factory=list)

    @property
    def peak_worker_rss_mb(self) -> float:
        """Largest RSS any worker reached after a frame (MiB); 0 when nothing was rendered."""
        return max((max(r) for r in self.worker_rss_mb if r), default=0.0)

    @property
    def images_per_second(self) -> float:
        """Rendered images per wall-clock second of this run."""
        return self.images_rendered / self.seconds if self.seconds > 0 else 0.0


def hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """Convex-hull vertices of a point set (what bounds the silhouette), mm.

    Example: ``hull_vertices(model.vertices).shape``.
    """
    try:
        return np.asarray(trimesh.convex.convex_hull(vertices).vertices)
    except Exception:  # degenerate (flat) models: all vertices bound the silhouette just as well
        return np.asarray(vertices)


class DeviceError(SynthgenError, RuntimeError):
    """The render device the recipe asks for is not available."""


def check_gpu() -> str:
    """Ask Blender, in a subprocess, which GPU backend Cycles would use; raise :class:`DeviceError` if none.

    Example: ``check_gpu()  # 'OPTIX'``.
    """
    result = subprocess.run([sys.executable, "-m", "synthgen.blender.gpu_check"], capture_output=True, text=True)
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines()
        raise DeviceError(lines[-1] if lines else "render.device=gpu: GPU check failed")
    return result.stdout.strip().splitlines()[-1]


def make_chunks(cfg, plans, root: Path, workers: int) -> list[Chunk]:
    """Split pending frames of every shard into chunks (indices only) sized to keep ``workers`` busy.

    Example: ``make_chunks(cfg, shards.plan_shards(root, cfg), root, 2)``.
    """
    pending = sum(len(p.pending) for p in plans)
    size = max(1, min(MAX_CHUNK, -(-pending // max(1, workers))))
    chunks = []
    for plan in plans:
        tmp = shards.tmp_shard_dir(root, cfg.output.split, plan.shard)
        for start in range(0, len(plan.pending), size):
            chunks.append(Chunk(plan.shard, str(tmp), plan.pending[start:start + size]))
    return chunks


@dataclass
class SplitJob:
    """One split to render: its recipe, its planner and its shard plans (filled once the folder is claimed)."""

    cfg: object
    planner: object
    plans: list = field(default_factory=list)


def split_jobs(cfg, models: list, hulls: dict) -> list[SplitJob]:
    """One job per split (just the recipe itself when it has no ``splits``), each checked by planning its first frame.

    Each split's scene kind (:func:`synthgen.blender_scenes.scene_kind`) builds its planning environment once
    here, in the parent; the workers get what they need of it from ``job.planner.blender_setup()``.

    Example: ``[j.cfg.output.split for j in split_jobs(load_recipe("cars"), models, hulls)]``.
    """
    models_by_id = {m.obj_id: m for m in models}
    recipes = [split_recipe(cfg, name) for name in cfg.splits] if cfg.splits else [cfg]
    environments, jobs = {}, []
    for sub in recipes:
        kind = scene_kind(sub.scene.kind)
        key = (kind.name, kind.environment_key(sub))
        if key not in environments:  # splits in the same scene share it (a junk shop's layouts are built once)
            environments[key] = kind.environment(sub, models_by_id)
        planner = kind.planner(sub, models, hulls, environments[key])
        planner.plan(0)  # impossible settings fail here, before anything is written
        jobs.append(SplitJob(sub, planner))
    return jobs


def render_dataset(cfg) -> RenderSummary:
    """Render (or resume) the dataset described by ``cfg`` (all of its splits); returns a :class:`RenderSummary`."""
    start = time.perf_counter()
    root = Path(cfg.out)
    models = load_models(cfg.objects.source, unit=cfg.objects.unit,
                         obj_ids=list(cfg.objects.obj_ids) if cfg.objects.obj_ids is not None else None)
    models = rescale_to_diameter(models, cfg.objects.diameter_mm)
    hulls = {m.obj_id: hull_vertices(m.vertices) for m in models}
    # Plan the first frame of every split and open the photo folders before touching the disk: impossible
    # settings fail here and nothing is written.
    jobs = split_jobs(cfg, models, hulls)
    for job in jobs:
        b = job.cfg.backgrounds
        if b.kind == "photos" and b.dir:
            PhotoBackgrounds(b.dir).check(sample=MAX_PHOTO_CHECK)
    if cfg.render.device == "gpu":
        check_gpu()
    executor_for(cfg).check()  # a Ray cluster too small for one task stops here, not after the labels
    with shards.output_lock(root):  # one run per folder; a Ray run's driver holds it
        return write_dataset(cfg, root, models, jobs, start)


def write_dataset(cfg, root: Path, models: list, jobs: list[SplitJob], start: float) -> RenderSummary:
    """Render (or resume) the planned ``jobs`` into ``root``; the caller holds :func:`shards.output_lock`.

    Example: ``with shards.output_lock(root): write_dataset(cfg, root, models, split_jobs(cfg, models, hulls), 0.0)``.
    """
    shards.prepare_output(root, cfg)
    models_dir = bop_io.models_dir(root)
    for folder in (models_dir, bop_io.models_eval_dir(root)):  # BOP evaluation reads models_eval/: the same meshes
        if not (folder / "models_info.json").is_file():
            write_bop_models(models, folder)
    shards.write_camera_json(root, cfg)
    if cfg.labels.enabled:
        prepare_labels(models, cfg.labels, dataset_labels_dir(root), processes=os.cpu_count() or 1)
    for job in jobs:
        job.plans = shards.plan_shards(root, job.cfg)
        finish_rendered_shards(root, job.cfg, job.plans)
    pending = sum(len(p.pending) for job in jobs for p in job.plans)
    total = sum(job.cfg.num_images for job in jobs)
    bar = tqdm(total=total, initial=total - pending, unit="img", desc=f"render {cfg.name}",
               disable=not cfg.progress, dynamic_ncols=True)
    rss = []
    try:
        for job in jobs:
            rss += render_split(job, root, models_dir, bar)
    finally:
        bar.close()
    shards.cleanup_tmp(root)
    return RenderSummary(root, total, pending, sum(len(j.plans) for j in jobs), time.perf_counter() - start, rss)


def finalize_planned_shard(root: Path, cfg, plan) -> None:
    """Assemble and move into place the shard of ``plan`` (all its frames rendered). Example: see render_split."""
    im_ids = [shards.frame_position(i, cfg.frames_per_shard)[1] for i in plan.indices]
    shards.finalize_shard(root, cfg.output.split, plan.shard, im_ids)


def finish_rendered_shards(root: Path, cfg, plans: list) -> None:
    """Move into place shards whose frames were all rendered by an interrupted run. Example: see render_dataset."""
    for plan in plans:
        if not shards.final_shard_dir(root, cfg.output.split, plan.shard).is_dir() and not plan.pending:
            finalize_planned_shard(root, cfg, plan)


def render_split(job: SplitJob, root: Path, models_dir: Path, bar) -> list:
    """Render the pending frames of one split with the recipe's executor; returns per-worker RSS lists.

    Example: see :func:`render_dataset`.
    """
    cfg, plans = job.cfg, job.plans
    executor = executor_for(cfg)
    threads = cfg.render.threads or executor.render_threads
    chunks = make_chunks(cfg, plans, root, cfg.workers)
    if not chunks:
        return []
    remaining = {p.shard: len(p.pending) for p in plans}

    def planner(chunk: Chunk) -> Chunk:
        frames = [job.planner.plan(i).to_dict() for i in chunk.indices]
        return Chunk(chunk.shard, chunk.shard_dir, chunk.indices, frames)

    setup = WorkerSetup.for_split(cfg, models_dir, threads, dataset_labels_dir(root) if cfg.labels.enabled else None,
                                  job.planner.blender_setup())
    by_shard = {p.shard: p for p in plans}

    def on_frame(shard: int, index: int) -> None:
        bar.update(1)
        remaining[shard] -= 1
        if remaining[shard] == 0:
            finalize_planned_shard(root, cfg, by_shard[shard])

    return executor.run(chunks, setup, shards.logs_dir(root), on_frame, planner)
