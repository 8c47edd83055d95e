"""Ground truth of every recipe and split against independent geometry, and every frame a pure function of
(recipe, seed, index): the same bytes whatever the number of workers and after kill -9 + resume.

Each render uses two workers and two frames per shard, so the checked frames include the first frame of
each worker, of each shard and (junkshop: ``scene.layouts=3``) of each layout.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from synthgen.dataset.geometry_check import check_geometry
from synthgen.dataset.shards import declared_splits
from synthgen.dataset.validate import validate_dataset

from .conftest import ROOT, TINY, run_cli, write_room_blend
from .test_render_runs import dataset_digest
from .test_render_scenes import SMALL_3D

pytestmark = pytest.mark.bpy

# At 160x120 an instance of 150+ pixels already has a meaningful centroid; the limits are the
# full-size ones (IoU >= 0.98, centroid offset < 0.3 px), which the sub-pixel offset of a wrong pose breaks.
MIN_PIXELS = 150
FEW = ["workers=2", "frames_per_shard=2"]
RECIPES = {
    "linemod": [*TINY, "num_images=4", "labels.enabled=false"],
    "voc": [*TINY, "num_images=4", "labels.enabled=false"],
    "clutter": [*SMALL_3D, "num_images=4"],
    "junkshop": [*SMALL_3D, "num_images=4", "views.r_min=350", "views.r_max=600"],
    "cars": ["camera.width=160", "camera.height=160", "camera.fx=140", "camera.fy=140.3", "camera.cx=79.6",
             "camera.cy=80.2", "render.samples=4", "render.denoise=false", "progress=false", "labels.enabled=false",
             "splits.train_pbr.num_images=4", "splits.val.num_images=2", "splits.test.num_images=2"],
    "curriculum": [*SMALL_3D, "views.r_min=350", "views.r_max=600", "splits.train_uniform.num_images=3",
                   "splits.train_photos.num_images=3", "splits.train_junkshop.num_images=4"],
}


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_split_matches_the_mesh_posed_by_its_ground_truth(tmp_path, recipe):
    out = tmp_path / recipe
    result = run_cli("render", f"recipe={recipe}", f"out={out}", *RECIPES[recipe], *FEW)
    assert result.returncode == 0, result.stderr
    for split in declared_splits(out):
        assert validate_dataset(out, split) == []
        report = check_geometry(out, split)
        assert report.large(MIN_PIXELS), f"{split}: no instance of {MIN_PIXELS}+ px to check"
        assert report.failures(MIN_PIXELS) == [], report.summary(MIN_PIXELS)


def _render_killed_then_resumed(out: Path, recipe_args: list[str]) -> None:
    """Start a two-worker render, kill -9 it once shard 1 has a finished frame, then resume it."""
    cmd = [sys.executable, "-m", "synthgen.cli", "render", f"out={out}", *recipe_args, "workers=2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    partial = out / ".synthgen_tmp" / "train_pbr" / "000001" / "frag" / "000000.json"
    deadline = time.time() + 400
    while not partial.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and both Blender workers
    proc.wait()
    result = run_cli("render", f"out={out}", *recipe_args, "workers=2")
    assert result.returncode == 0, result.stderr


def _one_worker_equals_two_killed_and_resumed(tmp_path: Path, args: list[str]) -> Path:
    """Render ``args`` with one worker, and with two killed with -9 and resumed; assert the same bytes and
    return the one-worker dataset's folder."""
    one = tmp_path / "workers1"
    result = run_cli("render", f"out={one}", *args, "workers=1")
    assert result.returncode == 0, result.stderr
    resumed = tmp_path / "workers2_killed_and_resumed"
    _render_killed_then_resumed(resumed, args)
    assert dataset_digest(resumed) == dataset_digest(one)
    return one


def _scene_args(tmp_path: Path, scene: str) -> list[str]:
    """Recipe overrides of a small render of ``scene`` (``blend``: the junk shop recipe in a written room .blend)."""
    if scene == "blend":
        blend = write_room_blend(tmp_path / "room.blend")
        return ["recipe=junkshop", f"scene.blend={blend}", "views.r_min=500", "views.r_max=900", *SMALL_3D]
    return [f"recipe={scene}", *SMALL_3D]


@pytest.mark.parametrize("scene", ["clutter", "blend"])  # junkshop: its own test below
def test_scene_frames_are_identical_across_workers_and_resume(tmp_path, scene):
    args = [*_scene_args(tmp_path, scene), "num_images=6", "frames_per_shard=2"]
    one = _one_worker_equals_two_killed_and_resumed(tmp_path, args)
    assert check_geometry(one).failures(MIN_PIXELS) == []


# The blend scene on another seed: the same command twice, and two workers killed with -9 and resumed, give the
# bytes of one worker (junkshop on two seeds is the test at the end of this file).
@pytest.mark.parametrize("scene, seed", [("blend", 9)])
def test_same_command_twice_and_other_worker_counts_give_the_same_bytes(tmp_path, scene, seed):
    args = [*_scene_args(tmp_path, scene), "num_images=4", "frames_per_shard=2", f"seed={seed}"]
    digests = []
    for name in ("first", "again"):
        result = run_cli("render", f"out={tmp_path / name}", *args, "workers=1")
        assert result.returncode == 0, result.stderr
        digests.append(dataset_digest(tmp_path / name))
    assert digests[1] == digests[0]
    resumed = tmp_path / "resumed"  # two workers, killed with -9 and resumed
    _render_killed_then_resumed(resumed, args)
    assert dataset_digest(resumed) == digests[0]


