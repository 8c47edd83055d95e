"""Tests of trainers.aspect_keypoints (thesis ch. 4): loss terms, network heads, the inference path from a
perfect field, confidence-based keypoint dropping, the aspect=false ablation, and (bpy) training / eval runs."""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest
import torch

from synthgen.geometry import project_points
from synthgen.pose.metrics import add
from synthgen.pose.voting import keypoint_vector_field
from synthgen.trainers.aspect_keypoints import (
    AspectKeypointNet,
    LossConfig,
    PnPConfig,
    VotingConfig,
    aspect_classification_loss,
    aspect_confidence_loss,
    aspect_keypoint_losses,
    errors_by_aspect,
    main,
    onehot_confidence_target,
    segmentation_loss,
    symmetric_vector_field_loss,
    train_step,
    vector_field_loss,
    vector_field_target,
    view_confidence_target,
)
from synthgen.trainers.aspect_inference import estimate_pose, infer_instance, predict
from synthgen.trainers.geometry import coarse_pose
from tests.test_voting import angular_noise_field


def _rotation(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ========================================================================================= loss terms


def test_vector_field_loss_smooth_l1_over_object_pixels_only():
    # 1 image, K = 1 keypoint (2 channels), 1 x 3 pixels; the middle pixel is background.
    pred = torch.tensor([[[[0.5, 9.0, -1.0]], [[2.0, 9.0, 0.0]]]])
    target = torch.tensor([[[[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]]])
    mask = torch.tensor([[[1.0, 0.0, 1.0]]])
    # smooth-L1 (beta 1): 0.5 d^2 for |d| < 1, |d| - 0.5 otherwise.
    # pixel 0: x d=0.5 -> 0.125, y d=2 -> 1.5; pixel 2: x d=-1 -> 0.5, y d=-1 -> 0.5. Pixel 1 is ignored.
    expected = (0.125 + 1.5 + 0.5 + 0.5) / (2 * 2)  # / (object pixels x channels)
    assert float(vector_field_loss(pred, target, mask)) == pytest.approx(expected)
    # beta 2: 0.5 d^2 / 2 for |d| < 2, |d| - 1 otherwise.
    expected_b2 = (0.0625 + 1.0 + 0.25 + 0.25) / 4
    assert float(vector_field_loss(pred, target, mask, beta=2.0)) == pytest.approx(expected_b2)
    # An empty mask gives 0, not NaN.
    assert float(vector_field_loss(pred, target, torch.zeros_like(mask))) == 0.0


def test_vector_field_target_matches_numpy_field():
    rng = np.random.default_rng(0)
    mask = rng.random((2, 9, 11)) > 0.4
    kp = rng.uniform(-3, 14, size=(2, 4, 2)).astype(np.float32)
    kp[0, 0] = (3.0, 4.0)  # exactly on a pixel centre: zero vector there
    mask[0, 4, 3] = True
    got = vector_field_target(torch.from_numpy(kp), torch.from_numpy(mask.astype(np.float32))).numpy()
    assert got.shape == (2, 8, 9, 11)
    for b in range(2):
        ref = keypoint_vector_field(kp[b], mask[b])  # (H, W, K, 2)
        np.testing.assert_allclose(got[b], ref.reshape(9, 11, 8).transpose(2, 0, 1), atol=1e-6)
    assert np.all(got[0, 0:2, 4, 3] == 0)


def test_vector_loss_takes_the_closest_symmetric_keypoints():
    # An eggbox-like object (180 deg about z): the network predicts the field of the keypoints moved
    # by the symmetry, which the image cannot tell from the GT ones.
    kp3d, R, t, uv, mask, _ = _scene(4)
    flip = np.diag([-1.0, -1.0, 1.0])
    uv_sym, _ = project_points(kp3d @ flip.T, K_CROP, R, t)
    m = torch.from_numpy(mask.astype(np.float32))[None]
    pred = vector_field_target(torch.tensor(uv_sym)[None].float(), m)
    batch = {"keypoints_3d": torch.tensor(kp3d)[None].float(), "keypoints_2d": torch.tensor(uv)[None].float(),
             "K": torch.tensor(K_CROP)[None].float(), "R": torch.tensor(R)[None].float(),
             "t": torch.tensor(t)[None].float(), "obj_index": torch.tensor([0])}
    syms = torch.eye(4).repeat(1, 2, 1, 1)
    syms[0, 1, :3, :3] = torch.tensor(flip)
    plain = vector_field_loss(pred, vector_field_target(batch["keypoints_2d"], m), m)
    aware = symmetric_vector_field_loss(pred, batch, m, syms)
    assert plain.item() > 0.05 and aware.item() < 1e-6
    # Only the identity: the plain loss; through the total loss with the option on / off.
    assert symmetric_vector_field_loss(pred, batch, m, syms[:, :1]).item() == pytest.approx(plain.item())
    full = {**batch, "mask": m}
    out = {"vec": pred, "seg": torch.zeros(1, 1, 64, 64)}
    assert aspect_keypoint_losses(out, full, LossConfig(), symmetries=syms)["vec"].item() < 1e-6
    off = aspect_keypoint_losses(out, full, LossConfig(symmetric=False), symmetries=syms)["vec"]
    assert off.item() == pytest.approx(plain.item())


def test_segmentation_losses_bce_and_ce():
    logits = torch.tensor([[[[0.0, math.log(3.0)]]]])  # (1, 1, 1, 2)
    mask = torch.tensor([[[1.0, 0.0]]])
    # BCE: -log sigmoid(0) = ln 2 and -log(1 - sigmoid(ln 3)) = -log(1/4) = ln 4; mean = 1.5 ln 2.
    assert float(segmentation_loss(logits, mask, "bce")) == pytest.approx(1.5 * math.log(2.0))
    two = torch.tensor([[[[0.0, 0.0]], [[0.0, math.log(3.0)]]]])  # (1, 2, 1, 2): background, object logits
    # pixel 0 (object): -log(1/2); pixel 1 (background): -log(1/4).
    assert float(segmentation_loss(two, mask, "ce")) == pytest.approx(0.5 * (math.log(2.0) + math.log(4.0)))
    with pytest.raises(ValueError):
        segmentation_loss(logits, mask, "dice")


def test_aspect_classification_and_confidence_losses():
    logits = torch.tensor([[0.0, math.log(3.0), -1e4], [5.0, 0.0, 0.0]])
    aspect = torch.tensor([1, -1])  # the second sample has no GT aspect and is ignored
    assert float(aspect_classification_loss(logits, aspect)) == pytest.approx(-math.log(0.75))
    assert float(aspect_classification_loss(logits, torch.tensor([-1, -1]))) == 0.0

    target = onehot_confidence_target(torch.tensor([1, 0, -1]), 3)
    assert target.tolist() == [[0, 1, 0], [1, 0, 0], [0, 0, 0]]
    conf = torch.zeros(3, 3)  # sigmoid 0.5 everywhere
    valid = torch.tensor([[True, True, False], [True, True, True], [True, True, True]])
    # sample 0: (0.5^2 + 0.5^2) (third class padded away); sample 1: 3 x 0.25; sample 2 skipped (no GT).
    assert float(aspect_confidence_loss(conf, target, valid, torch.tensor([1, 0, -1]))) == pytest.approx((0.5 + 0.75) / 2)
    conf2 = torch.tensor([[math.log(3.0), 0.0, 0.0]])  # sigmoid 0.75, 0.5, 0.5
    assert float(aspect_confidence_loss(conf2, torch.tensor([[1.0, 0.0, 0.5]]))) == pytest.approx(0.0625 + 0.25 + 0.0)


def test_view_confidence_target_grades_by_angle():
    R = torch.eye(3)[None]
    t = torch.tensor([[0.0, 0.0, -500.0]])  # camera at +500 z in the model frame
    dirs = torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, math.sin(math.radians(20)), math.cos(math.radians(20))]]])
    tgt = view_confidence_target(R, t, torch.tensor([1]), dirs, torch.zeros(1, 3), sigma_deg=20.0)
    # aspect 0: the view itself -> 1; aspect 1: GT -> 1; aspect 2: 20 deg away -> exp(-0.5).
    np.testing.assert_allclose(tgt.numpy(), [[1.0, 1.0, math.exp(-0.5)]], atol=1e-5)


