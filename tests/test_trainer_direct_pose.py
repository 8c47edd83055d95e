"""Tests of trainers.direct_pose (thesis ch. 3): quaternion helpers, the regulariser, the loss terms, the
network size, and (with Blender) training, overfitting, resuming and the evaluation outputs."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from synthgen.trainers.direct_pose import (
    DirectPoseNet,
    PointPool,
    build_model,
    direct_pose_loss,
    main,
    quaternion_regularizer,
    symmetric_targets,
    train_step,
)
from synthgen.trainers import cli, direct_pose
from synthgen.trainers.geometry import matrix_to_quaternion, quaternion_to_matrix
from synthgen.trainers.nets import count_parameters
from synthgen.trainers.inference import bop_results_name


def load_config(argv):
    """direct_pose's config from a command line (the one trainer CLI's engine)."""
    return cli.load_config(direct_pose, argv)


# ================================================================================ quaternions


def _random_unit_quaternions(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def test_quaternion_to_matrix_known_values_and_properties():
    s = math.sqrt(0.5)
    # 90 deg about x: y -> z.
    R = quaternion_to_matrix(torch.tensor([s, s, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(R, torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64), atol=1e-12)
    # Not normalised, and -q: the same rotation.
    R2 = quaternion_to_matrix(torch.tensor([-2 * s, -2 * s, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(R, R2, atol=1e-12)
    q = torch.from_numpy(_random_unit_quaternions(50) * np.random.default_rng(1).uniform(0.3, 3, (50, 1)))
    Rs = quaternion_to_matrix(q)
    eye = torch.eye(3, dtype=torch.float64).expand(50, 3, 3)
    assert torch.allclose(Rs @ Rs.transpose(1, 2), eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(Rs), torch.ones(50, dtype=torch.float64), atol=1e-10)
    # Batched shapes and differentiability.
    assert quaternion_to_matrix(torch.ones(2, 3, 4)).shape == (2, 3, 3, 3)
    qq = torch.tensor([[0.3, -0.2, 0.9, 0.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quaternion_to_matrix, (qq,))


def test_matrix_to_quaternion_round_trip_and_edge_cases():
    q = _random_unit_quaternions(200)
    q[q[:, 0] < 0] *= -1
    R = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    back = matrix_to_quaternion(R)
    assert back.shape == (200, 4)
    np.testing.assert_allclose(back, q, atol=1e-10)
    # 180 deg rotations (w = 0) about each axis and a diagonal axis, and the identity.
    np.testing.assert_allclose(matrix_to_quaternion(np.diag([-1.0, -1.0, 1.0])), [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(np.diag([1.0, -1.0, -1.0])), [0, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(np.diag([-1.0, 1.0, -1.0])), [0, 0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(np.eye(3)), [1, 0, 0, 0], atol=1e-12)
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    R180 = 2 * np.outer(axis, axis) - np.eye(3)
    np.testing.assert_allclose(matrix_to_quaternion(R180), [0, *axis], atol=1e-12)
    # Near-180 deg and float32 / slightly non-orthonormal inputs still give the right rotation.
    q_near = np.array([1e-7, 0.6, 0.8, 0.0])
    q_near /= np.linalg.norm(q_near)
    R_near = quaternion_to_matrix(torch.from_numpy(q_near)).numpy()
    np.testing.assert_allclose(matrix_to_quaternion(R_near), q_near, atol=1e-9)
    noisy = (R + np.random.default_rng(2).normal(scale=1e-4, size=R.shape)).astype(np.float32)
    back = matrix_to_quaternion(noisy)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)
    assert np.abs(np.abs((back * q).sum(1)) - 1).max() < 1e-6
    # Leading batch dimensions are kept.
    assert matrix_to_quaternion(R.reshape(10, 20, 3, 3)).shape == (10, 20, 4)
    with pytest.raises(ValueError):
        matrix_to_quaternion(np.eye(4))


# ================================================================================ regulariser


@pytest.mark.parametrize("q, x", [((1.0, 1.0, 0.0, 0.0), 1.0), ((0.5, 0.0, 0.0, 0.0), -0.75),
                                  ((0.6, 0.0, 0.8, 0.0), 0.0), ((0.2, -0.4, 0.1, 0.3), 0.3 - 1.0)])
@pytest.mark.parametrize("kind", ["none", "quadratic", "exponential"])
def test_quaternion_regularizer_values_and_gradients(q, x, kind):
    qt = torch.tensor(q, dtype=torch.float64, requires_grad=True)
    value = quaternion_regularizer(qt, kind)
    value.backward()
    q_np = np.asarray(q)
    # Hand formulas with x = |q|^2 - 1; d x / d q = 2 q.
    if kind == "none":
        expected, grad = 0.0, np.zeros(4)
    elif kind == "quadratic":
        expected, grad = x * x, 2 * x * 2 * q_np
    else:
        expected, grad = math.exp(x * x), math.exp(x * x) * 2 * x * 2 * q_np
    assert value.item() == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(qt.grad.numpy(), grad, atol=1e-12)


def test_quaternion_regularizer_reference_numbers_and_batches():
    q = torch.tensor([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    assert quaternion_regularizer(q, "quadratic").tolist() == [1.0, 0.0]
    assert quaternion_regularizer(q, "exponential")[0].item() == pytest.approx(math.e)
    assert quaternion_regularizer(q, "exponential")[1].item() == pytest.approx(1.0)
    assert quaternion_regularizer(q, "none").shape == (2,)
    with pytest.raises(ValueError, match="regularizer"):
        quaternion_regularizer(q, "cubic")


# ================================================================================ loss


def _tiny_case(t_pred=(0.1, 0.0, 0.5), q_pred=(-0.8, 0.0, 0.0, 0.0)):
    K = torch.tensor([[[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]], dtype=torch.float64)
    return dict(
        t_pred=torch.tensor([t_pred], dtype=torch.float64, requires_grad=True),
        q_pred=torch.tensor([q_pred], dtype=torch.float64, requires_grad=True),
        t_gt=torch.tensor([[0.0, 0.0, 500.0]], dtype=torch.float64),
        q_gt=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
        R_gt=torch.eye(3, dtype=torch.float64)[None],
        K=K,
        points=torch.tensor([[[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]], dtype=torch.float64),
    )


def test_loss_terms_hand_computed():
    c = _tiny_case()
    terms = direct_pose_loss(**c, t_scale=1000.0, pixel_scale=100.0, regularizer="exponential")
    # L_t: |(0.1, 0, 0.5) - (0, 0, 500) / 1000| = 0.1.
    assert terms["t"].item() == pytest.approx(0.1)
    # L_r: min(|q - q_gt|, |q + q_gt|) = min(1.8, 0.2) (q and -q are the same rotation).
    assert terms["r"].item() == pytest.approx(0.2)
    # L_p: q/|q| = -1 → R = I; t_est = (100, 0, 500) mm shifts both points by 100 * 100 / 500 = 20 px; / 100.
    assert terms["p"].item() == pytest.approx(0.2)
    # reg: |q|^2 - 1 = -0.36 → exp(0.1296).
    assert terms["q"].item() == pytest.approx(math.exp(0.1296))
    J = 3 * 0.1 + 10 * 0.2 + 20 * 0.2 + 8 * math.exp(0.1296)
    assert terms["loss"].item() == pytest.approx(J)
    terms["loss"].backward()
    assert torch.isfinite(c["t_pred"].grad).all() and torch.isfinite(c["q_pred"].grad).all()
    # Weights and other regularisers.
    t2 = direct_pose_loss(**_tiny_case(), pixel_scale=100.0, alpha=1, beta=0, gamma=0, lam=1, regularizer="quadratic")
    assert t2["loss"].item() == pytest.approx(0.1 + 0.36 ** 2)
    t3 = direct_pose_loss(**_tiny_case(), pixel_scale=100.0, regularizer="none")
    assert t3["q"].item() == 0.0 and t3["loss"].item() == pytest.approx(0.3 + 2.0 + 4.0)


def test_loss_rotation_reprojection_and_batch_mean():
    s = math.sqrt(0.5)
    # 90 deg about z, perfect translation: point (100, 0, 0) goes to (0, 100, 0): GT u = 50 + 20, est v = 50 + 20.
    c = _tiny_case(t_pred=(0.0, 0.0, 0.5), q_pred=(s, 0.0, 0.0, s))
    terms = direct_pose_loss(**c, pixel_scale=1.0, regularizer="none")
    assert terms["t"].item() == pytest.approx(0.0, abs=1e-12)
    assert terms["r"].item() == pytest.approx(math.sqrt((s - 1) ** 2 + s ** 2))
    # Point 0 at the origin has no error; point 1: |(50, 70) - (70, 50)| = 20 sqrt 2; mean of the two.
    assert terms["p"].item() == pytest.approx(20 * math.sqrt(2) / 2)
    # A batch averages the per-sample terms.
    a, b = _tiny_case(), _tiny_case(t_pred=(0.0, 0.0, 0.8), q_pred=(1.0, 0.0, 0.0, 0.0))
    batch = {k: torch.cat([a[k].detach(), b[k].detach()]) for k in a}
    tb = direct_pose_loss(**batch, pixel_scale=100.0)
    assert tb["t"].item() == pytest.approx((0.1 + 0.3) / 2)
    assert tb["r"].item() == pytest.approx(0.2 / 2)
    # A prediction behind the camera gives a finite (clamped-depth) loss.
    bad = _tiny_case(t_pred=(0.0, 0.0, -0.5))
    assert torch.isfinite(direct_pose_loss(**bad)["loss"])


def test_loss_takes_the_closest_symmetric_gt_pose():
    # Eggbox-like object (180 deg about z); the prediction is the GT pose composed with that symmetry.
    c = _tiny_case(t_pred=(0.0, 0.0, 0.5), q_pred=(0.0, 0.0, 0.0, 1.0))
    flip = torch.tensor(np.diag([-1.0, -1.0, 1.0, 1.0]))
    sym = torch.stack([torch.eye(4, dtype=torch.float64), flip])[None]  # (B=1, S=2, 4, 4), identity first
    tg = symmetric_targets(c["R_gt"], c["t_gt"], sym)
    assert tg["R"].shape == (1, 2, 3, 3) and tg["q"].shape == (1, 2, 4)
    assert torch.allclose(tg["q"][0, 1].abs(), torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    plain = direct_pose_loss(**c, pixel_scale=100.0, regularizer="none")
    assert plain["r"].item() == pytest.approx(math.sqrt(2)) and plain["p"].item() == pytest.approx(0.2 * 2 / 2)
    aware = direct_pose_loss(**{**c, "t_gt": tg["t"], "q_gt": tg["q"], "R_gt": tg["R"]}, pixel_scale=100.0,
                             regularizer="none")
    assert aware["loss"].item() == pytest.approx(0.0, abs=1e-9)
    # With one candidate per sample the stacked form is the plain loss.
    one = {**c, "t_gt": tg["t"][:, :1], "q_gt": tg["q"][:, :1], "R_gt": tg["R"][:, :1]}
    assert direct_pose_loss(**one)["loss"].item() == pytest.approx(direct_pose_loss(**c)["loss"].item())


# ================================================================================ network


def test_network_size_and_outputs():
    net = DirectPoseNet()
    n = count_parameters(net)
    assert 2.0e6 <= n <= 2.8e6, n
    assert 2.0e6 <= count_parameters(DirectPoseNet(num_objects=8)) <= 2.8e6
    assert count_parameters(build_model({"growth": 32, "per_object_head": False}, 8)) == n
    net.eval()
    for size in (64, 128, 224):
        assert net(torch.zeros(2, 3, size, size)).shape == (2, 7)
    multi = DirectPoseNet(num_objects=3, dropout=0.0).eval()
    x = torch.randn(2, 3, 64, 64)
    full = multi.head(multi.fc(torch.flatten(torch.nn.functional.adaptive_avg_pool2d(
        torch.relu(multi.blocks(multi.stem(x))), 1), 1))).view(2, 3, 7)
    out = multi(x, torch.tensor([2, 0]))
    assert torch.allclose(out[0], full[0, 2]) and torch.allclose(out[1], full[1, 0])
    multi.init_output_bias(np.array([0.0, 0.0, 0.4]))
    assert multi.head.bias.view(3, 7)[:, 2].tolist() == pytest.approx([0.4] * 3)
    with pytest.raises(ValueError):
        multi(x)


@pytest.mark.parametrize("size", [64, 128, 224])
def test_occluders_scale_with_the_input_size(size):
    from synthgen.trainers.data import AugmentConfig

    cfg = load_config(["data=x", f"image_size={size}"])
    aug = AugmentConfig.from_section(cfg.augment, int(cfg.image_size))
    # Thesis §3.4.3: 10-40 px at 224 px. Before: 10-40 px at every size (at 64 px up to 63 % of the side).
    assert aug.occlusion_min_px == pytest.approx(10.0 * size / 224) and aug.occlusion_max_px == pytest.approx(40.0 * size / 224)
    assert AugmentConfig.from_section(load_config(["data=x", "augment.enabled=false"]).augment, size) is None
    from synthgen.trainers.config import load_train_config
    from synthgen.trainers.direct_pose import DirectPoseConfig

    yaml_cfg = load_train_config(DirectPoseConfig, ["config=trainers/configs/direct_pose.yaml", "data=x"])
    assert AugmentConfig.from_section(yaml_cfg.augment, 224).occlusion_max_px == pytest.approx(40.0, abs=1e-6)


def test_config_cli(capsys):
    with pytest.raises(SystemExit) as e:
        load_config(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "loss.regularizer" in out and "optim.lr" in out and "augment.occlusion_prob" in out
    for argv in (["data=x", "loss.regulariser=none"], ["data=x", "loss.regularizer=cubic"], ["epochs=2"]):
        with pytest.raises(SystemExit) as e:
            load_config(argv)
        assert e.value.code == 2
    assert "error:" in capsys.readouterr().err
    cfg = load_config(["eval", "data=x", "checkpoint=c.pt"])
    assert cfg.mode == "eval" and cfg.checkpoint == "c.pt"
    cfg = load_config(["data=x"])
    assert (cfg.loss.alpha, cfg.loss.beta, cfg.loss.gamma, cfg.loss.lam) == (3, 10, 20, 8)
    assert cfg.optim.lr == 5e-4 and cfg.optim.lr_step == 40 and cfg.crop == "full" and cfg.loss.n_points == 4


# ================================================================================ with a dataset


def _fixed_batch(tiny_dataset, size=64):
    from synthgen.trainers.common import split_shards
    from synthgen.trainers.data import BopShards

    train_shards, _ = split_shards(tiny_dataset)
    ds = BopShards(tiny_dataset, shards=train_shards, image_size=(size, size), crop="full", keypoint_set=None)
    objs = sorted({r["obj_id"] for r in ds.records})
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    return ds, objs, batch


@pytest.mark.bpy
def test_training_steps_reduce_the_loss_and_overfit(tiny_dataset):
    torch.manual_seed(0)
    ds, objs, batch = _fixed_batch(tiny_dataset)
    assert len(ds) == 4
    cfg = load_config([f"data={tiny_dataset}", "model.dropout=0.0"])
    lut = {o: i for i, o in enumerate(objs)}
    net = build_model(cfg.model, len(objs))
    net.init_output_bias(np.mean([r["t"] for r in ds.records], 0) / cfg.model.t_scale)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.optim.lr)
    pool = PointPool(ds, objs, 500)
    gen = torch.Generator().manual_seed(0)
    hist = [train_step(net, batch, pool, opt, cfg, lut, torch.device("cpu"), gen) for _ in range(60)]
    data = [h["loss"] - cfg.loss.lam * h["q"] for h in hist]  # J without the regulariser (min 1 for exp)
    assert all(math.isfinite(h["loss"]) for h in hist)
    # A few steps: the loss falls.
    assert hist[5]["loss"] < 0.9 * hist[0]["loss"]
    # ~60 steps on 4 images: the data terms fall by a large factor and |q| goes to 1 (reg → its minimum 1).
    assert min(data[-10:]) < data[0] / 5, (data[0], data[-10:])
    assert hist[-1]["q"] < 1.05
    assert hist[-1]["r"] < 0.3 * hist[0]["r"] and hist[-1]["p"] < 0.3 * hist[0]["p"]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.bpy
def test_cli_train_resume_and_eval(tiny_dataset, tmp_path, capsys):
    from synthgen.trainers.common import split_shards
    from synthgen.trainers.data import BopShards

    out = tmp_path / "run"
    base = [f"data={tiny_dataset}", f"out={out}", "batch_size=4", "image_size=64", "workers=0", "progress=false",
            "threads=1"]
    _, held = split_shards(tiny_dataset)
    held_ds = BopShards(tiny_dataset, shards=held, crop="full", keypoint_set=None)
    expected = sorted((r["scene_id"], r["im_id"], r["obj_id"]) for r in held_ds.records)
    assert main(base + ["epochs=2"]) == 0
    text = capsys.readouterr().out
    assert "params: 2.4" in text and f"direct_pose: {len(expected)} instances ({len(expected)} found), {len(expected)} estimates, median re" in text
    log = _rows(out / "log.csv")
    assert [r["epoch"] for r in log] == ["0", "1"]
    for r in log:
        for k in ("loss", "loss_t", "loss_r", "loss_p", "loss_q", "val_median_te_mm", "val_median_re_deg", "lr",
                  "seconds"):
            assert math.isfinite(float(r[k])), (k, r)
    assert (out / "checkpoints" / "last.pt").is_file()
    lines = (out / bop_results_name("directpose", tiny_dataset, "train_pbr", "full")).read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    rows = [ln.split(",") for ln in lines[1:]]
    assert sorted((int(a), int(b), int(c)) for a, b, c, *_ in rows) == expected
    for row in rows:
        R = np.array(row[4].split(), float).reshape(3, 3)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and len(row[5].split()) == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == len(expected) and summary["epoch"] == 1
    assert set(summary["iou_counts"]) == {">0.9", ">0.8", ">0.7", "<0.2", "<0.1"}
    for k in ("median_te_mm", "median_re_deg", "add_s_0.10", "median_iou"):
        assert summary[k] is not None

    # Resume: one more epoch, continuing from the checkpoint's epoch, that passes over the small set twice.
    one_pass = int(log[0]["steps"])
    assert main(base + ["epochs=3", "final_eval=false", f"min_steps_per_epoch={2 * one_pass}"]) == 0
    text = capsys.readouterr().out
    assert "(epoch 1)" in text and "epoch 2:" in text and "epoch 0:" not in text
    log = _rows(out / "log.csv")
    assert [r["epoch"] for r in log] == ["0", "1", "2"] and int(log[2]["steps"]) == 2 * one_pass
    state = torch.load(out / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    assert state["epoch"] == 2

    # Eval mode from a checkpoint, into another folder.
    ev = tmp_path / "eval"
    assert main(["eval", f"data={tiny_dataset}", f"checkpoint={out / 'checkpoints' / 'last.pt'}", f"out={ev}",
                 "workers=0", "progress=false", "iou=false"]) == 0
    assert f"direct_pose: {len(expected)} instances ({len(expected)} found)" in capsys.readouterr().out
    lines = (ev / bop_results_name("directpose", tiny_dataset, "train_pbr", "full")).read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 1 + len(expected)
    assert json.loads((ev / "summary.json").read_text())["epoch"] == 2


def test_shipped_config_by_name_is_the_packaged_yaml(capsys):
    import yaml
    from omegaconf import OmegaConf

    from synthgen.trainers.configs import shipped_config

    path = shipped_config("direct_pose")
    by_name = load_config(["config=direct_pose", "data=x"])
    assert by_name == load_config([f"config={path}", "data=x"])
    shipped = yaml.safe_load(path.read_text())
    assert shipped and OmegaConf.merge(by_name, shipped) == by_name
    with pytest.raises(SystemExit) as exc:
        load_config(["config=direct_pos", "data=x"])
    assert exc.value.code == 2 and "direct_pos" in capsys.readouterr().err