def test_one_cad_model_gives_several_instances_with_their_own_ground_truth(tmp_path):
    import json

    import numpy as np
    import trimesh

    from synthgen.dataset.bop_io import load_mask, mask_visib_path
    from synthgen.models import load_models

    part = tmp_path / "part.ply"
    model = load_models("builtin", obj_ids=[3])[0]
    trimesh.Trimesh(model.vertices, model.faces, process=False).export(part)
    out = tmp_path / "bin"
    result = run_cli("render", "recipe=clutter", f"out={out}", f"objects.source={part}", *SMALL_3D, "num_images=2",
                     "scene.targets_min=4", "scene.targets_max=4")
    assert result.returncode == 0, result.stderr
    assert validate_dataset(out) == []
    gts = json.loads((out / "train_pbr/000000/scene_gt.json").read_text())
    cams = json.loads((out / "train_pbr/000000/scene_camera.json").read_text())
    written = load_models(out / "models")[0]
    shard = out / "train_pbr/000000"
    for im, entries in gts.items():
        assert [g["obj_id"] for g in entries] == [1, 1, 1, 1]
        visible = np.stack([load_mask(mask_visib_path(shard, int(im), k)) > 0 for k in range(4)])
        # Mutual occlusion: a pixel shows one instance, or several only where their surfaces lie within BOP's
        # visibility tolerance of each other (instances resting against each other).
        depths = np.stack([silhouette_depth(written, cams[im], g) for g in entries])
        for y, x in zip(*np.nonzero(visible.sum(axis=0) > 1)):
            d = depths[visible[:, y, x], y, x]
            assert d.max() - d.min() <= 15.0, (im, y, x, d)
    assert check_geometry(out).failures(MIN_PIXELS) == []
    labels = json.loads((shard / "synthgen_labels.json").read_text())
    assert all(len(entry["materials"]) == 4 for entry in labels.values())


def silhouette_depth(model, cam: dict, gt: dict):
    """The model's own z-buffer (mm, 0 off it) at its GT pose, at the test's 160x120."""
    import numpy as np

    from synthgen.raster import rasterize

    return rasterize(model.vertices, model.faces, np.asarray(cam["cam_K"]).reshape(3, 3),
                     np.asarray(gt["cam_R_m2c"]).reshape(3, 3), np.asarray(gt["cam_t_m2c"]), 160, 120).depth


@pytest.mark.parametrize("recipe, extra", [
    ("clutter", []),
    ("junkshop", ["views.r_min=350", "views.r_max=600", "occluders.count_min=1", "occluders.count_max=1",
                  "occluders.visib_min=0.3"]),
])
def test_views_per_scene_render_one_arrangement_per_bop_scene(tmp_path, recipe, extra):
    import json

    import numpy as np

    out = tmp_path / recipe
    result = run_cli("render", f"recipe={recipe}", f"out={out}", *SMALL_3D, *extra, "num_images=6",
                     "scene.views_per_scene=3", "frames_per_shard=3", "workers=2")
    assert result.returncode == 0, result.stderr
    assert validate_dataset(out) == []
    assert check_geometry(out).failures(MIN_PIXELS) == []
    for shard in ("000000", "000001"):
        folder = out / "train_pbr" / shard
        gts = json.loads((folder / "scene_gt.json").read_text())
        cams = json.loads((folder / "scene_camera.json").read_text())
        labels = json.loads((folder / "synthgen_labels.json").read_text())
        world = []
        for im in ("0", "1", "2"):
            R_w2c = np.asarray(cams[im]["cam_R_w2c"]).reshape(3, 3)
            t_w2c = np.asarray(cams[im]["cam_t_w2c"])
            poses = [np.concatenate([(R_w2c.T @ np.asarray(g["cam_R_m2c"]).reshape(3, 3)).ravel(),
                                     R_w2c.T @ (np.asarray(g["cam_t_m2c"]) - t_w2c)]) for g in gts[im]]
            world.append(np.stack(poses))
        assert world[0].shape == world[1].shape == world[2].shape  # the same instances in every view
        np.testing.assert_allclose(world[1], world[0], atol=1e-3)  # the same arrangement (mm, rotation)
        np.testing.assert_allclose(world[2], world[0], atol=1e-3)
        assert cams["0"]["cam_t_w2c"] != cams["1"]["cam_t_w2c"]
        assert labels["0"]["props"] == labels["1"]["props"] == labels["2"]["props"]


@pytest.mark.parametrize("seed, num_images, frames_per_shard", [(9, 12, 4), (1, 4, 2)])
def test_junkshop_frames_do_not_depend_on_the_worker_count_or_a_kill(tmp_path, seed, num_images, frames_per_shard):
    """A user's report, verbatim for seed 9: 12 junk shop images in shards of 4. With one worker, frames follow
    frames of the other layouts; with two, other frames do, and a kill -9 + resume restarts mid-layout. Both must
    give the bytes of one worker; two independent runs agreeing also covers the same command run twice."""
    args = ["recipe=junkshop", f"num_images={num_images}", f"frames_per_shard={frames_per_shard}",
            "camera.width=160", "camera.height=120", "camera.fx=143", "camera.fy=143", "camera.cx=79.5",
            "camera.cy=59.5", "render.samples=4", f"seed={seed}", "progress=false"]
    _one_worker_equals_two_killed_and_resumed(tmp_path, args)
