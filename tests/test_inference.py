"""Tests of trainers.inference (detector-free inference shared by ch. 4 and ch. 5) and of `eval` on a BOP split
stripped of every synthgen file: letterbox geometry, mask components, pose recovery from perfect fields found in
the full image without the GT box, and (bpy) the CLI writing a BOP results CSV for both trainers."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch

from synthgen.dataset import bop_io
from synthgen.pose.metrics import BOP_RESULTS_HEADER, box_iou, evaluate_poses, re as rot_error, read_bop_results_csv
from synthgen.pose.voting import keypoint_vector_field
from synthgen.trainers.aspect_inference import infer_instance
from synthgen.trainers.data import BopShards, project, warp_image
from synthgen.trainers.inference import (DetectConfig, bop_images, bop_results_name, infer_images, letterbox_affine,
                                          detection_numbers, load_detector, mask_regions, match_estimates, metric_models, object_models)


# ==================================================================================== pure geometry


def test_letterbox_maps_the_image_span_onto_the_centred_box():
    A = letterbox_affine((480, 640), 128)  # scale 0.2: 128 x 96 px, bars of 16 px above and below
    corners = A @ np.array([[-0.5, -0.5, 1.0], [639.5, 479.5, 1.0], [319.5, 239.5, 1.0]]).T
    np.testing.assert_allclose(corners[:2].T, [[-0.5, 15.5], [127.5, 111.5], [63.5, 63.5]], atol=1e-9)
    B = letterbox_affine((120, 160), 160)  # same width: x untouched, y shifted by the bar
    np.testing.assert_allclose(B, [[1, 0, 0], [0, 1, 20], [0, 0, 1]], atol=1e-12)


def test_mask_regions_keeps_the_largest_components_with_pixel_extents():
    prob = np.zeros((40, 50), np.float32)
    prob[5:15, 10:30] = 0.9   # 200 px
    prob[25:30, 40:45] = 0.7  # 25 px
    prob[35, 2] = 0.8         # 1 px: below min_pixels
    regs = mask_regions(prob, 0.5, max_regions=3, min_pixels=4)
    assert [r["pixels"] for r in regs] == [200, 25]
    assert regs[0]["box"] == [9.5, 4.5, 29.5, 14.5] and regs[0]["score"] == pytest.approx(0.9)
    assert len(mask_regions(prob, 0.5, max_regions=1)) == 1 and mask_regions(prob * 0, 0.5) == []


def test_mask_regions_joins_the_fragments_of_a_broken_mask_to_its_box():
    prob = np.zeros((60, 80), np.float32)
    prob[10:20, 10:40] = 0.9  # the largest piece: 30 px wide
    prob[10:20, 48:56] = 0.8  # a fragment 8 px to its right: within 0.5 x 30
    prob[50:55, 75:78] = 0.9  # far away: not joined
    alone = mask_regions(prob, 0.5, max_regions=1, merge_gap=0.0)[0]
    assert alone["box"] == [9.5, 9.5, 39.5, 19.5] and alone["pixels"] == 300
    joined = mask_regions(prob, 0.5, max_regions=1, merge_gap=0.5)[0]
    assert joined["box"] == [9.5, 9.5, 55.5, 19.5] and joined["pixels"] == 380
    assert joined["score"] == pytest.approx((300 * 0.9 + 80 * 0.8) / 380)
    prob[10:20, 68:70] = 0.9  # 28 px beyond the first piece, 12 beyond the fragment: joins once the box has grown
    assert mask_regions(prob, 0.5, max_regions=1, merge_gap=0.3)[0]["box"] == [9.5, 9.5, 69.5, 19.5]
    two = mask_regions(prob, 0.5, max_regions=2, merge_gap=0.5)  # the fragment is a seed of its own then
    assert [r["box"] for r in two] == [[9.5, 9.5, 39.5, 19.5], [47.5, 9.5, 55.5, 19.5]]


def test_the_detector_joins_fragments_by_default_and_refuses_a_negative_gap():
    assert DetectConfig().merge_gap == 0.5
    from synthgen.trainers import cli, direct_pose

    with pytest.raises(SystemExit):
        cli.load_config(direct_pose, ["data=x", "detect.merge_gap=-1"])


# ============================================================================ rendered BOP fixtures


def _strip(src, dst):
    """A copy of a synthgen render as a plain BOP test split: no sidecar, labels/, recipe or dataset json;
    train_pbr renamed to test; a BOP19 targets file listing every annotation."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("synthgen_*", "labels"))
    (dst / "train_pbr").rename(dst / "test")
    targets = []
    for scene in sorted((dst / "test").iterdir()):
        for im, anns in sorted(bop_io.load_json(scene / "scene_gt.json", keys_to_int=True).items()):
            for obj in sorted({a["obj_id"] for a in anns}):
                targets.append({"im_id": im, "inst_count": sum(a["obj_id"] == obj for a in anns), "obj_id": obj,
                                "scene_id": int(scene.name)})
    (dst / "test_targets_bop19.json").write_text(json.dumps(targets))
    return dst