def test_total_loss_combines_weighted_terms_and_ablation_has_no_aspect_terms():
    torch.manual_seed(0)
    B, K, H, W = 2, 3, 8, 8
    mask = torch.zeros(B, H, W)
    mask[:, 2:6, 2:6] = 1
    occ = torch.zeros(B, H, W)
    occ[:, 2:4, 2:4] = 1
    batch = {"mask": mask, "occluder_mask": occ, "keypoints_2d": torch.rand(B, K, 2) * 8,
             "aspect": torch.tensor([0, 2])}
    out = {"seg": torch.randn(B, 1, H, W), "vec": torch.randn(B, 2 * K, H, W),
           "aspect_logits": torch.randn(B, 4), "aspect_conf": torch.randn(B, 4),
           "aspect_valid": torch.ones(B, 4, dtype=torch.bool)}
    lc = LossConfig(vector_weight=2.0, seg_weight=0.5, cls_weight=3.0, conf_weight=0.25)
    parts = aspect_keypoint_losses(out, batch, lc)
    visible = mask * (1 - occ)  # occluded pixels are not object pixels
    vec = vector_field_loss(out["vec"], vector_field_target(batch["keypoints_2d"], visible), visible)
    assert float(parts["vec"]) == pytest.approx(float(vec))
    assert float(parts["seg"]) == pytest.approx(float(segmentation_loss(out["seg"], visible)))
    expected = 2.0 * parts["vec"] + 0.5 * parts["seg"] + 3.0 * parts["cls"] + 0.25 * parts["conf"]
    assert float(parts["total"]) == pytest.approx(float(expected))
    no_aspect = aspect_keypoint_losses({"seg": out["seg"], "vec": out["vec"]}, batch, lc)
    assert float(no_aspect["cls"]) == 0.0 and float(no_aspect["conf"]) == 0.0
    assert float(no_aspect["total"]) == pytest.approx(float(2.0 * no_aspect["vec"] + 0.5 * no_aspect["seg"]))


