"""One frame from rendered passes to files (pure numpy; the render worker's per-frame pipeline).

The Blender worker renders a frame's passes (:class:`RenderedPasses`) and hands them to
:func:`process_frame`, which applies the exposure, composes the background, derives the BOP ground truth
(:func:`synthgen.generate.annotate.annotate`) and records the exposure in the sidecar labels;
:func:`write_frame` then stores the frame's files and, last, its JSON fragment
(:func:`synthgen.dataset.shards.write_fragment`). Nothing here needs Blender, so the ground truth is tested on
synthetic passes.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from synthgen.dataset import bop_io
from synthgen.generate.annotate import FrameAnnotations, annotate
from synthgen.generate.backgrounds import PhotoBackgrounds, frame_background
from synthgen.blender_scenes import scene_kind
from synthgen.generate.color import auto_exposure
from synthgen.generate.sampling import FrameSpec
from synthgen.dataset.shards import write_fragment


@dataclass
class RenderedPasses:
    """The renderer's output for one frame.

    ``rgba``: (H,W,4) float linear premultiplied, before exposure; ``depth_m``: (H,W) planar depth in
    metres (background >= 1e9); ``index``: (H,W) object pass index, ``gt_id + 1`` for instance ``gt_id``.

    Example: ``RenderedPasses(*scene.render(spec))``.
    """

    rgba: np.ndarray
    depth_m: np.ndarray
    index: np.ndarray


@dataclass(frozen=True)
class FrameSettings:
    """What the recipe says about turning passes into a frame's files (the same for every frame).

    Example: ``FrameSettings.from_recipe(cfg).depth_scale``.
    """

    exposure: float
    auto_exposure: bool
    backgrounds: object  # the recipe's ``backgrounds`` section, for :func:`frame_background`
    seed: int
    depth_scale: float
    visib_delta_mm: float
    jpeg_quality: int
    keep_object_rgba: bool

    @classmethod
    def from_recipe(cls, cfg) -> "FrameSettings":
        """The settings of a resolved recipe (of one split), or of a worker's :class:`~synthgen.generate.worker_setup.WorkerSetup`.

        An object-only RGBA for re-pasting is kept only over a 2D background, not inside a 3D scene.

        Example: ``settings = FrameSettings.from_recipe(OmegaConf.create(recipe_yaml))``.
        """
        return cls(exposure=float(cfg.render.exposure), auto_exposure=bool(cfg.render.auto_exposure),
                   backgrounds=cfg.backgrounds, seed=int(cfg.seed), depth_scale=float(cfg.output.depth_scale),
                   visib_delta_mm=float(cfg.output.visib_delta_mm), jpeg_quality=int(cfg.output.jpeg_quality),
                   keep_object_rgba=bool(cfg.backgrounds.save_object_rgba
                                         and scene_kind(cfg.scene.kind).background_2d))


def frame_exposure(rgba: np.ndarray, settings: FrameSettings) -> float:
    """The factor the frame's linear colours are scaled by: the recipe's, times auto-exposure's if on.

    Example: ``frame_exposure(passes.rgba, settings)``.
    """
    if settings.auto_exposure:
        return settings.exposure * auto_exposure(rgba)
    return settings.exposure


def process_frame(passes: RenderedPasses, spec: FrameSpec, settings: FrameSettings, models_by_id: dict,
                  photos: PhotoBackgrounds | None = None, object_labels: dict | None = None) -> FrameAnnotations:
    """Exposure, background, BOP annotations and sidecar labels of one rendered frame; ``passes`` is left as is.

    ``models_by_id``: ``{obj_id: ObjectModel}``; ``photos``: the background photos of
    ``backgrounds.kind=photos``; ``object_labels``: ``{obj_id: (Aspects, keypoint sets)}`` (None:
    ``labels.enabled=false``).

    Example: ``ann = process_frame(RenderedPasses(rgba, z, idx), spec, settings, {1: model})``.
    """
    exposure = frame_exposure(passes.rgba, settings)
    rgba = passes.rgba.copy()
    rgba[..., :3] *= exposure
    background = frame_background(settings.backgrounds, settings.seed, spec.background_index, spec.width,
                                  spec.height, spec.background_rgb, photos)
    ann = annotate(spec, rgba, passes.depth_m, passes.index, models_by_id, settings.depth_scale,
                   settings.visib_delta_mm, background, settings.backgrounds.color_match,
                   settings.keep_object_rgba, object_labels)
    ann.labels["exposure"] = float(exposure)
    return ann


def frame_fragment(ann: FrameAnnotations) -> dict:
    """The frame's JSON fragment: its scene_camera, scene_gt, scene_gt_info entries and sidecar labels.

    Example: ``frame_fragment(ann)["scene_gt_info"][0]["visib_fract"]``.
    """
    return {"scene_camera": ann.scene_camera, "scene_gt": ann.scene_gt, "scene_gt_info": ann.scene_gt_info,
            "labels": ann.labels}


def write_frame(shard_dir: Path, im_id: int, ann: FrameAnnotations, settings: FrameSettings) -> None:
    """Write frame ``im_id``'s image files into ``shard_dir``, then its JSON fragment.

    The fragment is stored last (atomically), so a frame counts as done only when all of its files exist.

    Example: ``write_frame(tmp_shard, spec.im_id, process_frame(passes, spec, settings, models), settings)``.
    """
    shard_dir = Path(shard_dir)
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        bop_io.image_folder(shard_dir, sub).mkdir(parents=True, exist_ok=True)
    if ann.object_rgba is not None:
        bop_io.save_rgba(bop_io.rgba_path(shard_dir, im_id), ann.object_rgba)
    bop_io.save_rgb(bop_io.rgb_path(shard_dir, im_id), ann.rgb, jpeg_quality=settings.jpeg_quality)
    bop_io.save_depth(bop_io.depth_path(shard_dir, im_id), ann.depth_mm, settings.depth_scale)
    for gt_id, (mask, mask_visib) in enumerate(zip(ann.masks, ann.masks_visib)):
        bop_io.save_mask(bop_io.mask_path(shard_dir, im_id, gt_id), mask)
        bop_io.save_mask(bop_io.mask_visib_path(shard_dir, im_id, gt_id), mask_visib)
    write_fragment(shard_dir, im_id, frame_fragment(ann))


class FrameWriter:
    """Turns rendered frames into their files on one background thread while the next frame renders.

    Frames are processed and written one at a time, in the order they were submitted, each exactly as
    :func:`process_frame` then :func:`write_frame` would in the caller's thread, so the files are the same;
    ``done(index)`` is called in the caller's thread once a frame's files and fragment are all written.
    An error of a frame is raised by the next :meth:`submit` or by :meth:`drain`.

    Example::

        with FrameWriter(settings, models, photos, labels, done=lambda i: print(i, "written")) as writer:
            for spec in specs:
                writer.submit(shard_dir, spec, RenderedPasses(*scene.render(spec)))
            writer.drain()
    """

    def __init__(self, settings: FrameSettings, models_by_id: dict, photos: PhotoBackgrounds | None,
                 object_labels: dict | None, done: Callable[[int], None]):
        self.settings, self.models_by_id, self.photos, self.object_labels = settings, models_by_id, photos, object_labels
        self.done = done
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="synthgen-frame-writer")
        self.pending: tuple[Future, int] | None = None

    def _write(self, shard_dir: Path, spec: FrameSpec, passes: RenderedPasses) -> None:
        ann = process_frame(passes, spec, self.settings, self.models_by_id, self.photos, self.object_labels)
        write_frame(shard_dir, spec.im_id, ann, self.settings)

    def submit(self, shard_dir: Path, spec: FrameSpec, passes: RenderedPasses) -> None:
        """Queue frame ``spec`` after waiting for the previous one (whose ``done`` is then called).

        Example: ``writer.submit(shard_dir, spec, passes)``.
        """
        self.drain()
        self.pending = (self.pool.submit(self._write, shard_dir, spec, passes), spec.index)

    def drain(self) -> None:
        """Wait until the queued frame is written and call its ``done``. Example: ``writer.drain()``."""
        if self.pending is not None:
            future, index = self.pending
            self.pending = None
            future.result()
            self.done(index)

    def __enter__(self) -> "FrameWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(wait=True)