@pytest.fixture(scope="module")
def stripped_bop(tiny_dataset, tmp_path_factory):
    dst = _strip(tiny_dataset, tmp_path_factory.mktemp("bop") / "lm")
    leftovers = [p for p in dst.rglob("*") if p.name.startswith("synthgen") or p.name == "labels"]
    assert leftovers == [] and not (dst / "train_pbr").exists()
    return dst


@pytest.mark.bpy
def test_detector_free_inference_recovers_the_pose_of_perfect_fields(tiny_dataset, stripped_bop):
    """GT-derived fields (what a perfect network would output) on the letterboxed full image and on the
    crop the inference path chooses: the object is found in the full image and R, t come back exactly."""
    images = bop_images(stripped_bop, "test", targets=stripped_bop / "test_targets_bop19.json")
    gt_ds = BopShards(tiny_dataset, keypoint_set=None)  # for the test's fake network only (masks, GT boxes)
    by_image = {(r["scene_id"], r["im_id"]): r for r in gt_ds.records}
    assert len(images) == len(by_image) == 6
    rng = np.random.default_rng(0)
    kp3d = {o: gt_ds.model_points(o, 400)[rng.choice(400, 9, replace=False)] for o in gt_ds.models_info}
    tables = {"aspect": False, "obj_ids": sorted(kp3d), "keypoints": {o: p.tolist() for o, p in kp3d.items()}}
    state = {}

    def segment(x, obj_id):  # the GT visible mask as the segmentation head would see the letterboxed image
        rec = by_image[state["key"]]
        side = x.shape[-1]
        A = letterbox_affine(state["hw"], side)
        return warp_image(bop_io.load_mask(rec["mask_visib"]).astype(np.uint8), A, (side, side), nearest=True) * 1.0

    def estimate(crop, obj_id, seed):  # the GT field in the chosen crop, then the real ch. 4 voting + PnP
        rec = by_image[state["key"]]
        S = crop["image"].shape[-1]
        mask = warp_image(bop_io.load_mask(rec["mask_visib"]).astype(np.uint8), crop["A"], (S, S), nearest=True) > 0
        uv = project(kp3d[obj_id], crop["K"], rec["R"], rec["t"])
        est = infer_instance(mask.astype(np.float32), keypoint_vector_field(uv, mask), crop["K"], tables, obj_id)
        return {"R": est["R"], "t": est["t"], "score": est["score"]}

    estimates, found = [], []
    for im in images:
        state["key"], state["hw"] = (im["scene_id"], im["im_id"]), bop_io.load_rgb(im["rgb"]).shape[:2]
        res = infer_images([im], segment, estimate, 64, 1.3, DetectConfig(size=96))
        estimates += res["estimates"]
        found.append((by_image[state["key"]]["bbox_obj"], [e["bbox"] for e in res["estimates"]]))
    assert len(estimates) == 6
    for gt_box, boxes in found:  # the box comes from the mask found in the full image, not from the GT box
        (x, y, w, h), (bx, by, bw, bh) = gt_box, boxes[0]
        assert abs((bx + bw / 2) - (x + w / 2)) < 2.5 and abs((by + bh / 2) - (y + h / 2)) < 2.5
        assert abs(max(bw, bh) - max(w, h)) < 0.3 * max(w, h)
    recs = match_estimates(images, estimates)
    assert len(recs) == 6 and all(r["matched"] for r in recs)
    boxes = detection_numbers(recs)  # the found boxes against gt_info's visible boxes
    assert boxes["box_n"] == 6 and boxes["box_iou_median"] > 0.7 and boxes["box_iou_0.7"] >= 5 / 6
    for r in recs:
        assert rot_error(r["R_est"], r["R_gt"]) < 0.5 and np.linalg.norm(r["t_est"] - r["t_gt"]) < 3.0
    models = metric_models(object_models(gt_ds, sorted(kp3d), 300))
    assert evaluate_poses(recs, models)["overall"]["add_s_0.05"] == 1.0