# ============================================================================================ network


def test_network_heads_shapes_and_aspect_masking():
    torch.manual_seed(0)
    net = AspectKeypointNet(13, [16, 12], width_mult=0.35, decoder_channels=(32, 16, 16, 16), aspect_hidden=32)
    net.eval()
    x = torch.randn(2, 3, 64, 56)
    out = net(x, torch.tensor([0, 1]))
    assert out["seg"].shape == (2, 1, 64, 56) and out["vec"].shape == (2, 26, 64, 56)
    assert out["aspect_logits"].shape == (2, 16) and out["aspect_conf"].shape == (2, 16)
    assert torch.all(out["aspect_logits"][1, 12:] <= -1e3) and not out["aspect_valid"][1, 12:].any()
    p = predict(net, x, torch.tensor([0, 1]))
    assert p["field"].shape == (2, 64, 56, 13, 2) and p["prob"].shape == (2, 64, 56)
    np.testing.assert_allclose(p["aspect_prob"].sum(1), 1.0, atol=1e-5)
    assert np.all(p["aspect_prob"][1, 12:] == 0) and np.all(p["aspect_conf"][1, 12:] == 0)
    # The backbone keeps stride 8 (dilated) and the decoder returns to full resolution.
    assert net.backbone.strides["out"] == 8
    # The ablation: 9 keypoints, no aspect head, a 2-class CE segmentation.
    abl = AspectKeypointNet(9, None, width_mult=0.35, decoder_channels=(32, 16, 16, 16), seg_classes=2).eval()
    o = abl(torch.randn(1, 3, 64, 64))
    assert set(o) == {"seg", "vec"} and o["seg"].shape == (1, 2, 64, 64) and o["vec"].shape == (1, 18, 64, 64)
    assert not any(k.startswith("aspect") for k in abl.state_dict())


# ===================================================================================== inference path


K_CROP = np.array([[90.0, 0.0, 31.5], [0.0, 90.0, 31.5], [0.0, 0.0, 1.0]])


def _scene(seed=0, n=13):
    """Random 3D keypoints (mm), a pose, and the object mask (disk around the projected points) in a 64x64 crop."""
    rng = np.random.default_rng(seed)
    kp3d = rng.uniform(-50, 50, size=(n, 3))
    kp3d[0] = 0.0  # the centre
    R, t = _rotation(seed), np.array([4.0, -3.0, 450.0])
    uv, _ = project_points(kp3d, K_CROP, R, t)
    mask = np.zeros((64, 64), np.uint8)
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1)
    mask = cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0
    pts = rng.uniform(-50, 50, size=(500, 3))
    return kp3d, R, t, uv, mask, pts


def _tables(sets, aspect=True):
    tab = {"aspect": aspect, "obj_ids": [1], "keypoints": {1: [s.tolist() for s in sets] if aspect else sets[0].tolist()}}
    if aspect:
        tab["n_aspects"] = [len(sets)]
        tab["aspect_R"] = {1: [np.eye(3).reshape(9).tolist()] * len(sets)}
    return tab


