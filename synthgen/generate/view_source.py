"""Camera views that follow a real split's ground truth (``views.source``), pure numpy.

``views.source`` names a BOP split folder (scene folders ``000001/`` ... with ``scene_gt.json`` and
``scene_camera.json``), one scene folder, or one ``scene_gt.json`` with its ``scene_camera.json`` beside it.
Every GT pose is turned into the sampler's view, :func:`synthgen.geometry.pose_view` (camera distance,
elevation, azimuth and in-plane angle in the object's model frame, the inverse of
:func:`synthgen.geometry.view_pose`), and each object gets a kernel density estimate of its views
(:class:`ViewKde`). A frame's camera is then drawn from the KDE of its (first) target with the frame's
own random generator, so a recipe and seed still give the same bytes.

The KDE is Gaussian with Scott's bandwidth times ``views.source_bandwidth`` (default 0.5: Scott's rule
assumes one bell-shaped cluster and blurs a real split's several clusters together). Azimuth and in-plane angle
are circular: their spread is measured about their circular mean and the kernels wrap around the circle
(a drawn 361 deg is 1 deg), elevation is reflected at +-90 deg and distance at 0.

Example::

    source = load_view_source(cfg.views, [1, 2])        # cfg.views.source = "lm/test"
    R_w2c, t_w2c, info = source.of(1).camera(np.random.default_rng(0), cfg.views)
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import read_shard
from synthgen.errors import SynthgenError
from synthgen.generate.config import RecipeError, split_recipe
from synthgen.generate.sampling import SamplingError, ViewInfo
from synthgen.geometry import pose_view, view_direction, view_pose

SOURCE_KEY = "views.source"
#: The drawn quantities, in the column order of :attr:`ViewKde.data`.
QUANTITIES = ("distance", "elevation", "azimuth", "inplane")
CIRCULAR = np.array([False, False, True, True])
RANGE_BATCH = 256  # candidates drawn at once when the azimuth must fall in a range (a view quadrant)
RANGE_BATCHES = 40


def _bad(message: str) -> RecipeError:
    return RecipeError(f"bad value for '{SOURCE_KEY}': {message}")


def source_scenes(path) -> list[Path]:
    """The scene folders of a ``views.source`` path: a split folder's scene folders that hold a
    ``scene_gt.json``, a scene folder, or the folder of a ``scene_gt.json``. Raises :class:`RecipeError`
    naming ``views.source`` when the path does not exist or holds no GT.

    Example: ``source_scenes("lm/test")  # [Path('lm/test/000001'), ...]``.
    """
    path = Path(path)
    if not path.exists():
        raise _bad(f"path '{path}' does not exist")
    if path.is_file():
        if path.name != bop_io.scene_gt_path(path.parent).name:
            raise _bad(f"'{path}' is neither a BOP split or scene folder nor a scene_gt.json")
        scenes = [path.parent]
    elif bop_io.scene_gt_path(path).is_file():
        scenes = [path]
    else:
        scenes = [bop_io.shard_dir(path.parent, path.name, i) for i in bop_io.shard_ids(path)]
        scenes = [s for s in scenes if bop_io.scene_gt_path(s).is_file()]
    if not scenes:
        raise _bad(f"'{path}' holds no GT (no scene folder with a scene_gt.json)")
    return scenes


def source_digest(path) -> str:
    """sha256 of what a ``views.source`` draws from: the names (relative to the source) and bytes of its
    scenes' ``scene_gt.json`` and ``scene_camera.json``; part of the recipe's content fingerprint.

    Example: ``source_digest("lm/test")[:12]``.
    """
    path = Path(path)
    base = path.parent if path.is_file() else path
    digest = hashlib.sha256()
    for scene in source_scenes(path):
        for file in (bop_io.scene_gt_path(scene), bop_io.scene_camera_path(scene)):
            digest.update(str(file.relative_to(base)).encode() + b"\0")
            digest.update(file.read_bytes() if file.is_file() else b"")
    return digest.hexdigest()


def source_views(path) -> dict[int, np.ndarray]:
    """``{obj_id: (n, 4) views}`` of every GT pose of a ``views.source`` path, columns :data:`QUANTITIES`
    (:func:`synthgen.geometry.pose_view` of ``cam_R_m2c``, ``cam_t_m2c``). A missing or malformed scene
    file raises :class:`RecipeError` naming ``views.source`` and the file.

    Example: ``source_views("lm/test")[1][:, 1].mean()  # mean elevation of object 1``.
    """
    poses: dict[int, list] = {}
    for scene in source_scenes(path):
        if not scene.name.isdigit():
            raise _bad(f"'{scene}' is not a BOP scene folder (named by its scene id: 000001, ...)")
        try:
            frames = read_shard(scene)
            for frame in frames:
                for obj_id, R, t in zip(frame.obj_ids, frame.R, frame.t):
                    poses.setdefault(int(obj_id), []).append((R, t))
        except SynthgenError as exc:
            raise _bad(str(exc)) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise _bad(f"{bop_io.scene_gt_path(scene)}: malformed GT entry ({exc})") from None
    views = {}
    for obj_id, pairs in sorted(poses.items()):
        v = pose_view(np.array([R for R, _ in pairs]), np.array([t for _, t in pairs]))
        views[obj_id] = np.stack([v[q] for q in QUANTITIES], axis=1)
    return views


def _wrap(x, period: float = 360.0):
    """Angles (deg) wrapped to [-period/2, period/2)."""
    return (np.asarray(x, float) + period / 2) % period - period / 2


def _fold(samples: np.ndarray) -> np.ndarray:
    """Drawn views brought back to their domains: distance reflected at 0, elevation reflected at +-90,
    azimuth wrapped to [0, 360), in-plane angle wrapped to [-180, 180)."""
    out = samples.copy()
    out[:, 0] = np.abs(out[:, 0])
    lifted = (out[:, 1] + 90.0) % 360.0
    out[:, 1] = np.where(lifted > 180.0, 360.0 - lifted, lifted) - 90.0
    out[:, 2] %= 360.0
    out[:, 3] = _wrap(out[:, 3])
    return out


@dataclass
class ViewKde:
    """A Gaussian kernel density estimate of views (rows of :data:`QUANTITIES`), circular in azimuth and
    in-plane angle. Drawing picks a data row at random and adds kernel noise ``N(0, (f h)^2 S)``: ``S`` the
    views' covariance (angles as deviations from their circular mean, wrapped), ``h = n^(-1/8)`` Scott's
    factor for four dimensions, ``f`` = ``bandwidth``; the result is folded back (:func:`_fold`).

    Example: ``ViewKde(views[1], 0.5).sample(np.random.default_rng(0), 500).shape  # (500, 4)``.
    """

    data: np.ndarray
    bandwidth: float = 0.5

    def __post_init__(self):
        self.data = np.asarray(self.data, float).reshape(-1, len(QUANTITIES))
        n = len(self.data)
        centre = self.data.mean(axis=0)
        angles = np.deg2rad(self.data[:, CIRCULAR])
        centre[CIRCULAR] = np.rad2deg(np.arctan2(np.sin(angles).mean(0), np.cos(angles).mean(0)))
        dev = self.data - centre
        dev[:, CIRCULAR] = _wrap(dev[:, CIRCULAR])
        cov = np.atleast_2d(np.cov(dev.T)) if n > 1 else np.zeros((4, 4))
        w, V = np.linalg.eigh(cov)
        scott = n ** (-1.0 / (len(QUANTITIES) + 4))
        self.noise = V * np.sqrt(np.clip(w, 0.0, None)) * (scott * self.bandwidth)  # noise = z @ noise.T

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` views (rows of :data:`QUANTITIES`) drawn with ``rng``. Example: see the class."""
        picks = self.data[rng.integers(len(self.data), size=size)]
        return _fold(picks + rng.standard_normal((size, len(QUANTITIES))) @ self.noise.T)

    def draw(self, rng: np.random.Generator, azimuth_range=None) -> np.ndarray:
        """One view; with ``azimuth_range`` ``(lo, hi)`` (deg) the first of batches of candidates whose
        azimuth lies in ``[lo, hi)`` (the KDE restricted to it). Raises :class:`SamplingError` when
        ``RANGE_BATCHES`` batches hold none.

        Example: ``ViewKde(views[1]).draw(rng, (90.0, 180.0))  # distance, elevation, azimuth, inplane``.
        """
        if azimuth_range is None:
            return self.sample(rng, 1)[0]
        lo, hi = azimuth_range
        for _ in range(RANGE_BATCHES):
            batch = self.sample(rng, RANGE_BATCH)
            inside = np.nonzero((batch[:, 2] >= lo) & (batch[:, 2] < hi))[0]
            if len(inside):
                return batch[inside[0]]
        raise SamplingError(f"{SOURCE_KEY}: its poses hold (almost) no views with an azimuth in [{lo}, {hi}) deg "
                            f"for the view quadrant; drop views.quadrant_weights or raise views.source_bandwidth")