def _check_bop_csv(path, images):
    """A results CSV bop_toolkit reads: exact header, 9 + 3 numbers, one time per image, only targets' objects."""
    text = path.read_text().splitlines()
    assert text[0] == BOP_RESULTS_HEADER == "scene_id,im_id,obj_id,score,R,t,time"
    rows = list(csv.reader(text[1:]))
    assert rows and all(len(r) == 7 for r in rows)
    for scene, im, obj, score, R, t, tm in rows:
        assert len(R.split()) == 9 and len(t.split()) == 3 and np.isfinite(float(score))
        assert all(np.isfinite(float(v)) for v in R.split() + t.split()) and float(tm) > 0
    parsed = read_bop_results_csv(path)
    targets = {(im["scene_id"], im["im_id"]): im["targets"] for im in images}
    times = {}
    for r in parsed:
        assert r["obj_id"] in targets[(r["scene_id"], r["im_id"])]
        np.testing.assert_allclose(r["R_est"] @ r["R_est"].T, np.eye(3), atol=1e-6)
        times.setdefault((r["scene_id"], r["im_id"]), set()).add(r["time"])
    assert all(len(v) == 1 for v in times.values())
    return parsed


AK_SMALL = ["image_size=64", "backbone.width_mult=0.35", "decoder.channels=[32,16,16,16]", "decoder.aspect_hidden=32",
            "workers=0", "progress=false", "voting.n_hypotheses=64"]


@pytest.fixture(scope="module")
def ak_checkpoint(tiny_dataset, tmp_path_factory):
    from synthgen.trainers.aspect_keypoints import main

    run = tmp_path_factory.mktemp("ak") / "run"
    assert main([f"data={tiny_dataset}", f"out={run}", "epochs=1", "batch_size=2", *AK_SMALL]) == 0
    return run / "checkpoints" / "last.pt"


@pytest.mark.bpy
def test_aspect_keypoints_eval_on_a_stripped_bop_split(ak_checkpoint, stripped_bop, tmp_path, capsys):
    from synthgen.trainers.aspect_keypoints import main

    state = torch.load(ak_checkpoint, map_location="cpu", weights_only=True)
    assert state["method"] == "aspect_keypoints"
    assert set(state["setup"]["objects"]) == set(state["setup"]["tables"]["obj_ids"])
    out = tmp_path / "ev"
    targets = stripped_bop / "test_targets_bop19.json"
    assert main(["eval", f"data={stripped_bop}", f"checkpoint={ak_checkpoint}", f"out={out}", "eval.split=test",
                 f"eval.targets={targets}", "workers=0", "progress=false"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("aspect_keypoints (detected crops): 6 instances")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["crops"] == "detected" and summary["split"] == "test" and summary["n"] == 6
    csv_path = out / bop_results_name("aspectkeypoints", stripped_bop, "test", "detected")
    assert csv_path.name == "aspectkeypoints-detected_lm-test.csv" and summary["results_csv"] == str(csv_path)
    parsed = _check_bop_csv(csv_path, bop_images(stripped_bop, "test", targets=targets))
    assert len(parsed) == summary["n_estimates"]
    with open(out / "eval_instances.csv", newline="") as fh:
        assert {r["crops"] for r in csv.DictReader(fh)} == {"detected"}
    # The oracle runs too (GT boxes from scene_gt_info), and says so everywhere.
    assert main(["eval", f"data={stripped_bop}", f"checkpoint={ak_checkpoint}", f"out={out}", "eval.split=test",
                 "eval.crops=gt_oracle", "workers=0", "progress=false"]) == 0
    assert "(GT-oracle crops)" in capsys.readouterr().out
    assert json.loads((out / "summary.json").read_text())["crops"] == "gt_oracle"
    assert (out / "aspectkeypoints-gt-oracle_lm-test.csv").is_file()


@pytest.mark.bpy
def test_curriculum_eval_on_a_stripped_bop_split_with_a_ch4_detector(ak_checkpoint, tiny_dataset, stripped_bop,
                                                                      tmp_path, capsys):
    from synthgen.trainers.curriculum import main

    run = tmp_path / "cur"
    assert main([f"data={tiny_dataset}", f"out={run}", "image_size=64", "model.width_mult=0.35", "workers=0",
                 "threads=1", "progress=false", "chapters.ch1.batch_size=4", "chapters.ch1.epochs=1",
                 "chapters.ch2.epochs=0", "chapters.ch3.epochs=0", "val_max_items=2",
                 f"detector={ak_checkpoint}"]) == 0
    assert "curriculum (detected crops): 2 instances" in capsys.readouterr().out
    ckpt = run / "checkpoints" / "last.pt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert state["keypoints"][state["setup"]["obj_ids"][0]].shape == (19, 3)
    out = tmp_path / "ev"
    targets = stripped_bop / "test_targets_bop19.json"
    assert main(["eval", f"data={stripped_bop}", f"checkpoint={ckpt}", f"out={out}", "eval.split=test",
                 f"eval.targets={targets}", f"detector={ak_checkpoint}", "workers=0", "progress=false"]) == 0
    assert "curriculum (detected crops): 6 instances" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["crops"] == "detected" and summary["n"] == 6
    _check_bop_csv(out / "curriculum-detected_lm-test.csv", bop_images(stripped_bop, "test", targets=targets))

    # A direct_pose network trained with a segmentation head is a detector too (a small network's segmentation).
    from synthgen.trainers.direct_pose import main as direct_pose_main

    dp_run = tmp_path / "dp"
    assert direct_pose_main([f"data={tiny_dataset}", f"out={dp_run}", "epochs=1", "batch_size=4", "image_size=64",
                             "workers=0", "progress=false", "threads=1", "crop=bbox", "iou=false",
                             "model.stem=[8,16,24]", "model.blocks=1", "model.layers=1", "model.growth=8",
                             "model.fc=32", "final_eval=false"]) == 0
    dp_ckpt = dp_run / "checkpoints" / "last.pt"
    segment, size = load_detector(dp_ckpt, "cpu")
    assert size == 64 and segment(torch.zeros(1, 3, 80, 80), state["setup"]["obj_ids"][0]).shape == (80, 80)
    capsys.readouterr()
    out_dp = tmp_path / "ev_dp"
    assert main(["eval", f"data={stripped_bop}", f"checkpoint={ckpt}", f"out={out_dp}", "eval.split=test",
                 f"eval.targets={targets}", f"detector={dp_ckpt}", "detect.size=128", "workers=0",
                 "progress=false"]) == 0
    assert "curriculum (detected crops): 6 instances" in capsys.readouterr().out
    assert json.loads((out_dp / "summary.json").read_text())["crops"] == "detected"


def test_load_detector_names_what_a_checkpoint_lacks(tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"model": {}, "model_meta": {"obj_ids": [1]}}, other)  # e.g. a curriculum checkpoint: no seg head
    with pytest.raises(ValueError, match="is a curriculum checkpoint, which has no segmentation head"):
        load_detector(other, "cpu")
    no_head = tmp_path / "no_head.pt"
    torch.save({"model": {}, "setup": {"seg_head": False, "obj_ids": [1], "image_size": 64}}, no_head)
    with pytest.raises(ValueError, match="no segmentation head"):
        load_detector(no_head, "cpu")
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="is not a trainer checkpoint"):
        load_detector(text, "cpu")