def test_perfect_prediction_recovers_exact_pose_through_aspect_selection():
    kp3d, R, t, uv, mask, pts = _scene(0)
    other = np.random.default_rng(9).uniform(-50, 50, size=(13, 3))  # aspect 0's points: not these
    field = keypoint_vector_field(uv, mask)
    prob = mask.astype(np.float32)
    tab = _tables([other, kp3d])
    onehot = np.array([0.0, 1.0])
    est = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=onehot, aspect_conf=onehot)
    assert est["aspect"] == 1 and not est["coarse"]
    np.testing.assert_allclose(est["keypoints_2d"], uv, atol=1e-3)
    assert np.all(est["confidence"] >= 0.95) and len(est["used"]) == 13
    assert add(est["R"], est["t"], R, t, pts) < 1.0
    assert est["score"] == pytest.approx(1.0)
    # The aspect selects the 3D keypoint subset: the wrong aspect cannot explain the same 2D points.
    wrong = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=np.array([1.0, 0.0]), diameter=100.0)
    assert wrong["aspect"] == 0 and (wrong["coarse"] or add(wrong["R"], wrong["t"], R, t, pts) > 10.0)
    # Every solver gets the same exact pose.
    for method in ("sqpnp", "iterative"):
        e = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=onehot, pnp=PnPConfig(method=method))
        assert add(e["R"], e["t"], R, t, pts) < 1.0


def test_aspect_candidates_recover_the_pose_when_the_likeliest_aspect_is_wrong():
    kp3d, R, t, uv, mask, pts = _scene(0)
    others = [np.random.default_rng(s).uniform(-50, 50, size=(13, 3)) for s in (9, 10)]
    field, prob = keypoint_vector_field(uv, mask), mask.astype(np.float32)
    tab = _tables([others[0], kp3d, others[1]])
    aspect_prob = np.array([0.5, 0.3, 0.2])  # the field shows aspect 1, the classifier prefers aspect 0
    conf = np.array([0.9, 0.6, 0.1])
    first = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=aspect_prob, aspect_conf=conf)
    assert first["aspect"] == 0
    two = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=aspect_prob, aspect_conf=conf,
                         voting=VotingConfig(aspect_candidates=2))
    assert two["aspect"] == 1 and len(two["inliers"]) == 13 and add(two["R"], two["t"], R, t, pts) < 1.0
    assert two["score"] == pytest.approx(0.6)  # the chosen aspect's confidence
    assert len(two["inliers"]) > len(first["inliers"])


def test_low_confidence_keypoints_are_dropped():
    kp3d, R, t, uv, mask, pts = _scene(1)
    field = keypoint_vector_field(uv, mask)
    # Keypoint 3: the left half of the object points at the true location, the right half at a point
    # 12 px away, so the two best locations share the votes: C ~ 0.5 < 0.95. Keypoint 7 points at a
    # wrong place from one third of the pixels (C ~ 0.67).
    decoy = keypoint_vector_field(uv + np.array([12.0, 0.0]), mask)
    cols = np.nonzero(mask)[1]
    right = np.zeros_like(mask)
    right[mask] = cols > np.median(cols)
    field[right, 3] = decoy[right, 3]
    third = np.zeros_like(mask)
    third[mask] = (np.arange(mask.sum()) % 3) == 0
    decoy7 = keypoint_vector_field(uv + np.array([0.0, -15.0]), mask)
    field[third, 7] = decoy7[third, 7]
    est = estimate_pose(mask, field, K_CROP, kp3d)
    assert est["confidence"][3] < 0.95 and est["confidence"][7] < 0.95
    assert 3 not in est["used"] and 7 not in est["used"] and len(est["used"]) == 11
    assert add(est["R"], est["t"], R, t, pts) < 1.0
    # With the threshold off they are kept.
    keep_all = estimate_pose(mask, field, K_CROP, kp3d, VotingConfig(min_confidence=0.0))
    assert 3 in keep_all["used"] and 7 in keep_all["used"]
    # Too few confident keypoints: fall back to the most confident ones (or fail without the fallback).
    strict = estimate_pose(mask, field, K_CROP, kp3d, VotingConfig(min_confidence=1.01))
    assert len(strict["used"]) == 4 and 3 not in strict["used"] and strict["R"] is not None
    none = estimate_pose(mask, field, K_CROP, kp3d, VotingConfig(min_confidence=1.01),
                         PnPConfig(fallback_top=False))
    assert none["R"] is None and len(none["used"]) == 0


def test_default_confidence_rule_keeps_keypoints_of_a_noisy_field():
    # 5 degrees of unbiased angular noise per pixel: the keypoints are voted to a few tenths of a
    # pixel. The thesis reading of C (exclusive votes pooled within merge_px) keeps none of them and
    # the fallback hands exactly 4 to EPnP; the default keeps them, so RANSAC has points to spare.
    kp3d, R, t, uv, mask, pts = _scene(3)
    field = angular_noise_field(uv, mask, 5.0, np.random.default_rng(7))
    est = estimate_pose(mask, field, K_CROP, kp3d)
    assert np.linalg.norm(est["keypoints_2d"] - uv, axis=1).max() < 0.5
    assert len(est["used"]) >= 10 and len(est["inliers"]) >= 6
    assert add(est["R"], est["t"], R, t, pts) < 5.0
    thesis = estimate_pose(mask, field, K_CROP, kp3d, VotingConfig(confidence_rule="thesis"))
    assert np.count_nonzero(thesis["confidence"] >= 0.95) < 4 and len(thesis["used"]) == 4
    v = VotingConfig()
    assert v.confidence_rule == "distinct" and v.min_confidence == 0.95


