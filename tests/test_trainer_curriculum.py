"""Tests of trainers.curriculum: loss, lr schedule, batch composition, hard samples, pose-group mining,
EPnP from keypoints, and (bpy) end-to-end chapters 1->2->3, resume, overfitting and the eval sub-mode."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from synthgen.geometry import rotation_about_axis
from synthgen.trainers.config import PnPSection, load_train_config
from synthgen.trainers.curriculum import CurriculumConfig, KeypointRegressor, keypoint_loss, main, train_step
from synthgen.trainers.curriculum_schedule import ChapterBatchSampler, batch_layout, curriculum_plan, locate_epoch
from synthgen.trainers.data import BopShards, project
from synthgen.trainers.geometry import normalized_to_pixels, pixels_to_normalized, poses_from_keypoints
from synthgen.trainers.loop import chapter_lr
from synthgen.trainers.hard_samples import (group_disagreement, mask_keypoint_patches, random_keypoint_weights,
                                            saliency_occlude, select_inconsistent_groups)

from .conftest import run_cli, tiny_overrides

# Small and fast: 64 px crops, a 0.35-wide MobileNetV2, no loader workers, one torch thread.
FAST = ["image_size=64", "model.width_mult=0.35", "workers=0", "threads=1", "progress=false",
        "chapters.ch1.batch_size=4", "chapters.ch2.batch_size=6", "chapters.ch3.batch_size=6",
        "mixed.batch_size=6", "val_max_items=8", "hard.mine_groups=4", "eval.crops=gt_oracle"]


def _cfg(*overrides):
    return load_train_config(CurriculumConfig, ["data=unused", *overrides])


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# =================================================================================== loss (no bpy)


def test_keypoint_loss_l1_plus_l2_hand_computed():
    pred = torch.tensor([[[0.1, -0.2], [0.3, 0.0]]])
    target = torch.zeros(1, 2, 2)
    # |d| = .1 .2 .3 0 -> mean .15 ; d^2 = .01 .04 .09 0 -> mean .035
    assert keypoint_loss(pred, target).item() == pytest.approx(0.15 + 0.035)
    assert keypoint_loss(pred, target, l1_weight=2.0, l2_weight=0.5).item() == pytest.approx(0.3 + 0.0175)
    assert keypoint_loss(pred, target, l1_weight=1.0, l2_weight=0.0).item() == pytest.approx(0.15)
    # Weighted: only keypoint 0 counts -> (.1 + .2) / 2 + (.01 + .04) / 2.
    w = torch.tensor([[1.0, 0.0]])
    assert keypoint_loss(pred, target, w).item() == pytest.approx(0.15 + 0.025)
    # Shifted target: d = pred - target.
    t2 = torch.tensor([[[0.1, 0.0], [0.0, 0.0]]])
    assert keypoint_loss(pred, t2).item() == pytest.approx((0.2 + 0.3) / 4 + (0.04 + 0.09) / 4)
    assert keypoint_loss(pred, target, torch.zeros(1, 2)).item() == 0.0


def test_keypoint_loss_takes_each_samples_closest_symmetric_target():
    from synthgen.trainers.data import symmetric_keypoints_2d

    # An eggbox-like object (180 deg about z) seen by a 64 px crop camera.
    rng = np.random.default_rng(0)
    X = rng.uniform(-40, 40, (2, 7, 3))
    K = np.array([[90.0, 0, 31.5], [0, 90.0, 31.5], [0, 0, 1]])
    R = np.stack([rotation_about_axis([0.3, 1, 0.2], 0.7), rotation_about_axis([1, 0, 0], 2.0)])
    t = np.array([[3.0, -2.0, 400.0], [0.0, 5.0, 450.0]])
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    uv = np.stack([project(X[b], K, R[b], t[b]) for b in range(2)])
    uv_flip = np.stack([project(X[b] @ flip[:3, :3].T, K, R[b], t[b]) for b in range(2)])
    sym = torch.tensor(np.stack([np.eye(4), flip]))[None].repeat(2, 1, 1, 1)  # (B, S=2, 4, 4)
    f64 = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    cand = symmetric_keypoints_2d(f64(X), f64(uv), f64(K)[None].repeat(2, 1, 1), f64(R), f64(t), sym)
    assert cand.shape == (2, 2, 7, 2)
    assert torch.equal(cand[:, 0], f64(uv)) and torch.allclose(cand[:, 1], f64(uv_flip), atol=1e-9)
    # Sample 0 predicts the GT keypoints, sample 1 the flipped ones: both are right.
    pred = pixels_to_normalized(torch.stack([f64(uv[0]), f64(uv_flip[1])]), 64, 64)
    target = pixels_to_normalized(cand, 64, 64)
    assert keypoint_loss(pred, target).item() == pytest.approx(0.0, abs=1e-12)
    assert keypoint_loss(pred, target[:, 0]).item() > 0.01  # against the GT alone sample 1 is wrong
    assert keypoint_loss(pred, target[:, :1]).item() == pytest.approx(keypoint_loss(pred, target[:, 0]).item())


def test_normalised_coordinates_span_the_crop():
    uv = torch.tensor([[-0.5, -0.5], [63.5, 31.5], [127.5, 63.5]])
    xy = pixels_to_normalized(uv, 64, 128)
    assert torch.allclose(xy, torch.tensor([[-0.5, -0.5], [0.0, 0.0], [0.5, 0.5]]))
    assert torch.allclose(normalized_to_pixels(xy, 64, 128), uv)


def test_regressor_output_shape_and_object_heads():
    net = KeypointRegressor([3, 7], n_keypoints=19, width_mult=0.35).eval()
    x = torch.randn(2, 3, 64, 64)
    out = net(x, net.slots(torch.tensor([7, 3])))
    assert out.shape == (2, 19, 2)
    full = net.head(torch.nn.functional.adaptive_avg_pool2d(net.backbone(x), 1).flatten(1)).view(2, 2, 19, 2)
    assert torch.allclose(out[0], full[0, 1]) and torch.allclose(out[1], full[1, 0])
    with pytest.raises(KeyError):
        net.slots(torch.tensor([5]))


# ================================================================================ schedule (no bpy)


def test_lr_schedule_warmup_and_half_decay_per_chapter():
    cfg = _cfg()
    plan = curriculum_plan(cfg)
    assert [(c.name, c.start, c.epochs, c.cfg.lr, c.cfg.batch_size) for c in plan] == [
        ("ch1", 0, 60, 0.001, 16), ("ch2", 60, 80, 0.006, 32), ("ch3", 140, 60, 0.001, 32)]

    def lr(global_epoch: float) -> float:
        ch, ce = locate_epoch(plan, int(global_epoch))
        return chapter_lr(ch.cfg.lr, ch.epochs, ce + (global_epoch - int(global_epoch)))

    # Chapter 1: warm-up 0.1 lr -> lr over epoch 0, then 0.001 * 0.5 ** ((p - 1) / 59).
    assert lr(0) == pytest.approx(1e-4)
    assert lr(0.5) == pytest.approx(0.00055)
    assert lr(1) == pytest.approx(0.001)
    assert lr(30.5) == pytest.approx(0.001 * math.sqrt(0.5))  # half-way through the decay
    assert lr(59.5) == pytest.approx(0.001 * 0.5 ** (58.5 / 59))
    assert chapter_lr(0.001, 60, 60) == pytest.approx(0.0005)  # half at the chapter's end
    # Chapter 2 restarts: warm-up from 0.1 * 0.006, half-way at 1 + 79 / 2 = 40.5.
    assert locate_epoch(plan, 60)[0].name == "ch2" and locate_epoch(plan, 60)[1] == 0
    assert lr(60) == pytest.approx(6e-4)
    assert lr(60.25) == pytest.approx(0.006 * (0.1 + 0.9 * 0.25))
    assert lr(61) == pytest.approx(0.006)
    assert lr(100.5) == pytest.approx(0.006 * math.sqrt(0.5))
    assert chapter_lr(0.006, 80, 80) == pytest.approx(0.003)
    # Chapter 3.
    assert locate_epoch(plan, 139)[0].name == "ch2" and locate_epoch(plan, 140)[0].name == "ch3"
    assert lr(140) == pytest.approx(1e-4)
    assert lr(141) == pytest.approx(0.001)
    assert lr(199) == pytest.approx(0.001 * 0.5 ** (58 / 59))
    with pytest.raises(IndexError):
        locate_epoch(plan, 200)
    # Overrides and the mixed ablation (same total epochs, one warm-up, one decay).
    short = curriculum_plan(_cfg("chapters.ch1.epochs=2", "chapters.ch2.epochs=0", "chapters.ch3.epochs=3"))
    assert [(c.name, c.start, c.epochs) for c in short] == [("ch1", 0, 2), ("ch3", 2, 3)]
    mixed = curriculum_plan(_cfg("curriculum=mixed"))
    assert [(c.name, c.start, c.epochs, c.cfg.lr) for c in mixed] == [("mixed", 0, 200, 0.001)]
    assert chapter_lr(0.001, 200, 200) == pytest.approx(0.0005)


# ====================================================================== batch composition (no bpy)


class _Fake(Dataset):
    def __init__(self, n, source):
        self.n, self.source = n, source

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"source": torch.tensor(self.source), "local": torch.tensor(i)}


def test_default_chapter_layouts():
    cfg = _cfg()
    l1 = batch_layout(cfg.chapters.ch1.batch_size, cfg.chapters.ch1.ch1_fraction)
    assert (l1.batch_size, l1.n_ch1, l1.n_ch2, l1.count("plain")) == (16, 16, 0, 16)
    c2, c3 = cfg.chapters.ch2, cfg.chapters.ch3
    l2 = batch_layout(c2.batch_size, c2.ch1_fraction, c2.mask_fraction, c2.saliency_fraction, c2.group_fraction)
    assert (l2.batch_size, l2.n_ch1, l2.n_ch2, l2.count("plain")) == (32, 16, 16, 32)
    l3 = batch_layout(c3.batch_size, c3.ch1_fraction, c3.mask_fraction, c3.saliency_fraction, c3.group_fraction)
    assert [l3.count(r) for r in ("mask", "saliency", "plain", "group")] == [11, 11, 0, 10]
    assert (l3.n_ch1, l3.n_ch2) == (11, 11)
    nog = l3.without_groups(0.5)
    assert nog.n_group == 0 and nog.count("plain") == 10 and (nog.n_ch1, nog.n_ch2) == (16, 16)


def test_chapter2_batches_are_half_chapter1_half_chapter2():
    ds1, ds2 = _Fake(40, 1), _Fake(50, 2)
    layout = batch_layout(32, ch1_fraction=0.5)
    sampler = ChapterBatchSampler(layout, (len(ds1), len(ds2)), seed=0, epoch=0)
    assert len(sampler) == math.ceil(50 / 16)  # one pass over the source with the most batches
    loader = DataLoader(ConcatDataset([ds1, ds2]), batch_sampler=sampler)
    seen = set()
    for batch in loader:
        assert len(batch["source"]) == 32
        assert int((batch["source"] == 1).sum()) == 16 and int((batch["source"] == 2).sum()) == 16
        seen.update(batch["local"][batch["source"] == 2].tolist())
    assert seen == set(range(50))  # without replacement: every chapter-2 sample once per pass
    # Deterministic per (seed, epoch); another epoch reshuffles.
    assert list(ChapterBatchSampler(layout, (40, 50), seed=0, epoch=0)) == list(sampler)
    assert list(ChapterBatchSampler(layout, (40, 50), seed=0, epoch=1)) != list(sampler)
    # min_steps_per_epoch: a small set gives at least that many batches (its streams cycle); a large one its pass.
    assert len(ChapterBatchSampler(layout, (40, 50), seed=0, epoch=0, min_batches=9)) == 9
    assert len(list(ChapterBatchSampler(layout, (40, 50), seed=0, epoch=0, min_batches=9))) == 9
    assert len(ChapterBatchSampler(layout, (40, 50), seed=0, epoch=0, min_batches=2)) == len(sampler)


def test_chapter3_batches_are_thirds():
    layout = batch_layout(30, 0.5, 1 / 3, 1 / 3, 1 / 3)
    assert [layout.count(r) for r in ("mask", "saliency", "plain", "group")] == [10, 10, 0, 10]
    pool = [[60, 61, 62], [70, 71, 72]]
    sampler = ChapterBatchSampler(layout, (40, 50), n_batches=5, seed=3, epoch=2, group_pool=pool)
    members = {i for g in pool for i in g}
    batches = list(sampler)
    assert len(batches) == 5
    for b in batches:
        assert len(b) == 30
        roles = layout.roles
        grp = [i for i, r in zip(b, roles) if r == "group"]
        rest = [i for i, r in zip(b, roles) if r != "group"]
        assert len(grp) == 10 and set(grp) <= members
        assert sum(i < 40 for i in rest) == 10 and sum(40 <= i < 90 for i in rest) == 10
        assert [r for r in roles[:20]] == ["mask"] * 10 + ["saliency"] * 10
    with pytest.raises(ValueError):
        ChapterBatchSampler(layout, (40, 50), group_pool=[])
    with pytest.raises(ValueError):
        ChapterBatchSampler(batch_layout(8, 0.5), (40, 0))


# =========================================================================== hard samples (no bpy)


def test_saliency_occluder_sits_on_the_gradient_peak():
    H = W = 64
    yy, xx = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    peaks = [(40, 20), (10, 50)]  # (x, y) per sample
    wmap = torch.stack([torch.exp(-((xx - px) ** 2 + (yy - py) ** 2) / (2 * 3.0 ** 2)) for px, py in peaks])
    wmap = wmap[:, None].expand(2, 3, H, W)

    def forward(x):  # every keypoint coordinate = sum(x * w): d loss / d x is proportional to w
        return (x * wmap).sum((1, 2, 3)).view(-1, 1, 1).expand(-1, 19, 2)

    gen = torch.Generator().manual_seed(0)
    images = torch.randn(2, 3, H, W, generator=gen)
    before = images.clone()
    target = torch.zeros(2, 19, 2)
    kp = torch.stack([torch.tensor([[5.0, 10.0], [35.0, 30.0]]).repeat(10, 1)[:19]] * 2)  # keypoint box 30 x 20
    out, centres, boxes = saliency_occlude(forward, images, target, kp, n_keypoints=4, size_frac=0.3, blur_px=5,
                                           generator=gen)
    assert torch.equal(images, before)  # input untouched
    assert centres.tolist() == [[40.0, 20.0], [10.0, 50.0]]
    for b, (px, py) in enumerate(peaks):
        changed = (out[b] != images[b]).any(0)
        ys, xs = torch.nonzero(changed, as_tuple=True)
        assert xs.float().mean().item() == pytest.approx(px, abs=0.6)
        assert ys.float().mean().item() == pytest.approx(py, abs=0.6)
        assert int(xs.max() - xs.min() + 1) == 9 and int(ys.max() - ys.min() + 1) == 6  # 0.3 x (30, 20)
        x0, y0, x1, y1 = boxes[b]
        assert changed.sum().item() == (x1 - x0) * (y1 - y0)
        assert torch.allclose(out[b][:, y0:y1, x0:x1], out[b][:, y0, x0][:, None, None].expand(3, y1 - y0, x1 - x0))


def test_keypoint_masking_covers_chosen_keypoints():
    gen = torch.Generator().manual_seed(1)
    images = torch.randn(3, 3, 64, 64, generator=gen)
    kp = torch.rand(3, 19, 2, generator=gen) * 40 + 12
    out, chosen = mask_keypoint_patches(images, kp, n_keypoints=3, size_frac=0.15, generator=gen)
    for b in range(3):
        assert len(set(chosen[b])) == 3
        for k in chosen[b]:
            u, v = (int(round(float(c))) for c in kp[b, k])
            assert not torch.equal(out[b, :, v, u], images[b, :, v, u])
    w = random_keypoint_weights(4, 19, 3, gen)
    assert (w == 0).sum(1).tolist() == [3, 3, 3, 3]


def test_train_step_updates_and_roles():
    cfg = _cfg()
    net = KeypointRegressor([1], 19, width_mult=0.35)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    batch = {"image": torch.randn(6, 3, 64, 64, generator=gen),
             "keypoints_2d": torch.rand(6, 19, 2, generator=gen) * 50 + 7,
             "obj_id": torch.ones(6, dtype=torch.int64)}
    w0 = net.head.weight.detach().clone()
    loss = train_step(net, opt, batch, ["mask"] * 2 + ["saliency"] * 2 + ["group"] * 2, cfg, torch.device("cpu"), gen)
    assert math.isfinite(loss) and not torch.equal(w0, net.head.weight) and net.training


# ============================================================================ pose groups (no bpy)


def _pose(rng):
    axis = rng.normal(size=3)
    return rotation_about_axis(axis / np.linalg.norm(axis), rng.uniform(0, np.pi)), np.array([10.0, -20.0, 600.0])


def _group(rng, est_fn):
    """Three members: member k's GT is member 0's pose with a small model-frame motion (as rendered)."""
    R0, t0 = _pose(rng)
    members = []
    for k in range(3):
        if k == 0:
            Rm, tm = np.eye(3), np.zeros(3)
        else:
            a = rng.normal(size=3)
            Rm = rotation_about_axis(a / np.linalg.norm(a), np.radians(rng.uniform(1, 3)))
            tm = rng.uniform(-20, 20, 3)
        R_gt, t_gt = R0 @ Rm, R0 @ tm + t0
        R_est, t_est = est_fn(k, R_gt, t_gt)
        members.append({"R_est": R_est, "t_est": t_est, "R_gt": R_gt, "t_gt": t_gt})
    return members


def test_pose_group_selector_picks_groups_above_4cm_4deg():
    rng = np.random.default_rng(0)
    rot = lambda deg: rotation_about_axis([0.0, 0.0, 1.0], np.radians(deg))  # noqa: E731
    RE, tE = rotation_about_axis([1.0, 0.0, 0.0], np.radians(20)), np.array([5.0, 0.0, 30.0])
    groups = {
        0: _group(rng, lambda k, R, t: (R, t)),  # exact
        1: _group(rng, lambda k, R, t: (rot(10) @ R, t) if k == 1 else (R, t)),  # pairs 10, 0, 10 -> mean 6.7 deg
        2: _group(rng, lambda k, R, t: (rot(5) @ R, t) if k == 1 else (R, t)),  # mean 3.3 deg, max 5
        3: _group(rng, lambda k, R, t: (R, t + [0, 70.0, 0]) if k == 2 else (R, t)),  # mean 46.7 mm
        4: _group(rng, lambda k, R, t: (R, t + [0, 50.0, 0]) if k == 2 else (R, t)),  # mean 33.3 mm, max 50
        5: _group(rng, lambda k, R, t: (RE @ R, RE @ t + tE)),  # consistently wrong by 20 deg: no disagreement
        6: _group(rng, lambda k, R, t: (None, None) if k == 0 else (R, t)),  # PnP failed
    }
    sel, dis = select_inconsistent_groups(groups, 4.0, 40.0)
    assert sel == [1, 3, 6]
    assert dis[0][0] == pytest.approx(0.0, abs=1e-5) and dis[0][1] == pytest.approx(0.0, abs=1e-6)
    assert dis[1][0] == pytest.approx(20 / 3, abs=1e-6) and dis[1][1] < 10.0
    assert dis[3][0] == pytest.approx(0.0, abs=1e-5) and dis[3][1] == pytest.approx(140 / 3, abs=1e-6)
    assert dis[5][0] == pytest.approx(0.0, abs=1e-5) and dis[5][1] == pytest.approx(0.0, abs=1e-6)
    assert dis[6] == (math.inf, math.inf)
    assert select_inconsistent_groups(groups, 4.0, 40.0, reduce="max")[0] == [1, 2, 3, 4, 6]
    assert select_inconsistent_groups(groups, 4.0, 40.0, criterion="error")[0] == [5, 6]
    assert group_disagreement(groups[5], criterion="error")[0] == pytest.approx(20.0, abs=1e-6)


# ================================================================================= EPnP (no bpy)


def test_epnp_from_perfect_predicted_keypoints_recovers_the_pose():
    rng = np.random.default_rng(4)
    kp3d = np.concatenate([rng.uniform(-40, 40, (18, 3)), np.zeros((1, 3))])  # 18 vertices + centre, mm
    K = np.array([[120.0, 0.0, 31.5], [0.0, 121.0, 31.8], [0.0, 0.0, 1.0]])  # a 64 x 64 crop
    R = rotation_about_axis([0.3, -0.5, 0.8] / np.linalg.norm([0.3, -0.5, 0.8]), 1.1)
    t = np.array([12.0, -8.0, 420.0])
    uv = project(kp3d, K, R, t)
    # What the network would output (float32 normalised coordinates), then back to crop pixels.
    xy = pixels_to_normalized(torch.tensor(uv, dtype=torch.float32), 64, 64)
    px = normalized_to_pixels(xy, 64, 64)[None]
    bad = torch.full_like(px, float("nan"))
    poses = poses_from_keypoints(torch.cat([px, bad]), torch.tensor(np.stack([kp3d, kp3d])),
                                 torch.tensor(np.stack([K, K])), PnPSection(method="epnp", ransac=True))
    R_est, t_est = poses[0]
    from synthgen.pose.metrics import re, te

    assert re(R_est, R) < 0.01 and te(t_est, t) < 0.1
    assert poses[1] is None


# ==================================================================================== CLI (no bpy)


def test_help_and_config_errors(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "chapters.ch1.epochs" in text and "curriculum" in text and "data_ch2" in text
    with pytest.raises(SystemExit) as exc:
        main(["data=x", "chapters.ch1.epoch=3"])
    assert exc.value.code == 2
    assert "chapters.ch1.epochs" in capsys.readouterr().err
    assert main(["eval", "data=x"]) == 2  # eval.crops=detected needs detector=PATH
    assert "detector=PATH" in capsys.readouterr().err
    assert main(["data=x", "eval.crops=gt_box"]) == 2
    assert "eval.crops must be one of ['detected', 'gt_oracle']" in capsys.readouterr().err


# ========================================================================================== bpy


@pytest.fixture(scope="module")
def group_dataset(tmp_path_factory, tiny_dataset):
    """6 images in pose groups of 3, 3 per shard: shard 0 (one group) trains, shard 1 is held out.

    Depends on ``tiny_dataset`` so that the session's label cache is filled first (and reused here).
    """
    out = tmp_path_factory.mktemp("groups") / "ds"
    result = run_cli("render", "recipe=linemod", *tiny_overrides(out, "num_images=6", "pose_groups.size=3",
                                                                  "frames_per_shard=3"))
    assert result.returncode == 0, result.stderr
    return out


@pytest.mark.bpy
def test_chapters_1_2_3_run_and_resume(group_dataset, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = [f"data={group_dataset}", f"data_ch2={tiny_dataset}", f"out={out}", *FAST,
            "chapters.ch1.epochs=1", "chapters.ch2.epochs=1", "chapters.ch3.epochs=1"]
    assert main(args) == 0
    rows = _rows(out / "log.csv")
    assert [(r["epoch"], r["chapter"], r["chapter_epoch"]) for r in rows] == [("0", "ch1", "0"), ("1", "ch2", "0"),
                                                                          ("2", "ch3", "0")]
    # Each chapter starts its warm-up at 0.1 x its lr.
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-4, 6e-4, 1e-4])
    assert rows[2]["n_mined"].endswith("/1")  # the one training pose group was evaluated
    assert all(math.isfinite(float(r["loss"])) and r["val_median_re_deg"] != "" for r in rows)
    header = (out / "curriculum-gt-oracle_ds-train-pbr.csv").read_text().splitlines()
    assert header[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(header) <= 1 + 5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 5  # held out: 3 (group shard 1) + 2 (tiny shard 1)
    for key in ("add_s_0.10", "proj_5px", "median_re_deg", "median_te_mm", "per_object"):
        assert key in summary
    assert "curriculum (GT-oracle crops): 5 instances" in capsys.readouterr().out
    log = (out / "train.log").read_text()
    assert "data_ch2 not given" not in log
    # Resume: one more chapter-3 epoch continues from the checkpoint, chapter included.
    assert main([*args[:-1], "chapters.ch3.epochs=2"]) == 0
    rows = _rows(out / "log.csv")
    assert [(r["epoch"], r["chapter"], r["chapter_epoch"]) for r in rows][-2:] == [("2", "ch3", "0"), ("3", "ch3", "1")]
    assert "resuming after epoch 2 (ch3 epoch 0): continuing with ch3 epoch 1 of 2" in (out / "train.log").read_text()
    assert float(rows[-1]["lr"]) == pytest.approx(chapter_lr(0.001, 2, 1))


@pytest.mark.bpy
def test_mixed_curriculum_without_data_ch2_says_so(group_dataset, tmp_path):
    out = tmp_path / "mixed"
    assert main([f"data={group_dataset}", f"out={out}", "curriculum=mixed", *FAST, "chapters.ch1.epochs=1",
                 "chapters.ch2.epochs=0", "chapters.ch3.epochs=1"]) == 0
    rows = _rows(out / "log.csv")
    assert [(r["chapter"], r["chapter_epoch"]) for r in rows] == [("mixed", "0"), ("mixed", "1")]
    log = (out / "train.log").read_text()
    assert "mixed: data_ch2 not given" in log and "stronger keypoint occlusion" in log
    assert (out / "curriculum-gt-oracle_ds-train-pbr.csv").is_file()


@pytest.mark.bpy
def test_loss_falls_when_overfitting_four_images(tiny_dataset):
    torch.manual_seed(0)
    ds = BopShards(tiny_dataset, shards=[0], image_size=64, keypoint_set="random18")
    assert len(ds) == 4
    batch = {k: torch.stack([ds[i][k] for i in range(4)]) for k in ("image", "keypoints_2d", "obj_id")}
    cfg = _cfg("model.dropout=0.0")
    net = KeypointRegressor(sorted({int(o) for o in batch["obj_id"]}), 19, width_mult=0.35, dropout=0.0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = [train_step(net, opt, batch, ["plain"] * 4, cfg, torch.device("cpu")) for _ in range(50)]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3]), losses


@pytest.fixture(scope="module")
def trained_run(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("curriculum") / "run"
    assert main([f"data={tiny_dataset}", f"out={out}", *FAST, "chapters.ch1.epochs=1", "chapters.ch2.epochs=0",
                 "chapters.ch3.epochs=0"]) == 0
    return out


@pytest.mark.bpy
def test_eval_submode_writes_results(trained_run, tiny_dataset, tmp_path, capsys):
    ckpt = trained_run / "checkpoints" / "last.pt"
    assert ckpt.is_file()
    out = tmp_path / "eval"
    assert main(["eval", f"data={tiny_dataset}", f"checkpoint={ckpt}", f"out={out}", "workers=0",
                 "progress=false"]) == 2  # the default, detected crops, needs detector=PATH
    assert "detector=PATH" in capsys.readouterr().err
    assert main(["eval", f"data={tiny_dataset}", f"checkpoint={ckpt}", f"out={out}", "workers=0",
                 "progress=false", "eval.crops=gt_oracle"]) == 0
    lines = (out / "curriculum-gt-oracle_ds-train-pbr.csv").read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    for line in lines[1:]:
        scene, im, obj, score, R, t, tm = line.split(",")
        assert int(scene) == 1 and len(R.split()) == 9 and len(t.split()) == 3 and float(tm) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 2 and summary["shards"] == {str(tiny_dataset): [1]} and summary["epoch"] == 0
    assert "curriculum (GT-oracle crops): 2 instances" in capsys.readouterr().out
    # Every shard of a separate test set.
    assert main(["eval", f"data={tiny_dataset}", f"checkpoint={ckpt}", f"out={out}", "eval.shards=[0,1]",
                 "workers=0", "progress=false", "eval.crops=gt_oracle"]) == 0
    assert json.loads((out / "summary.json").read_text())["n"] == 6


def test_box_jitter_keys_reach_the_crop_augmentation():
    from synthgen.trainers.curriculum import _augment_for

    plain = _augment_for(_cfg(), 1.0)
    assert (plain.box_shift, plain.box_scale) == (0.0, 0.0)  # GT-box crops unless asked for
    jittered = _augment_for(_cfg("augment.box_shift=0.05", "augment.box_scale=0.1"), 1.0)
    assert (jittered.box_shift, jittered.box_scale) == (0.05, 0.1)
