"""``synthgen export-targets``: BOP test targets of a split, written as bop_toolkit writes them and read back by
the project's BOP reader (no Blender, except the round trip on a rendered dataset)."""

import json

import pytest

from synthgen import cli
from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import BopFileError, BopFileMissing, load_targets
from synthgen.dataset.shards import META_FILE
from .conftest import run_cli

EYE = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]

# im_id -> [(obj_id, visib_fract)]: image 0 has two instances of object 5 (one hidden below 10 %) and one of 8,
# image 1 two visible instances of 5, image 2 only instances below 10 %, image 3 none.
SCENE = {0: [(5, 0.5), (8, 0.2), (5, 0.05)], 1: [(5, 0.1), (5, 0.95)], 2: [(8, 0.09), (5, 0.0)], 3: []}


def write_split(root, split="test", scene_id=2, scene=SCENE):
    """A scenewise split with one scene: scene_camera, scene_gt and scene_gt_info as listed in ``scene``."""
    sd = bop_io.shard_dir(root, split, scene_id)
    bop_io.save_json(bop_io.scene_camera_path(sd), {i: {"cam_K": [100.0, 0, 3, 0, 100.0, 2, 0, 0, 1],
                                                      "depth_scale": 0.1} for i in scene})
    bop_io.save_json(bop_io.scene_gt_path(sd), {i: [{"cam_R_m2c": EYE, "cam_t_m2c": [0, 0, 500.0], "obj_id": o}
                                                   for o, _ in gts] for i, gts in scene.items()})
    bop_io.save_json(bop_io.scene_gt_info_path(sd), {i: [{"visib_fract": v} for _, v in gts]
                                                     for i, gts in scene.items()})
    return sd


def run(capsys, *argv):
    code = cli.main(["export-targets", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_targets_count_the_visible_instances_per_image_and_object_and_read_back(tmp_path, capsys):
    write_split(tmp_path)
    code, out, _ = run(capsys, str(tmp_path), "--split", "test")
    assert code == 0, out
    path = tmp_path / "test_targets_bop19.json"
    assert path == bop_io.targets_path(tmp_path)
    expected = [{"im_id": 0, "inst_count": 1, "obj_id": 5, "scene_id": 2},
                {"im_id": 0, "inst_count": 1, "obj_id": 8, "scene_id": 2},
                {"im_id": 1, "inst_count": 2, "obj_id": 5, "scene_id": 2}]
    assert json.loads(path.read_text()) == expected
    # bop_toolkit's inout.save_json layout: one target per line, keys sorted
    assert path.read_text().splitlines()[1] == '  {"im_id": 0, "inst_count": 1, "obj_id": 5, "scene_id": 2},'
    assert load_targets(path) == {(2, 0, 5): 1, (2, 0, 8): 1, (2, 1, 5): 2}
    assert load_targets(tmp_path) == load_targets(path)  # a dataset folder means its targets file
    assert "images: 4, targets: 3, instances: 4" in out and "left out: 3" in out


def test_min_visib_fract_zero_keeps_every_instance(tmp_path, capsys):
    write_split(tmp_path)
    out_file = tmp_path / "all.json"
    assert run(capsys, str(tmp_path), "--split", "test", "--min-visib-fract", "0", "--out", str(out_file))[0] == 0
    assert load_targets(out_file) == {(2, 0, 5): 2, (2, 0, 8): 1, (2, 1, 5): 2, (2, 2, 5): 1, (2, 2, 8): 1}
    assert not bop_io.targets_path(tmp_path).exists()


def test_default_split_is_the_one_the_dataset_declares(tmp_path, capsys):
    write_split(tmp_path, split="val", scene_id=0, scene={4: [(3, 1.0)]})
    (tmp_path / META_FILE).write_text(json.dumps({"split": "val", "splits": ["val"]}))
    assert run(capsys, str(tmp_path))[0] == 0
    assert load_targets(tmp_path) == {(0, 4, 3): 1}


@pytest.mark.parametrize("args, needle", [
    (["{root}/nowhere"], "no 'train_pbr' split folder"),
    (["{root}", "--split", "val"], "no 'val' split folder"),
    (["{root}", "--split", "test", "--min-visib-fract", "1.5"], "min_visib_fract must lie in [0, 1], got 1.5"),
    (["{root}", "--split", "test", "--min-visib-fract", "lots"], "argument --min-visib-fract: invalid float value"),
    (["{root}", "--split", "test", "--frobnicate"], "unrecognized arguments: --frobnicate"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, args, needle):
    write_split(tmp_path)
    code, out, err = run(capsys, *[a.format(root=tmp_path) for a in args])
    assert (code, out) == (2, "")
    assert err.startswith("synthgen: error: export-targets: ") and needle in err and err.count("\n") == 1
    assert not bop_io.targets_path(tmp_path).exists()


def test_split_without_gt_info_needs_min_visib_fract_zero(tmp_path, capsys):
    bop_io.scene_gt_info_path(write_split(tmp_path)).unlink()
    code, _, err = run(capsys, str(tmp_path), "--split", "test")
    assert code == 2 and "scene_gt_info.json: missing" in err
    assert run(capsys, str(tmp_path), "--split", "test", "--min-visib-fract", "0")[0] == 0


def test_help_says_what_the_default_fraction_is_and_why(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0 and out.startswith("usage: synthgen export-targets")
    flat = " ".join(out.split())
    assert "default 0.1: what BOP's own test_targets_bop19.json files use" in flat


def test_listed_in_synthgen_help(capsys):
    assert cli.main(["--help"]) == 0
    assert "export-targets DIR" in capsys.readouterr().out


def test_load_targets_refuses_what_is_not_a_targets_list(tmp_path):
    with pytest.raises(BopFileMissing):
        load_targets(tmp_path)
    bad = tmp_path / "t.json"
    bad.write_text('{"im_id": 1}')
    with pytest.raises(BopFileError, match="expected a JSON list of targets, got dict"):
        load_targets(bad)
    bad.write_text('[{"im_id": 1, "obj_id": 2}]')
    with pytest.raises(BopFileError, match="entry 0 is not an object with integer scene_id"):
        load_targets(bad)


@pytest.mark.bpy
def test_round_trip_on_a_rendered_dataset(tiny_dataset, tmp_path):
    """The file of a real render holds, per image and object, the instances its scene_gt_info shows >= 10 %."""
    out_file = tmp_path / "targets.json"
    result = run_cli("export-targets", str(tiny_dataset), "--out", str(out_file))
    assert result.returncode == 0, result.stderr
    expected = {}
    for sd in sorted((tiny_dataset / "train_pbr").iterdir()):
        gts = json.loads(bop_io.scene_gt_path(sd).read_text())
        infos = json.loads(bop_io.scene_gt_info_path(sd).read_text())
        for im, gt in gts.items():
            for g, info in zip(gt, infos[im]):
                if info["visib_fract"] >= 0.1:
                    key = (int(sd.name), int(im), g["obj_id"])
                    expected[key] = expected.get(key, 0) + 1
    assert expected and load_targets(out_file) == expected