def test_aspect_false_ablation_uses_the_fixed_keypoint_set():
    kp3d, R, t, uv, mask, pts = _scene(2, n=9)  # fps8: 8 surface points + centre
    field = keypoint_vector_field(uv, mask)
    tab = _tables([kp3d], aspect=False)
    est = infer_instance(mask.astype(np.float32), field, K_CROP, tab, 1)
    assert est["aspect"] is None and len(est["used"]) == 9
    assert add(est["R"], est["t"], R, t, pts) < 1.0


def test_empty_mask_gives_a_coarse_pose_or_none():
    tab = _tables([np.zeros((13, 3))] * 2)
    prob = np.zeros((64, 64), np.float32)
    field = np.zeros((64, 64, 13, 2), np.float32)
    est = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=np.array([0.2, 0.8]), diameter=100.0, bbox_pad=1.3)
    assert est["coarse"] and est["score"] == 0.0 and est["t"][2] > 0
    R, t = coarse_pose(K_CROP, 64, 1.3, 100.0)
    assert np.allclose(R, np.eye(3)) and t[2] == pytest.approx(90.0 * 100.0 / (64 / 1.3))
    uv, _ = project_points(np.zeros((1, 3)), K_CROP, R, t)
    np.testing.assert_allclose(uv[0], [31.5, 31.5], atol=1e-9)
    est2 = infer_instance(prob, field, K_CROP, tab, 1, aspect_prob=np.array([0.2, 0.8]),
                          pnp=PnPConfig(coarse_fallback=False), diameter=100.0)
    assert est2["R"] is None and not est2["coarse"]


@pytest.mark.parametrize("size", [64, 128])
def test_occluders_scale_with_the_input_size(size):
    from synthgen.trainers.aspect_keypoints import AspectKeypointsConfig
    from synthgen.trainers.config import load_train_config
    from synthgen.trainers.data import AugmentConfig, occluder_sizes_px

    cfg = load_train_config(AspectKeypointsConfig, ["data=x", f"image_size={size}"])
    aug = AugmentConfig.from_section(cfg.augment, int(cfg.image_size))
    # Before: 10-40 px at every size, so at 64 px one occluder could hide the whole object.
    assert (aug.occlusion_min_px, aug.occlusion_max_px) == pytest.approx((10.0 * size / 224, 40.0 * size / 224))
    assert aug.occlusion_patch_prob == 0.0  # thesis ch. 4: random-colour shapes
    assert occluder_sizes_px(0.1, 0.5, (48, 64)) == (6.4, 32.0) and occluder_sizes_px(0.001, 0.01, 64) == (1.0, 1.0)


