"""Views that follow a real split's GT poses (views.source): the pose <-> view round trip, the per-object
KDE against its source (two-sample Kolmogorov-Smirnov), determinism, the 3D kinds, errors and metadata."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import ks_2samp

from synthgen.blender_scenes import frame_planner
from synthgen.dataset import bop_io, shards
from synthgen.generate.config import RecipeError, content_fingerprint, load_recipe
from synthgen.generate.render import hull_vertices
from synthgen.generate.sampling import shell_camera
from synthgen.generate.view_source import QUANTITIES, ViewKde, source_views
from synthgen.geometry import as_rotation, pose_view, view_direction, view_pose
from synthgen.models import load_models
from tests.conftest import run_cli, tiny_overrides

# Per object: a non-uniform view distribution whose azimuth and in-plane angle straddle their wrap points.
SOURCE_PARAMS = {
    1: {"distance": ((820.0, 50.0, 0.7), (980.0, 30.0, 0.3)), "elevation": ((25.0, 6.0, 0.6), (60.0, 5.0, 0.4)),
        "azimuth": (350.0, 3.0), "inplane": (175.0, 10.0)},
    2: {"distance": ((700.0, 40.0, 1.0),), "elevation": ((40.0, 8.0, 1.0),), "azimuth": (150.0, 2.0),
        "inplane": (-20.0, 15.0)},
}


def _mixture(rng, n, parts):
    which = rng.choice(len(parts), size=n, p=[w for *_, w in parts])
    return np.array([rng.normal(parts[k][0], parts[k][1]) for k in which])


def draw_views(rng, n: int, params: dict) -> np.ndarray:
    """``(n, 4)`` views (distance, elevation, azimuth, inplane) of one object's synthetic real distribution."""
    mu, kappa = params["azimuth"]
    centre, sd = params["inplane"]
    return np.stack([_mixture(rng, n, params["distance"]), np.clip(_mixture(rng, n, params["elevation"]), -89, 89),
                     np.rad2deg(rng.vonmises(np.deg2rad(mu), kappa, n)) % 360.0,
                     (rng.normal(centre, sd, n) + 180.0) % 360.0 - 180.0], axis=1)


