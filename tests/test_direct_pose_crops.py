"""Tests of direct_pose's crop mode (issue 10): SITE translation, allocentric rotation, the segmentation head,
and (with Blender) detector-free evaluation on the tiny rendered dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from synthgen.trainers.data import crop_affine
from synthgen.trainers.direct_pose import (
    DirectPoseNet,
    build_model,
    direct_pose_loss,
    main,
)
from synthgen.trainers.geometry import (PoseCoding, allocentric_to_egocentric, egocentric_to_allocentric,
                                        quaternion_to_matrix, ray_quaternion, site_decode, site_encode)
from synthgen.trainers.nets import count_parameters
from synthgen.trainers.inference import bop_results_name

K_SRC = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.c_[rng.uniform(-250, 250, n), rng.uniform(-200, 200, n), rng.uniform(500, 1500, n)]
    q = rng.normal(size=(n, 4))
    return torch.from_numpy(t), torch.from_numpy(q / np.linalg.norm(q, axis=1, keepdims=True))


def _off_centre_crops(t, size, seed=1):
    """Crop affines of boxes whose centre is 5-40 % of their side away from the object origin's projection."""
    rng = np.random.default_rng(seed)
    uv = (t.numpy() @ K_SRC.T)[:, :2] / t.numpy()[:, 2:3]
    w, h = rng.uniform(40, 200, len(t)), rng.uniform(40, 200, len(t))
    c = uv + rng.uniform(0.05, 0.4, (len(t), 2)) * rng.choice([-1, 1], (len(t), 2)) * np.c_[w, h]
    A = np.stack([crop_affine([cx - bw / 2, cy - bh / 2, bw, bh], None, (size, size), "bbox", 1.3)
                  for (cx, cy), bw, bh in zip(c, w, h)])
    return torch.from_numpy(A), uv, c, np.maximum(w, h) * 1.3


def test_site_encode_matches_the_projection_and_decodes_back():
    t, _ = _poses(64)
    size = 96
    A, uv, centre, side = _off_centre_crops(t, size)
    K = A @ torch.from_numpy(K_SRC)
    d = site_encode(t, K, A[:, 0, 0], size)
    # dx, dy: the projected origin relative to the crop window's centre, in window sides; dz = t_z / zoom.
    np.testing.assert_allclose(d[:, :2].numpy(), (uv - centre) / side[:, None], atol=1e-9)
    np.testing.assert_allclose(d[:, 2].numpy(), t[:, 2].numpy() / (size / side), rtol=1e-12)
    assert (d[:, :2].abs() > 0.04).any(1).all()  # really off centre
    np.testing.assert_allclose(site_decode(d, K, A[:, 0, 0], size).numpy(), t.numpy(), rtol=1e-9)
    # A wrong zoom or crop size does not decode back.
    assert not torch.allclose(site_decode(d, K, A[:, 0, 0] * 1.1, size), t, rtol=1e-3)
    assert not torch.allclose(site_decode(d, K, A[:, 0, 0], size + 8), t, rtol=1e-3)