def test_box_iou_and_detection_numbers_count_a_miss_as_zero():
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [20, 20, 5, 5]) == 0.0 and box_iou([0, 0, 0, 0], [0, 0, 0, 0]) == 0.0
    images = [{"scene_id": 0, "im_id": 0, "K": np.eye(3), "targets": {1: 1, 2: 1},
               "gt": [{"gt_id": 0, "obj_id": 1, "visib_fract": 1.0, "R": np.eye(3), "t": np.zeros(3), "aspect": -1,
                       "bbox_visib": [10, 10, 19, 19]},  # pixel centres 10..29: edges 9.5..29.5
                      {"gt_id": 1, "obj_id": 2, "visib_fract": 1.0, "R": np.eye(3), "t": np.zeros(3), "aspect": -1,
                       "bbox_visib": [50, 50, 10, 10]}]}]
    found = [{"scene_id": 0, "im_id": 0, "obj_id": 1, "R_est": np.eye(3), "t_est": np.zeros(3), "score": 1.0,
              "bbox": [9.5, 9.5, 20, 20]}]  # object 1's 20 px exactly; object 2 is missed
    numbers = detection_numbers(match_estimates(images, found))
    assert numbers == {"box_n": 2, "box_iou_median": 0.5, "box_iou_0.5": 0.5, "box_iou_0.7": 0.5}
    assert detection_numbers([{"R_est": None}]) == {}


def test_detect_side_native_and_the_direct_pose_default():
    from synthgen.trainers.direct_pose import _seg_context, default_detect_size
    from synthgen.trainers.inference import NATIVE_SIZE, detect_side

    assert detect_side(NATIVE_SIZE, 96, (480, 640)) == 640 and detect_side(0, 96, (480, 640)) == 96
    assert detect_side(512, 96, (480, 640)) == 512
    # A head also trained on whole images detects at twice their letterbox side; one trained on crops at the crop size.
    assert default_detect_size(256, 96) == 512 and default_detect_size(0, 96) == 96
    # The trained seg_context of a checkpoint: its setup's, else (older checkpoints) its config's.
    assert _seg_context({"setup": {"seg_context": 256}}) == 256
    assert _seg_context({"setup": {"seg_head": True, "crop": "bbox"}, "config": {"loss": {"seg_context": 128}}}) == 128
    assert _seg_context({"setup": {"seg_head": False}, "config": {"loss": {"seg_context": 128}}}) == 0  # no head
    assert _seg_context({"setup": {}}) == 0