def write_source(root, per_object: dict, seed: int = 0, per_image: int = 3, scenes: int = 2):
    """A BOP split ``root`` (scenes 000001...) holding ``{obj_id: (n, 4) views}`` as GT poses, written with
    the project's BOP writer; the look-at point is jittered, as objects off the image centre are."""
    rng = np.random.default_rng(seed)
    entries = [(obj_id, v) for obj_id, views in per_object.items() for v in views]
    order = rng.permutation(len(entries))
    images = [order[i:i + per_image] for i in range(0, len(order), per_image)]
    for scene in range(scenes):
        gt, cam = {}, {}
        for im_id, members in enumerate(images[scene::scenes]):
            gt[im_id] = []
            for k in members:
                obj_id, (d, el, az, ip) = entries[k]
                R, t = view_pose(d, view_direction(el, az), ip, np.zeros(3), rng.uniform(-30, 30, 3))
                gt[im_id].append({"obj_id": int(obj_id), "cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist()})
            cam[im_id] = {"cam_K": [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1], "depth_scale": 1.0}
        shard = bop_io.shard_dir(root.parent, root.name, scene + 1)
        bop_io.save_json(bop_io.scene_gt_path(shard), gt)
        bop_io.save_json(bop_io.scene_camera_path(shard), cam)
    return root


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """300 GT poses of object 1 and 200 of object 2 in a two-scene test split."""
    rng = np.random.default_rng(7)
    views = {obj_id: draw_views(rng, n, SOURCE_PARAMS[obj_id]) for obj_id, n in ((1, 300), (2, 200))}
    return write_source(tmp_path_factory.mktemp("real") / "test", views), views


@pytest.fixture(scope="module")
def models():
    return load_models("builtin")


def planner_for(models, *overrides, recipe="linemod", environment=None):
    cfg = load_recipe(recipe, list(overrides))
    models = [m for m in models if cfg.objects.obj_ids is None or m.obj_id in cfg.objects.obj_ids]
    return frame_planner(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models}, environment)


def gt_views(specs) -> dict[int, np.ndarray]:
    """``{obj_id: (n, 4)}`` views of the first target of each planned frame, from its model-to-camera pose."""
    out: dict[int, list] = {}
    for spec in specs:
        o = spec.objects[0]
        R_w2c, t_w2c = as_rotation(spec.R_w2c), np.asarray(spec.t_w2c)
        v = pose_view(R_w2c @ as_rotation(o.R_m2w), R_w2c @ np.asarray(o.t_m2w) + t_w2c)
        out.setdefault(o.obj_id, []).append([v[q] for q in QUANTITIES])
    return {k: np.array(v) for k, v in out.items()}


# ---------------------------------------------------------------------------------------- parameterisation


def test_pose_view_inverts_view_pose():
    rng = np.random.default_rng(0)
    views = np.stack([rng.uniform(100, 3000, 400), rng.uniform(-89.9, 89.9, 400), rng.uniform(0, 360, 400),
                      rng.uniform(-180, 180, 400)], axis=1)
    views[:2, 1] = [90.0, -90.0]  # straight above and below the object, looked at with a jitter
    poses = [view_pose(d, view_direction(el, az), ip, np.zeros(3), rng.uniform(-50, 50, 3)) for d, el, az, ip in views]
    got = pose_view(np.array([R for R, _ in poses]), np.array([t for _, t in poses]))
    for col, q in enumerate(QUANTITIES):
        diff = got[q] - views[:, col]
        if q in ("azimuth", "inplane"):
            diff = (diff + 180.0) % 360.0 - 180.0
        tol = 1e-6 if q != "azimuth" else 1e-4  # the pole's azimuth is defined by a 1e-14 mm offset only
        assert np.abs(diff[2:] if q == "azimuth" else diff).max() < tol, q
    one = pose_view(*poses[5])
    assert np.isclose(one["distance"], views[5, 0]) and np.ndim(one["elevation"]) == 0


def test_the_sampler_records_the_view_of_its_pose():
    """What shell_camera writes to the sidecar's view is pose_view of the camera it builds (target at the origin)."""
    cfg = load_recipe("linemod", ["views.lookat_jitter_mm=60", "views.elevation_min=-90"])
    rng = np.random.default_rng(3)
    for _ in range(300):
        R, t, info = shell_camera(rng, cfg.views)
        v = pose_view(R, t)
        assert np.isclose(v["distance"], info.distance) and np.isclose(v["elevation"], info.elevation)
        assert abs((v["azimuth"] - info.azimuth + 180) % 360 - 180) < 1e-7
        assert abs((v["inplane"] - info.inplane + 180) % 360 - 180) < 1e-7


# ------------------------------------------------------------------------------------------- the KDE


def test_source_views_are_the_written_poses(source):
    root, views = source
    got = source_views(root)
    assert sorted(got) == [1, 2] and len(got[1]) == 300 and len(got[2]) == 200
    ref = views[1][np.lexsort(views[1].T)]
    assert np.allclose(got[1][np.lexsort(got[1].T)], ref, atol=1e-6)


def test_kde_wraps_the_circle_and_reflects_elevation():
    data = np.array([[500.0, 89.0, 359.0, 179.0], [520.0, 85.0, 1.0, -179.0], [480.0, 88.0, 0.5, 178.0]])
    s = ViewKde(data, 1.0).sample(np.random.default_rng(0), 5000)
    assert (s[:, 1] <= 90).all() and (s[:, 2] >= 0).all() and (s[:, 2] < 360).all()
    assert (s[:, 3] >= -180).all() and (s[:, 3] < 180).all()
    # The kernels are as narrow as the data about 0/360 and +-180, not as wide as the circle.
    assert (np.minimum(s[:, 2], 360 - s[:, 2]) < 15).mean() > 0.99
    assert (np.abs(s[:, 3]) > 165).mean() > 0.99


def test_views_follow_the_source_and_the_uniform_shell_does_not(models, source):
    """500 views per object through the planner: KS does not reject at 1 % against the source; the
    recipe's own uniform shell does, for every quantity."""
    root, _ = source
    real = source_views(root)
    common = ["objects.obj_ids=[1,2]", "objects.selection=cycle", "num_images=1000"]
    follow, shell = planner_for(models, *common, f"views.source={root}"), planner_for(models, *common)
    drawn = gt_views([follow.plan(i) for i in range(1000)])
    uniform = gt_views([shell.plan(i) for i in range(300)])
    for obj_id in (1, 2):
        assert len(drawn[obj_id]) == 500
        for col, q in enumerate(QUANTITIES):
            follows = ks_2samp(real[obj_id][:, col], drawn[obj_id][:, col]).pvalue
            shell = ks_2samp(real[obj_id][:, col], uniform[obj_id][:, col]).pvalue
            assert follows > 0.01, (obj_id, q, follows)
            assert shell < 0.01, (obj_id, q, shell)


def test_source_views_are_deterministic_and_recorded(models, source):
    root, _ = source
    overrides = ["objects.obj_ids=[1,2]", f"views.source={root}"]
    a = [planner_for(models, *overrides).plan(i).to_dict() for i in (4, 0, 9)]
    b = planner_for(models, *overrides)
    assert a == [b.plan(i).to_dict() for i in (4, 0, 9)]
    spec = b.plan(9)
    assert spec.view_info.source_obj_id == spec.objects[0].obj_id
    for other in ("seed=1", "views.source_bandwidth=0.1"):
        planner = planner_for(models, *overrides, other)
        assert a != [planner.plan(i).to_dict() for i in (4, 0, 9)], other


def test_quadrants_restrict_the_source_views(models, source):
    root, _ = source
    planner = planner_for(models, "objects.obj_ids=[1]", f"views.source={root}", "views.quadrant_weights=[1,0,0,1]")
    az = gt_views(planner.plan(i) for i in range(40))[1][:, 2]
    assert ((az < 90) | (az >= 270)).all()
    assert ((az >= 270) & (az < 330)).any()


def test_interior_and_tabletop_views_follow_the_source(models, source):
    """Junk-shop-like interiors: the first target's model-frame view is the drawn one; tabletop (physics):
    the camera's view of the table centre is."""
    from tests.test_planning import table_environment

    root, _ = source
    env, _ = table_environment()
    planner = planner_for(models, "objects.obj_ids=[1]", f"views.source={root}", "scene.targets_max=2",
                          "views.max_tries=2000", recipe="junkshop", environment=env)
    specs = [planner.plan(i) for i in range(3)]
    got = gt_views(specs)[1]
    for spec, row in zip(specs, got):
        info = spec.view_info
        assert info.source_obj_id == 1
        assert np.allclose(row[:2], [info.distance, info.elevation], atol=1e-6)
        assert abs((row[2] - info.azimuth + 180) % 360 - 180) < 1e-6
    table = planner_for(models, "objects.obj_ids=[1,2]", f"views.source={root}", recipe="clutter")
    spec = table.plan(0)
    v = pose_view(as_rotation(spec.R_w2c), np.asarray(spec.t_w2c))  # the table centre is the world origin
    assert spec.view_info.source_obj_id == spec.objects[0].obj_id
    assert np.isclose(v["distance"], spec.view_info.distance) and np.isclose(v["elevation"], spec.view_info.elevation)


# ---------------------------------------------------------------------------------- errors and metadata


def test_bad_sources_are_recipe_errors_naming_the_key(models, source, tmp_path):
    root, _ = source
    (tmp_path / "empty").mkdir()
    for path in (tmp_path / "missing", tmp_path / "empty"):
        with pytest.raises(RecipeError, match=r"views\.source"):
            load_recipe("linemod", [f"views.source={path}"])
    with pytest.raises(RecipeError, match=r"views\.source.*obj_id 3, 4, 5, 6, 7, 8 \(it has: 1, 2\)"):
        planner_for(models, f"views.source={root}")
    with pytest.raises(RecipeError, match=r"views\.source_bandwidth"):
        load_recipe("linemod", [f"views.source={root}", "views.source_bandwidth=0"])


@pytest.mark.parametrize("case", ["missing", "no_gt", "other_objects"])
def test_bad_source_is_one_line_exit_2_and_nothing_written(tmp_path, case):
    if case == "missing":
        path = tmp_path / "nowhere" / "test"
    elif case == "no_gt":
        path = tmp_path / "test"
        bop_io.save_json(bop_io.scene_camera_path(path / "000001"), {0: {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}})
    else:
        path = write_source(tmp_path / "test", {9: draw_views(np.random.default_rng(0), 6, SOURCE_PARAMS[2])},
                            scenes=1)
    out = tmp_path / "out"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=1", f"views.source={path}"))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "views.source" in lines[0] and "Traceback" not in result.stderr, result.stderr
    assert not out.exists()


def test_source_content_counts_in_the_fingerprint_and_metadata(source, tmp_path):
    root, views = source
    copy = write_source(tmp_path / "test", views)
    cfg = load_recipe("linemod", [f"views.source={copy}", f"out={tmp_path / 'out'}"])
    before = content_fingerprint(cfg)
    assert before == content_fingerprint(load_recipe("linemod", [f"views.source={copy}"]))
    assert before != content_fingerprint(load_recipe("linemod", [f"views.source={copy}",
                                                                 "views.source_bandwidth=0.3"]))
    shards.prepare_output(tmp_path / "out", cfg)
    meta = json.loads((tmp_path / "out" / shards.META_FILE).read_text())
    assert meta["views_source"][0]["path"] == str(copy) and len(meta["views_source"][0]["sha256"]) == 64
    gt = bop_io.load_json(bop_io.scene_gt_path(copy / "000001"))
    gt["0"][0]["cam_t_m2c"][2] += 1.0
    bop_io.save_json(bop_io.scene_gt_path(copy / "000001"), gt)
    assert content_fingerprint(cfg) != before
    with pytest.raises(shards.OutputError, match="different recipe"):  # no silent resume over edited poses
        shards.prepare_output(tmp_path / "out", cfg)


def test_without_a_source_its_bandwidth_is_not_content():
    assert content_fingerprint(load_recipe("linemod")) == content_fingerprint(
        load_recipe("linemod", ["views.source_bandwidth=0.2"]))


# -------------------------------------------------------------------------------------------- Blender


@pytest.mark.bpy
def test_rendered_gt_follows_the_source(tmp_path):
    """Two tiny linemod renders with views.source: the written scene_gt poses are views of the source's range."""
    rng = np.random.default_rng(1)
    params = {"distance": ((400.0, 15.0, 1.0),), "elevation": ((35.0, 5.0, 1.0),), "azimuth": (200.0, 8.0),
              "inplane": (-30.0, 5.0)}
    root = write_source(tmp_path / "real" / "test", {1: draw_views(rng, 60, params)}, scenes=1)
    real = source_views(root)[1]
    out = tmp_path / "ds"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=2", "render.samples=4",
                                                                  "objects.obj_ids=[1]", f"views.source={root}"))
    assert result.returncode == 0, result.stderr
    gt = bop_io.load_json(bop_io.scene_gt_path(out / "train_pbr" / "000000"), keys_to_int=True)
    assert sorted(gt) == [0, 1]
    kernel = ViewKde(real, 0.5).noise
    spread = 4 * np.sqrt((kernel ** 2).sum(axis=1))  # four kernel standard deviations per quantity
    for entries in gt.values():
        v = pose_view(as_rotation(entries[0]["cam_R_m2c"]), entries[0]["cam_t_m2c"])
        for col, q in enumerate(QUANTITIES):
            assert real[:, col].min() - spread[col] <= v[q] <= real[:, col].max() + spread[col], (q, v[q])
    meta = shards.read_meta(out)
    assert meta["views_source"][0]["path"] == str(root)