def test_allocentric_and_egocentric_round_trip():
    t, q = _poses(100, seed=3)
    allo = egocentric_to_allocentric(q, t)
    np.testing.assert_allclose(allocentric_to_egocentric(allo, t).numpy(), q.numpy(), atol=1e-12)
    np.testing.assert_allclose(egocentric_to_allocentric(allocentric_to_egocentric(q, t), t).numpy(), q.numpy(),
                               atol=1e-12)
    # R_ego = R_ray @ R_allo, and R_ray turns the optical axis onto the ray to t.
    R_ray = quaternion_to_matrix(ray_quaternion(t))
    np.testing.assert_allclose((R_ray @ quaternion_to_matrix(allo)).numpy(), quaternion_to_matrix(q).numpy(),
                               atol=1e-12)
    d = (R_ray @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    np.testing.assert_allclose(d.numpy(), (t / t.norm(dim=1, keepdim=True)).numpy(), atol=1e-12)
    # On the optical axis both are the same; off it they differ; a raw (non-unit) q keeps its norm.
    on_axis = torch.tensor([[0.0, 0.0, 800.0]], dtype=torch.float64)
    np.testing.assert_allclose(egocentric_to_allocentric(q[:1], on_axis).numpy(), q[:1].numpy(), atol=1e-12)
    assert (allo - q).norm(dim=1).min() > 1e-3
    raw = 2.5 * q
    np.testing.assert_allclose(egocentric_to_allocentric(raw, t).norm(dim=1).numpy(), 2.5, rtol=1e-12)


def test_encoded_gt_is_a_zero_loss_prediction_in_every_coding():
    t, q = _poses(6, seed=5)
    size = 64
    A, *_ = _off_centre_crops(t, size, seed=6)
    K = A @ torch.from_numpy(K_SRC)
    zoom = A[:, 0, 0]
    R = quaternion_to_matrix(q)
    pts = torch.randn(6, 4, 3, dtype=torch.float64) * 50
    for coding in (PoseCoding(), PoseCoding("site", False), PoseCoding("site", True), PoseCoding("camera", True)):
        t_tg, q_tg = coding.targets(t, q, K, zoom, size)
        terms = direct_pose_loss(t_tg, q_tg, t, q, R, K, pts, pixel_scale=size, regularizer="none", coding=coding,
                                 zoom=zoom, size=size)
        for k in ("t", "r", "p"):
            assert terms[k].item() == pytest.approx(0.0, abs=1e-7), (coding, k)
        q_dec, t_dec = coding.decode(torch.cat([t_tg, q_tg], 1), K, zoom, size)
        np.testing.assert_allclose(t_dec.numpy(), t.numpy(), rtol=1e-9)
        np.testing.assert_allclose(quaternion_to_matrix(q_dec).numpy(), R.numpy(), atol=1e-9)
    # Allocentric targets lie in one hemisphere (w >= 0), or a network starting at q = 0 cannot learn them.
    _, q_allo = PoseCoding("site", True).targets(t, torch.where(q[:, :1] < 0, -q, q), K, zoom, size)
    assert (q_allo[:, 0] >= 0).all()
    # The thesis' camera-frame targets: t / t_scale and the egocentric q.
    t_tg, q_tg = PoseCoding(t_scale=500.0).targets(t, q, K, zoom, size)
    assert torch.allclose(t_tg, t / 500.0) and torch.equal(q_tg, q)
    # SITE: dx, dy in crop-window sides as they are, only dz in t_scale units.
    t_tg, _ = PoseCoding("site", t_scale=500.0).targets(t, q, K, zoom, size)
    assert torch.allclose(t_tg, site_encode(t, K, zoom, size) / torch.tensor([1.0, 1.0, 500.0], dtype=t.dtype))
    assert PoseCoding.of_config("full") == PoseCoding("camera", False)
    assert PoseCoding.of_config("bbox") == PoseCoding("site", True)
    assert PoseCoding.of_config("bbox", "egocentric") == PoseCoding("site", False)
    # A checkpoint's setup gives back the coding it was trained with; one from before SITE is camera / egocentric.
    for coding in (PoseCoding("site", True, 500.0), PoseCoding("camera", False)):
        setup = {"translation": coding.translation, "rotation": coding.rotation, "t_scale": coding.t_scale}
        assert PoseCoding.of_setup(setup) == coding
    assert PoseCoding.of_setup({"t_scale": 250.0}) == PoseCoding("camera", False, 250.0)


def test_segmentation_head_shapes():
    net = DirectPoseNet(stem=(8, 16, 24), blocks=1, layers=1, growth=8, fc=32, seg_channels=8).eval()
    pose, seg = net(torch.zeros(2, 3, 64, 64), seg=True)
    assert pose.shape == (2, 7) and seg.shape == (2, 1, 64, 64)
    assert net(torch.zeros(2, 3, 64, 64)).shape == (2, 7)
    assert net.segment(torch.zeros(1, 3, 320, 320)).shape == (1, 1, 320, 320)
    assert net.segment(torch.zeros(1, 3, 100, 100)).shape == (1, 1, 100, 100)
    with pytest.raises(ValueError, match="segmentation head"):
        DirectPoseNet(stem=(8, 16, 24), blocks=1, layers=1, growth=8, fc=32).segment(torch.zeros(1, 3, 64, 64))
    # The head is only built when asked for; it is light.
    plain, with_seg = build_model({}, 1), build_model({"seg_channels": 32}, 1, seg_head=True)
    assert plain.seg_head is None and 0 < count_parameters(with_seg) - count_parameters(plain) < 50_000


@pytest.mark.bpy
def test_bbox_training_and_detector_free_eval(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    base = [f"data={tiny_dataset}", f"out={out}", "batch_size=4", "image_size=64", "workers=0", "progress=false",
            "threads=1", "crop=bbox", "iou=false", "model.stem=[8,16,24]", "model.blocks=1", "model.layers=1",
            "model.growth=8", "model.fc=32", "detect.size=128"]
    assert main(base + ["epochs=1", "loss.seg_context=96"]) == 0  # the head also learns on whole images
    text = capsys.readouterr().out
    assert "translation site, rotation allocentric" in text and "seg head" in text
    assert "val (GT-oracle crops) te" in text and "direct_pose (detected crops):" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["crops"] == "detected" and summary["translation"] == "site" and summary["seg_head"]
    assert 0 <= summary["n_detected"] <= summary["n"] and summary["n"] > 0
    assert (out / bop_results_name("directpose", tiny_dataset, "train_pbr", "detected")).is_file()
    state = torch.load(out / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    setup = state["setup"]
    assert (setup["crop"], setup["translation"], setup["rotation"], setup["seg_head"]) == ("bbox", "site",
                                                                                           "allocentric", True)
    assert any(k.startswith("seg_head.") for k in state["model"])

    for crops, note in (("detected", "detected crops"), ("gt_oracle", "GT-oracle crops")):
        ev = tmp_path / f"eval_{crops}"
        assert main(["eval", f"data={tiny_dataset}", f"checkpoint={out / 'checkpoints' / 'last.pt'}", f"out={ev}",
                     "workers=0", "progress=false", "iou=false", "threads=1", f"eval.crops={crops}",
                     "detect.size=128"]) == 0
        assert f"direct_pose ({note}): {summary['n']} instances" in capsys.readouterr().out
        s = json.loads((ev / "summary.json").read_text())
        assert s["crops"] == crops and s["n"] == summary["n"]
        lines = (ev / bop_results_name("directpose", tiny_dataset, "train_pbr", crops)).read_text().splitlines()
        assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(lines) == 1 + summary["n"]  # GT-oracle crops: one estimate per instance