@dataclass
class TargetViews:
    """The views of one target drawn from its :class:`ViewKde`, in its model frame: the target's model-to-world
    pose is ``(R_m2w, t_m2w)`` (identity for a target at the world origin).

    Example: ``R_w2c, t_w2c, info = source.of(1).camera(rng, cfg.views)``.
    """

    kde: ViewKde
    obj_id: int
    R_m2w: np.ndarray
    t_m2w: np.ndarray

    def camera(self, rng: np.random.Generator, views, azimuth_range=None):
        """A camera ``(R_w2c, t_w2c, info)`` whose view of the target (distance, elevation, azimuth, in-plane
        angle: :func:`synthgen.geometry.pose_view` of its model-to-camera pose) is a KDE draw; it looks at the
        model origin plus the recipe's jitter (``views.lookat_jitter_mm``, model frame). ``info`` records the
        view and ``source_obj_id``.

        Example: see the class.
        """
        distance, elevation, azimuth, inplane = (float(x) for x in self.kde.draw(rng, azimuth_range))
        jitter = rng.uniform(-1.0, 1.0, 3) * views.lookat_jitter_mm
        R_m2c, t_m2c = view_pose(distance, view_direction(elevation, azimuth), inplane, np.zeros(3), jitter)
        R_w2c = R_m2c @ self.R_m2w.T
        info = ViewInfo(distance=distance, elevation=elevation, azimuth=azimuth, inplane=inplane,
                        source_obj_id=self.obj_id)
        return R_w2c, t_m2c - R_w2c @ self.t_m2w, info