def test_cli_help_and_config_errors(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for key in ("pnp.method", "backbone.weights", "aspect", "voting.min_confidence", "loss.conf_target", "holdout"):
        assert key in text
    assert main([f"data={tmp_path / 'missing'}"]) == 2
    assert main([f"data={tmp_path}", "pnp.method=p3p"]) == 2
    assert main(["eval", f"data={tmp_path}"]) == 2  # no checkpoint
    with pytest.raises(SystemExit) as exc:
        main([f"data={tmp_path}", "voting.min_confidense=0.9"])
    assert exc.value.code == 2
    assert "voting.min_confidence" in capsys.readouterr().err


# ============================================================================== end to end (Blender)

SMALL = ["image_size=64", "backbone.width_mult=0.35", "decoder.channels=[32,16,16,16]", "decoder.aspect_hidden=32",
         "workers=0", "progress=false", "voting.n_hypotheses=64"]


@pytest.mark.bpy
def test_training_steps_reduce_the_loss_and_overfit_four_images(tiny_dataset):
    from synthgen.trainers.aspect_inference import aspect_tensors, object_tables
    from synthgen.trainers.aspect_keypoints import _to_device
    from synthgen.trainers.nets import object_index_lookup
    from synthgen.trainers.common import split_shards
    from synthgen.trainers.data import BopShards

    train_shards, _ = split_shards(tiny_dataset)
    ds = BopShards(tiny_dataset, shards=train_shards, image_size=64, keypoint_set="thesis")
    assert len(ds) == 4
    obj_ids = sorted(ds.models_info)
    tab = object_tables(tiny_dataset, obj_ids, aspect=True)
    assert tab["n_keypoints"] == 13 and set(tab["n_aspects"]) == {16}
    torch.manual_seed(0)
    net = AspectKeypointNet(13, tab["n_aspects"], width_mult=0.35, decoder_channels=(32, 16, 16, 16), aspect_hidden=32)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    batch = _to_device(torch.utils.data.default_collate([ds[i] for i in range(4)]), torch.device("cpu"),
                       object_index_lookup(obj_ids))
    lc = LossConfig(conf_target="view")
    tabs = aspect_tensors(tab, "cpu")
    hist = [train_step(net, opt, batch, lc, tabs) for _ in range(35)]
    first, few, last = hist[0], hist[4], hist[-1]
    assert few["total"] < first["total"]
    assert last["total"] < 0.25 * first["total"]
    assert last["vec"] < 0.5 * first["vec"] and last["seg"] < 0.5 * first["seg"] and last["cls"] < 0.5 * first["cls"]
    assert last["aspect_correct"] == 4  # the 4 training aspects are memorised
    assert last["seg_inter"] / last["seg_union"] > 0.7


@pytest.mark.bpy
def test_matched_keypoint_order_reorders_targets_tables_and_visibility_alike(tiny_dataset):
    from synthgen.trainers.aspect_inference import object_tables
    from synthgen.trainers.data import BopShards, project

    stored = BopShards(tiny_dataset, image_size=64, keypoint_set="thesis")
    matched = BopShards(tiny_dataset, image_size=64, keypoint_set="thesis", keypoint_order="matched")
    obj_ids = sorted(stored.models_info)
    tab = object_tables(tiny_dataset, obj_ids, aspect=True, keypoint_order="matched")
    assert tab["keypoint_order"] == "matched"
    moved = 0
    for i in range(len(stored)):
        a, b = stored[i], matched[i]
        rec = matched.record(i)
        kp3d = np.asarray(tab["keypoints"][rec["obj_id"]][rec["aspect"]], np.float32)
        np.testing.assert_allclose(b["keypoints_3d"].numpy(), kp3d, atol=1e-4)  # tables and targets agree
        np.testing.assert_allclose(b["keypoints_2d"].numpy(), project(kp3d, b["K"].numpy(), rec["R"], rec["t"]),
                                   atol=1e-3)
        # the same points in another channel order, their visibility flags with them
        perm = [int(np.argmin(np.linalg.norm(a["keypoints_3d"].numpy() - p, axis=1))) for p in kp3d]
        assert sorted(perm) == list(range(len(kp3d))) and perm[0] == 0
        np.testing.assert_array_equal(b["keypoints_visible"].numpy(), a["keypoints_visible"].numpy()[perm])
        moved += perm != sorted(perm)
    assert moved > 0
    with pytest.raises(ValueError, match="keypoint_order"):
        BopShards(tiny_dataset, keypoint_order="sorted")


@pytest.mark.bpy
def test_silhouette_keypoints_train_a_seven_channel_field(tiny_dataset, tmp_path):
    from synthgen.trainers.aspect_inference import object_tables
    from synthgen.trainers.data import BopShards
    from synthgen.trainers.registry import checkpoint_setup, read_checkpoint

    stored = BopShards(tiny_dataset, image_size=64, keypoint_set="thesis")
    kept = BopShards(tiny_dataset, image_size=64, keypoint_set="thesis", keypoint_order="silhouette")
    tab = object_tables(tiny_dataset, sorted(stored.models_info), aspect=True, keypoint_order="silhouette")
    for i in range(len(stored)):
        a, b, rec = stored[i], kept[i], kept.record(i)
        for key in ("keypoints_3d", "keypoints_2d", "keypoints_visible"):
            np.testing.assert_array_equal(b[key].numpy(), a[key].numpy()[:7])  # the first 7 stored points
        np.testing.assert_allclose(np.asarray(tab["keypoints"][rec["obj_id"]][rec["aspect"]]), a["keypoints_3d"].numpy()[:7],
                                   atol=1e-4)
    run = tmp_path / "run"
    assert main([f"data={tiny_dataset}", f"out={run}", "batch_size=2", *SMALL, "epochs=1",
                 "keypoint_order=silhouette"]) == 0
    tables = checkpoint_setup(read_checkpoint(run / "checkpoints" / "last.pt", method="aspect_keypoints"))["tables"]
    assert tables["n_keypoints"] == 7 and tables["keypoint_order"] == "silhouette"


@pytest.mark.bpy
@pytest.mark.parametrize("order", ["stored", "matched", "silhouette"])
@pytest.mark.parametrize("stored_points", [12, 14])
def test_sidecar_keypoints_that_do_not_match_the_labels_are_refused(tiny_dataset, tmp_path, order, stored_points):
    import shutil

    from synthgen.labels.keypoints import load_keypoints, save_keypoints
    from synthgen.trainers.data import BopShards

    data = tmp_path / "ds"
    shutil.copytree(tiny_dataset, data)
    for path in (data / "labels").glob("obj_*/keypoints.json"):  # stored thesis sets longer or shorter than the sidecars'
        kps = load_keypoints(path)
        kps["thesis"] = {a: np.vstack([p, p + 1.0])[:stored_points] for a, p in kps["thesis"].items()}
        save_keypoints(path, kps)
    with pytest.raises(ValueError, match=f"13 sidecar thesis keypoints but {stored_points}"):
        ds = BopShards(data, image_size=64, keypoint_set="thesis", keypoint_order=order)
        ds[0]


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.bpy
def test_cli_train_resume_and_eval_write_results(tiny_dataset, tmp_path, capsys):
    from synthgen.trainers.common import split_shards
    from synthgen.trainers.data import BopShards

    _, held = split_shards(tiny_dataset)
    n_held = len(BopShards(tiny_dataset, shards=held, keypoint_set=None))
    run = tmp_path / "run"
    args = [f"data={tiny_dataset}", f"out={run}", "batch_size=2", *SMALL]
    assert main([*args, "epochs=2"]) == 0
    out = capsys.readouterr().out
    line = out.strip().splitlines()[-1]
    assert line.startswith("aspect_keypoints (detected crops):") and "ADD(-S)@0.05/0.10/0.15" in line and "PnP" in line
    log = _rows(run / "log.csv")
    assert [r["epoch"] for r in log] == ["0", "1"] and all(float(r["loss"]) > 0 for r in log)
    assert (run / "checkpoints" / "last.pt").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["crops"] == "detected" and summary["results_csv"].endswith("aspectkeypoints-detected_ds-train-pbr.csv")
    results = _rows(summary["results_csv"])
    assert len(results) == summary["n_estimates"] <= n_held
    assert {(int(r["scene_id"]), int(r["obj_id"])) for r in results} <= {(held[0], rec["obj_id"]) for rec in
                                                                          BopShards(tiny_dataset, shards=held, keypoint_set=None).records}
    assert summary["n"] == n_held and summary["aspect"] is True
    assert set(summary["runtime_ms"]) == {"detect", "network", "voting", "pnp", "total"}
    assert all(summary["runtime_ms"][k] > 0 for k in ("detect", "network"))
    for key in ("add_s_0.05", "add_s_0.10", "add_s_0.15", "proj_5px", "median_re_deg", "median_te_mm"):
        assert key in summary["overall"]
    assert 0.0 <= summary["aspect_accuracy"] <= 1.0
    parts = summary["by_aspect"]
    assert parts["right"]["n"] + parts["wrong"]["n"] == sum(int(r["detected"]) for r in _rows(run / "eval_instances.csv"))
    assert "(aspect right: " in line and "(aspect wrong: " in line

    # Resume: one more epoch, continuing from the last checkpoint.
    assert main([*args, "epochs=3"]) == 0
    assert "resuming" in capsys.readouterr().out
    assert [r["epoch"] for r in _rows(run / "log.csv")] == ["0", "1", "2"]

    # The eval sub-mode on the held-out shard, with the GT-oracle crops named as such.
    ev = tmp_path / "eval"
    assert main(["eval", f"data={tiny_dataset}", f"checkpoint={run / 'checkpoints' / 'last.pt'}", f"out={ev}",
                 "workers=0", "progress=false", "pnp.method=sqpnp", "eval.crops=gt_oracle"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("aspect_keypoints (GT-oracle crops):")
    assert len(_rows(ev / "aspectkeypoints-gt-oracle_ds-train-pbr.csv")) == n_held
    inst = _rows(ev / "eval_instances.csv")
    assert len(inst) == n_held and all(float(r["network_ms"]) > 0 and r["crops"] == "gt_oracle" for r in inst)
    s2 = json.loads((ev / "summary.json").read_text())
    assert s2["pnp_method"] == "sqpnp" and s2["crops"] == "gt_oracle" and s2["runtime_ms"]["detect"] == 0.0


@pytest.mark.bpy
def test_cli_aspect_false_ablation_end_to_end(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "noasp"
    assert main([f"data={tiny_dataset}", f"out={run}", "aspect=false", "epochs=1", "batch_size=4", *SMALL]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["aspect"] is False and summary["keypoint_set"] == "fps8" and summary["aspect_accuracy"] is None
    assert summary["n"] == 2 and len(_rows(summary["results_csv"])) == summary["n_estimates"]
    state = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    assert state["setup"]["tables"]["n_keypoints"] == 9
    assert not any(k.startswith("aspect") for k in state["model"])
    assert all(r["aspect_pred"] == "-1" for r in _rows(run / "eval_instances.csv"))


def test_errors_split_by_whether_the_aspect_was_right():
    rows = [{"obj_id": 3, "aspect_gt": 1, "aspect_pred": 1, "re_deg": 5.0, "te_mm": 10.0, "add_s_mm": 20.0},
            {"obj_id": 3, "aspect_gt": 2, "aspect_pred": 2, "re_deg": 9.0, "te_mm": 30.0, "add_s_mm": 25.0},
            {"obj_id": 3, "aspect_gt": 2, "aspect_pred": 5, "re_deg": 80.0, "te_mm": 300.0, "add_s_mm": 400.0}]
    parts = errors_by_aspect(rows, {3: 300.0})
    assert parts["right"] == {"n": 2, "median_re_deg": 7.0, "median_te_mm": 20.0, "add_s_0.10": 1.0}
    assert parts["wrong"] == {"n": 1, "median_re_deg": 80.0, "median_te_mm": 300.0, "add_s_0.10": 0.0}
    assert errors_by_aspect(rows, {})["right"]["add_s_0.10"] is None  # no diameter, no ADD
    assert errors_by_aspect(rows[:2], {3: 300.0})["wrong"] == {"n": 0, "median_re_deg": None, "median_te_mm": None,
                                                               "add_s_0.10": None}


def test_cosine_lr_runs_from_lr_to_its_end_factor():
    from synthgen.trainers.loop import cosine_lr

    lrs = [cosine_lr(1e-3, 11, e, 0.1) for e in range(11)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-4) and lrs[5] == pytest.approx(5.5e-4)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert cosine_lr(1e-3, 11, 7, 0.1, cosine=False) == 1e-3


@pytest.mark.bpy
@pytest.mark.parametrize("window", [32, 64])  # smaller than the crops: its own pass; their size: one pass
def test_whole_image_windows_train_the_segmentation_head_too(tiny_dataset, tmp_path, window):
    run = tmp_path / "run"
    args = [f"data={tiny_dataset}", f"out={run}", "batch_size=2", "holdout=0", *SMALL, "epochs=1",
            "loss.seg_context=96", f"loss.seg_context_window={window}", "loss.seg_context_samples=1",
            "lr_schedule=cosine"]
    assert main(args) == 0
    (row,) = _rows(run / "log.csv")
    assert float(row["loss"]) > float(row["loss_vec"]) + float(row["loss_seg"])  # the windows' term is in the total
    assert main([*args[:-4], "loss.seg_context=-1"]) == 2


def test_head_stride_two_predicts_at_half_size_and_upsamples():
    net = AspectKeypointNet(13, [16], width_mult=0.35, output_stride=16, decoder_channels=(32, 16, 12, 8),
                            head_stride=2).eval()
    out = net(torch.zeros(2, 3, 64, 64))
    assert out["seg"].shape == (2, 1, 64, 64) and out["vec"].shape == (2, 26, 64, 64)
    assert not hasattr(net, "block1") and net.head.in_channels == 12  # the stride-2 block's channels
    full = AspectKeypointNet(13, [16], width_mult=0.35, output_stride=16, decoder_channels=(32, 16, 12, 8))
    assert full.head.in_channels == 8 and full.head_stride == 1
    with pytest.raises(ValueError, match="head_stride"):
        AspectKeypointNet(13, [16], head_stride=4)


def test_checkpoints_without_head_stride_build_the_full_resolution_network():
    from synthgen.trainers import aspect_keypoints
    from synthgen.trainers.aspect_keypoints import network

    tables = {"n_keypoints": 9, "n_aspects": None, "aspect": False, "obj_ids": [3]}
    meta = {"tables": tables, "width_mult": 0.35, "decoder_channels": [32, 16, 16, 16], "aspect_hidden": 32,
            "segmentation": "bce", "output_stride": 16}
    assert network(meta).head_stride == 1 and hasattr(network(meta), "block1")
    assert network({**meta, "head_stride": 2}).head_stride == 2
    arch = aspect_keypoints._architecture  # what a resumed run must match: a missing key is the full-resolution net
    assert arch(meta) == arch({**meta, "head_stride": 1}) != arch({**meta, "head_stride": 2})
    # the channels' meaning is part of it too: a missing order is the stored one
    ordered = {order: arch({**meta, "tables": {**tables, "keypoint_order": order}}) for order in ("stored", "matched")}
    assert ordered["stored"] == arch(meta) != ordered["matched"]
