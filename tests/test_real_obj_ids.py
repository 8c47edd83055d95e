"""A real dataset's models folder keeps its obj_ids through a render (scene_gt, models/, models_info), the
render writes models_eval/ beside models/ for BOP evaluation, and a rendered test split gets BOP targets that
the BOP19 scorer reads (renders 2 tiny images with Blender)."""

import dataclasses
import json

import numpy as np
import pytest

from synthgen.builtin_objects import builtin_models
from synthgen.cli import validate
from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import load_targets, read_split
from synthgen.models import load_models, write_bop_models
from synthgen.pose.bop19 import evaluate_bop19

from .conftest import run_cli, tiny_overrides

pytestmark = pytest.mark.bpy

REAL_IDS = {1: 5, 2: 8}  # builtin obj_id -> the id it has in the "real" dataset (as LINEMOD's can and driller)


@pytest.fixture(scope="module")
def real_render(tmp_path_factory):
    """A BOP models folder holding obj_000005.ply and obj_000008.ply (plus obj_000009.ply, not asked for),
    and a 2-image test split rendered with ``objects.obj_ids=[5,8]`` from it."""
    root = tmp_path_factory.mktemp("real")
    by_id = {m.obj_id: m for m in builtin_models()}
    real = [dataclasses.replace(by_id[b], obj_id=r, info={}) for b, r in REAL_IDS.items()]
    real.append(dataclasses.replace(by_id[3], obj_id=9, info={}))
    source = write_bop_models(real, root / "lm" / "models")
    out = root / "out"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(
        out, "num_images=2", "frames_per_shard=2", "workers=1", "render.samples=4", "labels.enabled=false",
        "output.split=test", "objects.selection=cycle", f"objects.source={source}", "objects.obj_ids=[5,8]"))
    assert result.returncode == 0, result.stderr
    return source, out


def test_scene_gt_models_and_models_info_keep_the_real_obj_ids(real_render):
    source, out = real_render
    gts = json.loads(bop_io.scene_gt_path(bop_io.shard_dir(out, "test", 0)).read_text())
    assert sorted({g["obj_id"] for gt in gts.values() for g in gt}) == [5, 8]  # cycle: one target each
    assert sorted(p.name for p in bop_io.models_dir(out).glob("*.ply")) == ["obj_000005.ply", "obj_000008.ply"]
    assert sorted(json.loads(bop_io.models_info_path(out).read_text())) == ["5", "8"]
    rendered = {m.obj_id: m for m in load_models(bop_io.models_dir(out))}
    for m in load_models(source, obj_ids=[5, 8]):  # the same mesh under the same id, not renumbered
        assert np.allclose(rendered[m.obj_id].vertices, m.vertices)
        assert rendered[m.obj_id].info["diameter"] == pytest.approx(m.info["diameter"])


def test_models_eval_holds_the_same_models_as_models(real_render):
    _, out = real_render
    models, models_eval = bop_io.models_dir(out), bop_io.models_eval_dir(out)
    assert models_eval == out / "models_eval"
    names = sorted(p.name for p in models.iterdir())
    assert sorted(p.name for p in models_eval.iterdir()) == names
    for name in names:
        assert (models_eval / name).read_bytes() == (models / name).read_bytes(), name


def test_masks_match_the_models_posed_by_scene_gt(real_render, capsys):
    """validate --geometry poses each obj_id's models/ mesh by scene_gt: a renumbered or swapped mesh fails."""
    _, out = real_render
    assert validate.main([str(out), "--geometry"]) == 0, capsys.readouterr().out


def test_export_targets_of_the_test_split_feed_the_bop19_score(real_render):
    """Default split (the one the dataset declares), real obj_ids in the targets, and GT poses as estimates score 1."""
    _, out = real_render
    result = run_cli("export-targets", str(out))
    assert result.returncode == 0, result.stderr
    targets = load_targets(out)
    assert {k[2] for k in targets} == {5, 8}
    frames = read_split(out, "test")
    gt_as_estimates = [{"scene_id": f.scene_id, "im_id": f.im_id, "obj_id": g.obj_id, "score": 1.0,
                        "R_est": g.R, "t_est": g.t} for f in frames for g in f.instances()]
    scores = evaluate_bop19(out, "test", gt_as_estimates, targets=bop_io.targets_path(out))
    assert scores["n_targets"] == sum(targets.values()) >= 2
    assert scores["ar"] == pytest.approx(1.0)