@dataclass
class ViewSource:
    """The per-object view KDEs of a ``views.source`` (``kdes`` by obj_id), its ``path`` and ``sha256``
    (:func:`source_digest`).

    Example: ``load_view_source(cfg.views, [1]).of(1).camera(rng, cfg.views)``.
    """

    path: str
    sha256: str
    kdes: dict

    def of(self, obj_id: int, R_m2w=None, t_m2w=None) -> TargetViews:
        """The views of target ``obj_id`` at model-to-world pose ``(R_m2w, t_m2w)`` (default: the world origin).

        Example: ``source.of(1, placement.R_m2w, placement.t_m2w)``.
        """
        R = np.eye(3) if R_m2w is None else np.asarray(R_m2w, float)
        t = np.zeros(3) if t_m2w is None else np.asarray(t_m2w, float)
        return TargetViews(self.kdes[int(obj_id)], int(obj_id), R, t)


def load_view_source(views, obj_ids) -> ViewSource | None:
    """The :class:`ViewSource` of a recipe's ``views`` section for the objects ``obj_ids``; None without
    ``views.source``. Raises :class:`RecipeError` naming ``views.source`` when the path does not exist, holds
    no GT, or holds none of some of the objects.

    Example: ``load_view_source(cfg.views, sorted(models_by_id))``.
    """
    if not views.source:
        return None
    by_object = source_views(views.source)
    missing = sorted(int(i) for i in obj_ids if int(i) not in by_object)
    if missing:
        have = ", ".join(str(i) for i in by_object) or "none"
        raise _bad(f"'{views.source}' has no GT poses of obj_id {', '.join(map(str, missing))} (it has: {have}); "
                   "render only those it has with objects.obj_ids")
    kdes = {int(i): ViewKde(by_object[int(i)], float(views.source_bandwidth)) for i in obj_ids}
    return ViewSource(str(views.source), source_digest(views.source), kdes)


def recipe_view_sources(cfg) -> list[dict]:
    """``[{"split", "path", "sha256"}]`` of each of the recipe's splits (or of the recipe itself, without
    splits) whose views follow a ``views.source``; what the dataset's metadata and content fingerprint
    record, so editing the source's files is a different dataset.

    Example: ``recipe_view_sources(load_recipe("linemod", ["views.source=lm/test"]))[0]["sha256"][:12]``.
    """
    recipes = [split_recipe(cfg, name) for name in cfg.splits] if cfg.splits else [cfg]
    return [{"split": sub.output.split, "path": str(sub.views.source), "sha256": source_digest(sub.views.source)}
            for sub in recipes if sub.views.source]
