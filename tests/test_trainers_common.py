"""Tests of the shared trainer code: trainers.data (BopShards, augmentation, loader), trainers.mobilenetv2
and trainers.common (config, device, checkpoints, CSV log, shard split, seeding)."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from synthgen.dataset import bop_io
from synthgen.trainers.common import (
    Checkpointer,
    CsvLog,
    checkpoint_safe,
    load_checkpoint,
    seed_everything,
    select_device,
    split_frames,
    split_shards,
)
from synthgen.trainers.config import load_train_config
from synthgen.trainers.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    AugmentConfig,
    BopShards,
    ShardSet,
    crop_affine,
    denormalize,
    jitter_box,
    letterbox_affine,
    make_loader,
    project,
)
from synthgen.trainers.mobilenetv2 import MobileNetV2, load_torchvision_weights


# ============================================================================ MobileNetV2 (no bpy)

# Paper Table 2 (Sandler et al. 2018): expansion t, channels c, repeats n, first stride s.
PAPER_TABLE = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)]


def _divisible(v, d=8):
    new = max(d, int(v + d / 2) // d * d)
    return new + d if new < 0.9 * v else new


def _bn(prefix, c):
    return [(f"{prefix}.weight", (c,)), (f"{prefix}.bias", (c,)), (f"{prefix}.running_mean", (c,)),
            (f"{prefix}.running_var", (c,)), (f"{prefix}.num_batches_tracked", ())]


def torchvision_keys(width=1.0, num_classes=None):
    """torchvision.models.mobilenet_v2's state-dict (name, shape) list, derived from the paper table."""
    keys = []
    c_in = _divisible(32 * width)
    keys += [("features.0.0.weight", (c_in, 3, 3, 3))] + _bn("features.0.1", c_in)
    idx = 1
    for t, c, n, _s in PAPER_TABLE:
        c_out = _divisible(c * width)
        for _ in range(n):
            p = f"features.{idx}.conv"
            hidden = int(round(c_in * t))
            j = 0
            if t != 1:
                keys += [(f"{p}.0.0.weight", (hidden, c_in, 1, 1))] + _bn(f"{p}.0.1", hidden)
                j = 1
            keys += [(f"{p}.{j}.0.weight", (hidden, 1, 3, 3))] + _bn(f"{p}.{j}.1", hidden)
            keys += [(f"{p}.{j + 1}.weight", (c_out, hidden, 1, 1))] + _bn(f"{p}.{j + 2}", c_out)
            c_in = c_out
            idx += 1
    last = _divisible(1280 * max(1.0, width))
    keys += [(f"features.{idx}.0.weight", (last, c_in, 1, 1))] + _bn(f"features.{idx}.1", last)
    if num_classes:
        keys += [("classifier.1.weight", (num_classes, last)), ("classifier.1.bias", (num_classes,))]
    return keys


@pytest.mark.parametrize("width,num_classes", [(1.0, 1000), (1.0, None), (0.5, 10), (1.4, None)])
def test_mobilenetv2_state_dict_matches_torchvision_names_and_shapes(width, num_classes):
    model = MobileNetV2(width_mult=width, num_classes=num_classes)
    got = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert got == torchvision_keys(width, num_classes)
    if width == 1.0 and num_classes == 1000:
        assert len(got) == 314 and sum(v.numel() for v in model.parameters()) == 3_504_872


@pytest.mark.parametrize("os_,size,expected", [
    (32, 128, {"s2": 64, "s4": 32, "s8": 16, "s16": 8, "out": 4}),
    (16, 128, {"s2": 64, "s4": 32, "s8": 16, "s16": 8, "out": 8}),
    (8, 128, {"s2": 64, "s4": 32, "s8": 16, "s16": 16, "out": 16}),
    (32, 100, {"s2": 50, "s4": 25, "s8": 13, "s16": 7, "out": 4}),
    (8, 100, {"s2": 50, "s4": 25, "s8": 13, "s16": 13, "out": 13}),
])
def test_mobilenetv2_output_strides(os_, size, expected):
    model = MobileNetV2(output_stride=os_).eval()
    with torch.no_grad():
        feats = model.forward_features(torch.zeros(1, 3, size, size))
    assert {k: v.shape[-1] for k, v in feats.items()} == expected
    assert {k: v.shape[1] for k, v in feats.items()} == model.out_channels == \
        {"s2": 16, "s4": 24, "s8": 32, "s16": 96, "out": 1280}
    assert model.strides["out"] == os_
    assert model(torch.zeros(1, 3, size, size)).shape == (1, 1280, expected["out"], expected["out"])


def test_mobilenetv2_classifier_and_bad_args():
    assert MobileNetV2(num_classes=7)(torch.zeros(2, 3, 64, 64)).shape == (2, 7)
    with pytest.raises(ValueError, match="output_stride"):
        MobileNetV2(output_stride=4)


def test_load_torchvision_weights_round_trip(tmp_path):
    torch.manual_seed(0)
    src = MobileNetV2(num_classes=1000)
    for m in src.modules():  # non-trivial BN statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    path = tmp_path / "mobilenet_v2.pth"
    torch.save(src.state_dict(), path)

    same = MobileNetV2(num_classes=1000)
    assert load_torchvision_weights(same, path) == ([], [])
    for k, v in src.state_dict().items():
        assert torch.equal(v, same.state_dict()[k]), k
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(src.eval()(x), same.eval()(x))

    backbone = MobileNetV2(output_stride=8)  # no classifier: ignored, reported nowhere
    assert load_torchvision_weights(backbone, path) == ([], [])
    assert torch.equal(backbone.features[18][0].weight, src.features[18][0].weight)

    other = MobileNetV2(num_classes=5)  # another head: file's classifier ignored, ours is missing
    missing, unexpected = load_torchvision_weights(other, path)
    assert sorted(missing) == ["classifier.1.bias", "classifier.1.weight"] and unexpected == []

    torch.save({"state_dict": {"module." + k: v for k, v in src.state_dict().items()}}, tmp_path / "wrapped.pth")
    assert load_torchvision_weights(MobileNetV2(), tmp_path / "wrapped.pth") == ([], [])

    with pytest.raises(ValueError, match="shape mismatch"):
        load_torchvision_weights(MobileNetV2(width_mult=0.5), path)
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        load_torchvision_weights(MobileNetV2(), tmp_path / "absent.pth")


# ================================================================================= common (no bpy)


@dataclass
class _Data:
    root: str = "out/lm"
    shards: list = field(default_factory=lambda: [0, 1])
    image_size: int = 128


@dataclass
class _Schema:
    """A test trainer."""

    lr: float = 5e-4
    epochs: int = 100
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    data: _Data = field(default_factory=_Data)


def _config_error(capsys, argv, **kw) -> str:
    with pytest.raises(SystemExit) as exc:
        load_train_config(_Schema, argv, **kw)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_config_files_and_overrides(tmp_path):
    cfg = load_train_config(_Schema, [])
    assert cfg.lr == 5e-4 and cfg.data.shards == [0, 1]
    (tmp_path / "base.yaml").write_text("epochs: 7\ndata: {root: a}\n")
    (tmp_path / "run.yaml").write_text("extends: base.yaml\nepochs: 9\nlr: 0.01\n")
    cfg = load_train_config(_Schema, [f"config={tmp_path / 'run.yaml'}", "lr=0.1", "data.shards=[3]", "--data.image_size=64"])
    assert (cfg.epochs, cfg.lr, cfg.data.root, cfg.data.shards, cfg.data.image_size) == (9, 0.1, "a", [3], 64)
    cfg = load_train_config(_Schema, [f"config={tmp_path / 'base.yaml'}", "epochs=3"])
    assert (cfg.epochs, cfg.lr) == (3, 5e-4)


def test_config_errors_print_one_line_and_exit_2(capsys, tmp_path):
    assert _config_error(capsys, ["lrr=0.1"]) == "error: unknown key 'lrr' (did you mean 'lr'?)"
    assert _config_error(capsys, ["data.imagesize=3"]) == "error: unknown key 'data.imagesize' (did you mean 'data.image_size'?)"
    assert _config_error(capsys, ["epochs=abc"]).startswith("error: bad value for 'epochs'")
    assert "expected key=value" in _config_error(capsys, ["epochs"])
    assert "is a section" in _config_error(capsys, ["data=3"])
    (tmp_path / "bad.yaml").write_text("data: {image_siz: 3}\n")
    line = _config_error(capsys, [f"config={tmp_path / 'bad.yaml'}"])
    assert line.startswith("error: unknown key 'data.image_siz' (did you mean 'data.image_size'?)")
    assert "not found" in _config_error(capsys, [f"config={tmp_path / 'absent.yaml'}"])


def test_config_help_lists_every_key_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exc:
        load_train_config(_Schema, ["lr=1", "--help"], prog="mytrainer")
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: mytrainer")
    assert "A test trainer." in out
    for key, default in [("lr", "0.0005"), ("epochs", "100"), ("device", "auto"), ("data.root", "out/lm"),
                         ("data.shards", "[0, 1]"), ("data.image_size", "128")]:
        assert any(line.split("=")[0].strip() == key and default in line for line in out.splitlines()), key
    assert "auto, cpu or cuda" in out
    with pytest.raises(SystemExit) as exc:
        load_train_config(_Schema, ["-h"])
    assert exc.value.code == 0


def test_select_device_and_seed_everything():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert select_device().type == expected and select_device("auto").type == expected
    assert select_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA is not available"):
            select_device("cuda")
    seed_everything(3)
    a = (np.random.rand(), torch.rand(2))
    seed_everything(3)
    b = (np.random.rand(), torch.rand(2))
    assert a[0] == b[0] and torch.equal(a[1], b[1])


def test_checkpointer_save_and_resume(tmp_path):
    ckpt = Checkpointer(tmp_path / "ck")
    assert ckpt.load_latest() is None
    net = torch.nn.Linear(2, 2)
    for epoch in range(3):
        ckpt.save({"model": net.state_dict(), "note": f"e{epoch}"}, epoch)
    assert ckpt.epochs() == [0, 1, 2] and (tmp_path / "ck" / "last.pt").is_file()
    assert not list((tmp_path / "ck").glob("*.tmp"))
    state = Checkpointer(tmp_path / "ck").load_latest()  # a fresh process resumes
    assert state["epoch"] == 2 and state["note"] == "e2"
    assert torch.equal(state["model"]["weight"], net.weight.detach())
    assert ckpt.load(1)["note"] == "e1"
    (tmp_path / "ck" / "last.pt").write_bytes(b"truncated")  # damaged: falls back to the newest epoch file
    assert ckpt.load_latest()["epoch"] == 2
    keep = Checkpointer(tmp_path / "k2", keep=2)
    for epoch in range(4):
        keep.save({"x": epoch}, epoch)
    assert keep.epochs() == [2, 3] and keep.load_latest()["x"] == 3


def test_checkpoints_load_with_weights_only_and_resume_exactly(tmp_path):
    from omegaconf import OmegaConf

    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    x, y = torch.randn(8, 3), torch.randn(8, 2)

    def step():
        opt.zero_grad()
        torch.nn.functional.mse_loss(net(x), y).backward()
        opt.step()

    for _ in range(2):
        step()
    meta = {"K": np.eye(3), "diameter": np.float32(102.5), "n": np.int64(13), "aug": AugmentConfig(),
            "cfg": OmegaConf.create({"lr": 0.01, "ids": [1, 6]}), "root": tmp_path, "objs": {6, 1},
            "tables": {1: [[0.0, 1.0, 2.0]]}}
    ckpt = Checkpointer(tmp_path / "ck")
    ckpt.save({"model": net.state_dict(), "optim": opt.state_dict(), "meta": meta}, 1)
    # Before: numpy arrays / dataclasses / OmegaConf nodes made torch.load(weights_only=True) refuse the file.
    state = torch.load(ckpt.last_path, map_location="cpu", weights_only=True)
    m = state["meta"]
    assert torch.equal(m["K"], torch.eye(3, dtype=torch.float64)) and m["diameter"] == 102.5 and m["n"] == 13
    assert m["aug"]["occlusion_prob"] == AugmentConfig().occlusion_prob and m["cfg"] == {"lr": 0.01, "ids": [1, 6]}
    assert m["root"] == str(tmp_path) and m["objs"] == [1, 6] and m["tables"] == {1: [[0.0, 1.0, 2.0]]}
    assert load_checkpoint(ckpt.last_path)["epoch"] == 1 and ckpt.load_latest()["epoch"] == 1
    # Resume: two more steps from the checkpoint equal four uninterrupted steps.
    for _ in range(2):
        step()
    expected = [p.detach().clone() for p in net.parameters()]
    net2 = torch.nn.Linear(3, 2)
    net2.load_state_dict(state["model"])
    opt2 = torch.optim.Adam(net2.parameters(), lr=0.01)
    opt2.load_state_dict(state["optim"])
    net, opt = net2, opt2
    for _ in range(2):
        step()
    assert all(torch.allclose(a, b, atol=1e-7) for a, b in zip(net2.parameters(), expected))
    with pytest.raises(TypeError, match="object"):
        checkpoint_safe({"bad": object()})


def test_csvlog_appends_and_resumes(tmp_path):
    path = tmp_path / "logs" / "log.csv"
    log = CsvLog(path, ["epoch", "loss", "acc"])
    log.log({"epoch": 0, "loss": 0.5}, acc=np.float32(0.25))
    log.append(epoch=1, loss=torch.tensor(0.25), acc=0.5)
    log2 = CsvLog(path, ["epoch", "loss", "acc"])  # resumed run: no second header
    log2.log(epoch=2, loss=0.125, acc=0.75)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["epoch", "loss", "acc"] and len(rows) == 4
    assert [r[0] for r in rows[1:]] == ["0", "1", "2"] and rows[1][2] == "0.25"
    assert log2.drop_after(0) == 2 and [r["epoch"] for r in log2.rows()] == ["0"]
    with pytest.raises(ValueError, match="header"):
        CsvLog(path, ["epoch", "other"])
    with pytest.raises(ValueError, match="unknown column"):
        log2.log(bogus=1)


def test_split_shards(tmp_path):
    for sid in (0, 1, 2, 3):
        (tmp_path / "ds" / "train_pbr" / f"{sid:06d}").mkdir(parents=True)
    (tmp_path / "ds" / "train_pbr" / "notes").mkdir()
    assert split_shards(tmp_path / "ds") == ([0, 1, 2], [3])
    assert split_shards(tmp_path / "ds", holdout=2) == ([0, 1], [2, 3])
    with pytest.raises(ValueError):
        split_shards(tmp_path / "ds", holdout=4)
    (tmp_path / "one" / "train_pbr" / "000000").mkdir(parents=True)
    with pytest.raises(ValueError, match="at least 2"):
        split_shards(tmp_path / "one")


def _fake_grouped_dataset(root: Path, n_frames=10, per_shard=4, group_size=3) -> Path:
    """Only the files split_frames reads (with bop_reader.read_shard): scene_camera.json, scene_gt.json and
    the sidecar's pose groups (synthgen numbering)."""
    for index in range(n_frames):
        shard = root / "train_pbr" / f"{index // per_shard:06d}"
        shard.mkdir(parents=True, exist_ok=True)
        for name, entry in (("scene_camera.json", {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}),
                            ("scene_gt.json", [{"obj_id": 1}]),
                            ("synthgen_labels.json", {"pose_group": {"id": index // group_size,
                                                                     "member": index % group_size,
                                                                     "size": group_size}})):
            path = shard / name
            data = json.loads(path.read_text()) if path.is_file() else {}
            data[str(index % per_shard)] = entry
            path.write_text(json.dumps(data))
    return root


def test_split_frames_holds_out_whole_pose_groups(tmp_path):
    # Frames 0-9 in shards of 4, groups of 3: group 2 = frames 6, 7 (shard 1) and 8 (shard 2).
    root = _fake_grouped_dataset(tmp_path / "ds")
    assert split_shards(root) == ([0, 1], [2])  # by shards alone group 2 straddles the boundary
    train, held = split_frames(root)
    assert train == {0: [0, 1, 2, 3], 1: [0, 1]} and held == {1: [2, 3], 2: [0, 1]}
    train2, held2 = split_frames(root, holdout=2)  # groups 1 (frames 3-5) and 2 reach into shards 1-2
    assert train2 == {0: [0, 1, 2]} and held2 == {0: [3], 1: [0, 1, 2, 3], 2: [0, 1]}
    # Without pose groups: exactly the shard split, every frame.
    for labels in (root / "train_pbr").glob("*/synthgen_labels.json"):
        labels.unlink()
    assert split_frames(root) == ({0: [0, 1, 2, 3], 1: [0, 1, 2, 3]}, {2: [0, 1]})


def test_crop_affine_pixel_convention():
    A = crop_affine([40, 50, 20, 10], None, (64, 64), "bbox", pad=1.5)  # side 30, centre (50, 55)
    c = A @ [50, 55, 1]
    assert np.allclose(c[:2], [31.5, 31.5])
    assert np.allclose((A @ [35, 40, 1])[:2], [-0.5, -0.5])  # crop's top-left edge
    assert np.allclose((A @ [65, 70, 1])[:2], [63.5, 63.5])  # bottom-right edge
    F = crop_affine(None, (120, 160), (60, 80), "full")
    assert np.allclose((F @ [-0.5, -0.5, 1])[:2], [-0.5, -0.5])
    assert np.allclose((F @ [159.5, 119.5, 1])[:2], [79.5, 59.5])


# ======================================================================= BopShards on real renders


def _mask_nearest(mask: np.ndarray, A: np.ndarray, H: int, W: int) -> np.ndarray:
    """Reference crop of a mask: each output pixel centre mapped back with A^-1, nearest source pixel."""
    inv = np.linalg.inv(A)
    xs, ys = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    src = np.stack([xs, ys, np.ones_like(xs)], -1) @ inv.T
    u, v = np.floor(src[..., 0] + 0.5).astype(int), np.floor(src[..., 1] + 0.5).astype(int)
    ok = (u >= 0) & (u < mask.shape[1]) & (v >= 0) & (v < mask.shape[0])
    out = np.zeros((H, W), bool)
    out[ok] = mask[v[ok], u[ok]]
    return out


@pytest.mark.bpy
@pytest.mark.parametrize("kset,n", [("thesis", 13), ("fps8", 9), ("random18", 19), ("bbox8", 8)])
def test_item_shapes_and_keypoint_projection(tiny_dataset, kset, n):
    ds = BopShards(tiny_dataset, keypoint_set=kset, image_size=(96, 112))
    assert len(ds) == 6 and len(ds.records) == 6
    for i in range(len(ds)):
        item, rec = ds[i], ds.records[i]
        shapes = {k: (tuple(v.shape), v.dtype) for k, v in item.items()}
        assert shapes["image"] == ((3, 96, 112), torch.float32)
        assert shapes["mask"] == ((96, 112), torch.float32) and shapes["occluder_mask"] == ((96, 112), torch.float32)
        assert shapes["K"] == ((3, 3), torch.float32) and shapes["R"] == ((3, 3), torch.float32)
        assert shapes["t"] == ((3,), torch.float32) and shapes["diameter"] == ((), torch.float32)
        assert shapes["keypoints_2d"] == ((n, 2), torch.float32) and shapes["keypoints_3d"] == ((n, 3), torch.float32)
        assert shapes["keypoints_visible"] == ((n,), torch.bool)
        for key in ("obj_id", "scene_id", "im_id", "gt_id", "aspect", "pose_group", "group_member", "index"):
            assert shapes[key] == ((), torch.int64), key
        assert int(item["index"]) == i and int(item["pose_group"]) == -1 and int(item["group_member"]) == 0
        assert int(item["aspect"]) >= 0 and float(item["diameter"]) == pytest.approx(ds.diameter(rec["obj_id"]))
        # keypoints_2d is the projection of keypoints_3d with the item's own R, t, K ...
        uv = project(item["keypoints_3d"].numpy(), item["K"].numpy(), item["R"].numpy(), item["t"].numpy())
        assert np.abs(uv - item["keypoints_2d"].numpy()).max() < 1e-3
        # ... and the sidecar's full-image uv mapped through the crop transform.
        A = ds.crop_transform(i)
        side = (np.c_[rec["keypoints_uv"], np.ones(n)] @ A.T)[:, :2]
        assert np.abs(side - item["keypoints_2d"].numpy()).max() < 0.05
        labels = bop_io.load_json(Path(rec["root"]) / "train_pbr" / f"{rec['scene_id']:06d}" / "synthgen_labels.json")
        inst = labels[str(rec["im_id"])]["instances"][rec["gt_id"]]
        assert item["keypoints_visible"].tolist() == inst["keypoints"][kset]["visible"]
        assert int(item["aspect"]) == inst["aspect"]


@pytest.mark.bpy
def test_crop_mask_image_and_intrinsics(tiny_dataset):
    H, W = 80, 80
    ds = BopShards(tiny_dataset, image_size=(H, W), bbox_pad=1.3)
    for i in range(len(ds)):
        item, rec = ds[i], ds.records[i]
        shard = bop_io.shard_dir(tiny_dataset, "train_pbr", rec["scene_id"])
        full = bop_io.load_mask(bop_io.mask_visib_path(shard, rec["im_id"], rec["gt_id"]))
        A = ds.crop_transform(i)
        x, y, w, h = rec["bbox_obj"]
        assert np.allclose(A[0, 0], W / (max(w, h) * 1.3)) and np.allclose(item["K"].numpy(), A @ rec["K"], atol=1e-3)
        ref = _mask_nearest(full, A, H, W)
        got = item["mask"].numpy() > 0.5
        assert (got != ref).mean() < 0.005, (got != ref).sum()
        assert set(np.unique(item["mask"].numpy())) <= {0.0, 1.0}
        # K consistency: the model's bbox centre projects near the middle of the crop.
        info = ds.models_info[rec["obj_id"]]
        centre = np.array([info["min_x"] + info["size_x"] / 2, info["min_y"] + info["size_y"] / 2,
                           info["min_z"] + info["size_z"] / 2])
        uv = project(centre[None], item["K"].numpy(), item["R"].numpy(), item["t"].numpy())[0]
        assert np.all(np.abs(uv - [(W - 1) / 2, (H - 1) / 2]) < 0.2 * W), uv
        # The image is the source crop, ImageNet-normalised (compare one pixel at the bbox centre).
        rgb = bop_io.load_rgb(bop_io.rgb_path(shard, rec["im_id"]))
        img = denormalize(item["image"]).astype(int)
        cx, cy = x + w / 2, y + h / 2
        out = np.rint(A @ [round(cx), round(cy), 1]).astype(int)[:2]
        if rec["bbox_obj"][2] * 1.3 <= W * 1.25:  # no anti-alias blur: bilinear at a near-integer position
            assert np.abs(img[out[1], out[0]] - rgb[round(cy), round(cx)]).max() <= 40
    mean = np.asarray(IMAGENET_MEAN)[:, None, None]
    std = np.asarray(IMAGENET_STD)[:, None, None]
    assert np.all(ds[0]["image"].numpy() * std + mean >= -1e-5)

    full_ds = BopShards(tiny_dataset, crop="full", image_size=(60, 80), keypoint_set="fps8")
    for i in range(len(full_ds)):
        rec, item = full_ds.records[i], full_ds[i]
        shard = bop_io.shard_dir(tiny_dataset, "train_pbr", rec["scene_id"])
        m = bop_io.load_mask(bop_io.mask_visib_path(shard, rec["im_id"], rec["gt_id"])).astype(np.uint8)
        ref = cv2.resize(m, (80, 60), interpolation=cv2.INTER_NEAREST_EXACT) > 0
        assert ((item["mask"].numpy() > 0) != ref).mean() < 0.005
        assert np.allclose(item["K"].numpy()[0, 0], rec["K"][0, 0] / 2) and np.allclose(item["K"].numpy()[0, 2], (rec["K"][0, 2] + 0.5) / 2 - 0.5)
        side = (np.c_[rec["keypoints_uv"], np.ones(9)] @ full_ds.crop_transform(i).T)[:, :2]
        assert np.abs(side - item["keypoints_2d"].numpy()).max() < 0.05


@pytest.mark.bpy
def test_selection_shards_objects_and_model_queries(tiny_dataset):
    train, held = split_shards(tiny_dataset)
    assert (train, held) == ([0], [1])
    assert len(BopShards(tiny_dataset, shards=held)) == 2 and len(BopShards(tiny_dataset, shards=train)) == 4
    with pytest.raises(FileNotFoundError, match="shard"):
        BopShards(tiny_dataset, shards=[7])
    all_ds = BopShards(tiny_dataset)
    oid = all_ds.records[0]["obj_id"]
    only = BopShards(tiny_dataset, obj_ids=[oid])
    assert {r["obj_id"] for r in only.records} == {oid}
    with pytest.raises(ValueError, match="no annotations"):
        BopShards(tiny_dataset, min_visib_fract=1.01)
    pts = all_ds.model_points(oid, n=500)
    assert pts.shape == (500, 3) and pts.dtype == np.float32
    info = all_ds.models_info[oid]
    assert np.all(pts.min(0) >= np.array([info["min_x"], info["min_y"], info["min_z"]]) - 1e-3)
    assert np.array_equal(pts, all_ds.model_points(oid, n=500))
    for obj_id, entry in all_ds.models_info.items():
        symmetric = bool(entry.get("symmetries_discrete") or entry.get("symmetries_continuous"))
        assert all_ds.metric_model(obj_id, 50)["symmetric"] == symmetric
        n_disc = 1 + len(entry.get("symmetries_discrete") or [])
        assert all_ds.symmetry_tensor([obj_id]).shape[1] == n_disc
        assert len(all_ds.metric_model(obj_id, 50)["syms"]) == (n_disc * 315 if entry.get("symmetries_continuous")
                                                               else n_disc)
    sym = all_ds.symmetry_tensor(sorted(all_ds.models_info))
    assert sym.shape[1] == 2 and torch.equal(sym[:, 0], torch.eye(4).expand(len(sym), 4, 4))
    flags = [all_ds.metric_model(o, 50)["symmetric"] for o in all_ds.models_info]
    assert any(flags) and not all(flags)


@pytest.mark.bpy
def test_augmentation_is_deterministic_per_seed_epoch_index(tiny_dataset):
    aug = AugmentConfig(occlusion_prob=1.0)
    a = BopShards(tiny_dataset, keypoint_set="fps8", augment=aug, seed=5)
    b = BopShards(tiny_dataset, keypoint_set="fps8", augment=aug, seed=5)
    plain = BopShards(tiny_dataset, keypoint_set="fps8")
    for i in (0, 3):
        a.set_epoch(2)
        b.set_epoch(2)
        x, y = a[i], b[i]
        assert torch.equal(x["image"], y["image"]) and torch.equal(x["occluder_mask"], y["occluder_mask"])
        assert torch.equal(a[i]["image"], x["image"])  # re-reading is identical
        assert x["occluder_mask"].sum() > 0
        assert torch.equal(x["mask"], plain[i]["mask"])  # the GT mask ignores the occluder
        assert torch.equal(x["keypoints_2d"], plain[i]["keypoints_2d"])
        assert not torch.equal(x["image"], plain[i]["image"])
        a.set_epoch(3)
        assert not torch.equal(a[i]["image"], x["image"])  # another epoch, another augmentation
    c = BopShards(tiny_dataset, keypoint_set="fps8", augment=aug, seed=6)
    c.set_epoch(2)
    assert not torch.equal(c[0]["image"], b[0]["image"])

    kp = BopShards(tiny_dataset, keypoint_set="fps8", augment=AugmentConfig(
        occlusion_prob=1.0, occlusion_around_keypoints=True, occlusion_keypoint_scale=0.5, hue=0, saturation=0, exposure=0))
    for i in range(len(kp)):
        item = kp[i]
        ys, xs = np.nonzero(item["occluder_mask"].numpy())
        assert len(xs)
        centre = np.array([xs.mean(), ys.mean()])
        d = np.linalg.norm(item["keypoints_2d"].numpy() - centre, axis=1).min()
        assert d < 40 * 0.5 + 1, d
        assert len(xs) <= (2 * 40 * 0.5 + 2) ** 2


def _make_voc_like_copy(src: Path, dst: Path, group_size: int = 3) -> Path:
    """Copy a tiny dataset, add rgba/ files (object alone from rgb x mask) and pose groups to its sidecars."""
    shutil.copytree(src, dst)
    frame = 0
    for shard in sorted((dst / "train_pbr").iterdir()):
        labels_path = shard / "synthgen_labels.json"
        labels = json.loads(labels_path.read_text())
        for im_id in sorted(labels, key=int):
            rgb = bop_io.load_rgb(bop_io.rgb_path(shard, int(im_id)))
            alpha = bop_io.load_mask(bop_io.mask_path(shard, int(im_id), 0))
            rgba = np.concatenate([rgb * alpha[..., None], alpha[..., None] * 255], -1).astype(np.uint8)
            bop_io.save_rgba(shard / "rgba" / f"{int(im_id):06d}.png", rgba)
            g, member = divmod(frame, group_size)
            labels[im_id]["pose_group"] = {"id": g, "member": member, "size": group_size}
            frame += 1
        labels_path.write_text(json.dumps(labels))
    return dst


@pytest.mark.bpy
def test_held_out_frames_keep_pose_groups_whole(tiny_dataset, tmp_path):
    # 6 frames in shards of 4, groups of 3: group 1 = frame 3 (shard 0) + frames 4, 5 (shard 1).
    voc = _make_voc_like_copy(tiny_dataset, tmp_path / "grouped")
    train, held = split_frames(voc)
    assert train == {0: [0, 1, 2]} and held == {0: [3], 1: [0, 1]}
    groups = [{r["pose_group"] for r in BopShards(voc, shards=s, keypoint_set=None).records} for s in (train, held)]
    assert groups == [{0}, {1}]
    by_shard = [{r["pose_group"] for r in BopShards(voc, shards=s, keypoint_set=None).records}
                for s in split_shards(voc)]
    assert by_shard[0] & by_shard[1] == {1}  # what the shard split did


@pytest.mark.bpy
def test_background_repaste_pose_groups_and_mixed_roots(tiny_dataset, tmp_path):
    voc = _make_voc_like_copy(tiny_dataset, tmp_path / "voc")
    no_jitter = dict(occlusion_prob=0.0, hue=0.0, saturation=0.0, exposure=0.0)
    plain = BopShards(voc, keypoint_set=None, augment=AugmentConfig(**no_jitter))
    pasted = BopShards(voc, keypoint_set=None, augment=AugmentConfig(background_prob=1.0, **no_jitter))
    assert all(r["rgba"] for r in pasted.records)
    for i in range(len(pasted)):
        a, b = denormalize(plain[i]["image"]).astype(int), denormalize(pasted[i]["image"]).astype(int)
        m = plain[i]["mask"].numpy() > 0
        inner = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        assert np.abs(a[inner] - b[inner]).mean() < 3  # the object is kept
        assert np.abs(a[~m] - b[~m]).mean() > 10  # the background is new
    assert pasted[0]["keypoints_2d"].shape == (0, 2)

    # Pose groups of 3 over 6 frames in shards of 4: group 1 straddles the shards and stays whole.
    groups = pasted.group_indices()
    assert sorted(len(v) for v in groups.values()) == [3, 3]
    for gid, idx in groups.items():
        members = sorted(int(pasted[i]["group_member"]) for i in idx)
        assert members == [0, 1, 2] and all(int(pasted[i]["pose_group"]) == gid for i in idx)
    assert {pasted.records[i]["scene_id"] for i in groups[1]} == {0, 1}

    mixed = ShardSet([BopShards(tiny_dataset, keypoint_set="random18"), BopShards(voc, keypoint_set="random18")])
    assert len(mixed) == 12 and mixed.record(6)["root"] == str(voc)
    g = mixed.group_indices()
    assert sorted(g) == [(1, 0), (1, 1)] and sorted(i for v in g.values() for i in v) == list(range(6, 12))
    assert int(mixed[0]["pose_group"]) == -1
    assert torch.allclose(mixed[0]["keypoints_2d"], mixed[6]["keypoints_2d"])


@pytest.mark.bpy
def test_make_loader_workers_follow_set_epoch(tiny_dataset):
    ds = BopShards(tiny_dataset, keypoint_set="random18", augment=AugmentConfig(occlusion_prob=0.5))
    expected = {}
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        expected[epoch] = [ds[i]["image"] for i in range(len(ds))]
    loader = make_loader(ds, batch_size=4, num_workers=2, seed=1, timeout=120)
    assert loader.num_workers == 2 and loader.persistent_workers
    orders = []
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        seen = []
        for batch in loader:
            assert batch["image"].shape[1:] == (3, 128, 128) and batch["keypoints_2d"].shape[1:] == (19, 2)
            for j, idx in enumerate(batch["index"].tolist()):
                assert torch.equal(batch["image"][j], expected[epoch][idx])
                seen.append(idx)
        assert sorted(seen) == list(range(6))
        orders.append(seen)
    again = make_loader(ds, batch_size=4, num_workers=0, seed=1)
    assert [i for b in again for i in b["index"].tolist()] == orders[0]


@pytest.mark.bpy
def test_a_split_folder_is_accepted_as_a_dataset_root(tiny_dataset):
    whole = BopShards(tiny_dataset, keypoint_set="thesis")
    by_split = BopShards(tiny_dataset / "train_pbr", keypoint_set="thesis")
    assert by_split.root == tiny_dataset and by_split.split == "train_pbr"
    assert [(r["scene_id"], r["im_id"], r["gt_id"]) for r in by_split.records] == \
        [(r["scene_id"], r["im_id"], r["gt_id"]) for r in whole.records]
    assert split_shards(tiny_dataset / "train_pbr") == split_shards(tiny_dataset)


def test_jitter_box_moves_and_scales_within_its_ranges():
    rng = np.random.default_rng(0)
    boxes = np.array([jitter_box(rng, [40, 50, 80, 30], 0.1, 0.2) for _ in range(500)])
    centre = boxes[:, :2] + boxes[:, 2:] / 2
    assert np.all(np.abs(centre - [80, 65]) <= [8 + 1e-9, 3 + 1e-9]) and np.abs(centre - [80, 65]).max() > 2
    scale = boxes[:, 2] / 80
    assert np.allclose(boxes[:, 3] / 30, scale) and 0.8 <= scale.min() < 0.85 and 1.15 < scale.max() <= 1.2
    assert jitter_box(rng, [40, 50, 80, 30], 0.0, 0.0) == [40, 50, 80, 30]


@pytest.mark.bpy
def test_box_jitter_crops_are_consistent_with_their_own_intrinsics(tiny_dataset):
    H = W = 80
    aug = AugmentConfig(occlusion_prob=0.0, hue=0.0, saturation=0.0, exposure=0.0, box_shift=0.15, box_scale=0.2)
    plain, jittered = BopShards(tiny_dataset, image_size=(H, W)), BopShards(tiny_dataset, image_size=(H, W), augment=aug)
    moved = 0
    for i in range(len(jittered)):
        item, rec = jittered[i], jittered.records[i]
        A = item["A"].numpy().astype(float)
        moved += not np.allclose(A, plain.crop_transform(i), atol=1e-4)
        assert np.allclose(item["K"].numpy(), A @ rec["K"], atol=1e-3)
        shard = bop_io.shard_dir(tiny_dataset, "train_pbr", rec["scene_id"])
        full = bop_io.load_mask(bop_io.mask_visib_path(shard, rec["im_id"], rec["gt_id"]))
        assert ((item["mask"].numpy() > 0.5) != _mask_nearest(full, A, H, W)).mean() < 0.005
    assert moved == len(jittered)  # every crop moved, each with its own A (and K)
    assert np.allclose(jittered[0]["A"].numpy(), jittered[0]["A"].numpy())  # deterministic per item and epoch


@pytest.mark.bpy
def test_context_items_are_the_letterboxed_image_and_its_mask(tiny_dataset):
    side = 64
    ds = BopShards(tiny_dataset, image_size=(48, 48), context_size=side)
    item, rec = ds[0], ds.records[0]
    assert item["context_image"].shape == (3, side, side) and item["context_mask"].shape == (side, side)
    shard = bop_io.shard_dir(tiny_dataset, "train_pbr", rec["scene_id"])
    full = bop_io.load_mask(bop_io.mask_visib_path(shard, rec["im_id"], rec["gt_id"]))
    A = letterbox_affine(full.shape, side)
    assert ((item["context_mask"].numpy() > 0.5) != _mask_nearest(full, A, side, side)).mean() < 0.01
    assert item["context_mask"].sum() > 0 and "context_image" not in BopShards(tiny_dataset, image_size=(48, 48))[0]


@pytest.mark.bpy
def test_context_windows_are_pieces_of_that_letterbox_that_move_with_the_epoch(tiny_dataset):
    side, win = 64, 24
    whole = BopShards(tiny_dataset, image_size=(48, 48), context_size=side)[0]
    ds = BopShards(tiny_dataset, image_size=(48, 48), context_size=side, context_window=win)
    places = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        item = ds[0]
        assert item["context_image"].shape == (3, win, win) and item["context_mask"].shape == (win, win)
        img = item["context_image"].numpy()
        # the window is the letterbox's pixels at one integer offset
        hits = [(y, x) for y in range(side - win + 1) for x in range(side - win + 1)
                if np.allclose(whole["context_image"].numpy()[:, y:y + win, x:x + win], img, atol=0.02)]
        assert hits and np.array_equal(whole["context_mask"].numpy()[hits[0][0]:hits[0][0] + win,
                                                                      hits[0][1]:hits[0][1] + win],
                                       item["context_mask"].numpy())
        assert np.array_equal(ds[0]["context_image"].numpy(), img)  # a pure function of (seed, epoch, index)
        places.add(hits[0])
    assert len(places) > 1


@pytest.mark.parametrize("trainer, bad, line", [
    ("direct_pose", ["crop=bbox", "augment.box_scale=1.5"], "AugmentConfig.box_scale must be in [0, 1), got 1.5"),
    ("curriculum", ["eval.crops=gt_oracle", "augment.box_scale=1.5"], "AugmentConfig.box_scale must be in [0, 1), got 1.5"),
    ("aspect_keypoints", ["augment.hue=-1"], "AugmentConfig.hue must be >= 0, got -1.0"),
    ("direct_pose", ["min_steps_per_epoch=-5"], "min_steps_per_epoch must be >= 0, got -5"),
    ("curriculum", ["eval.crops=gt_oracle", "min_steps_per_epoch=-5"], "min_steps_per_epoch must be >= 0, got -5"),
])
def test_bad_augmentation_is_one_line_before_the_run_folder_exists(trainer, bad, line, capsys, tmp_path):
    import importlib

    main = importlib.import_module(f"synthgen.trainers.{trainer}").main
    out = tmp_path / "run"
    try:
        code = main([f"data={tmp_path}", f"out={out}", "progress=false", *bad])
    except SystemExit as exc:  # direct_pose's config check exits, the others' main returns
        code = exc.code
    assert code == 2
    assert capsys.readouterr().err.strip() == f"error: {line}"
    assert not out.exists()


@pytest.mark.parametrize("trainer", ["aspect_keypoints", "curriculum"])  # the trainers that solve PnP
def test_lambdatwist_without_poselib_is_one_line_before_the_run_folder_exists(trainer, capsys, tmp_path, monkeypatch):
    import importlib
    import sys

    monkeypatch.setitem(sys.modules, "poselib", None)  # makes "import poselib" fail
    out = tmp_path / "run"
    code = importlib.import_module(f"synthgen.trainers.{trainer}").main(
        [f"data={tmp_path}", f"out={out}", "progress=false", "pnp.method=lambdatwist"])
    assert code == 2
    assert capsys.readouterr().err.strip() == \
        "error: pnp.method=lambdatwist needs the optional poselib package (pip install poselib)"
    assert not out.exists()


# The extra keys each trainer needs to reach its path checks (curriculum's default crops need detector=PATH).
TRAINER_ARGS = {"direct_pose": [], "aspect_keypoints": [], "curriculum": ["eval.crops=gt_oracle"]}


def _one_line_exit_2(trainer, argv, capsys) -> str:
    import importlib

    assert importlib.import_module(f"synthgen.trainers.{trainer}").main([*argv, *TRAINER_ARGS[trainer]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.parametrize("trainer", sorted(TRAINER_ARGS))
def test_a_file_that_is_no_checkpoint_is_one_line_and_nothing_written(trainer, capsys, tmp_path):
    mesh = tmp_path / "some_mesh.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    out = tmp_path / "eval"
    line = _one_line_exit_2(trainer, ["eval", f"data={tmp_path}", f"checkpoint={mesh}", f"out={out}"], capsys)
    assert line == f"error: checkpoint {mesh} is not a trainer checkpoint (torch.load cannot read it)"
    assert not out.exists()
    other = tmp_path / "other.pt"  # a checkpoint of another method
    theirs = "curriculum" if trainer != "curriculum" else "direct_pose"
    torch.save({"method": theirs, "model": {}}, other)
    line = _one_line_exit_2(trainer, ["eval", f"data={tmp_path}", f"checkpoint={other}", f"out={out}"], capsys)
    assert line == f"error: checkpoint {other} is a {theirs} checkpoint, not a {trainer} one"
    assert _one_line_exit_2(trainer, ["eval", f"data={tmp_path}", f"checkpoint={tmp_path / 'absent.pt'}"],
                            capsys) == f"error: checkpoint not found: {tmp_path / 'absent.pt'}"
    assert not out.exists()


@pytest.mark.parametrize("trainer", sorted(TRAINER_ARGS))
def test_a_missing_data_folder_is_one_line_and_leaves_no_run_folder(trainer, capsys, tmp_path):
    out = tmp_path / "run"
    missing = tmp_path / "missing_dir"
    for mode in ([], ["eval", f"checkpoint={tmp_path / 'c.pt'}"]):
        line = _one_line_exit_2(trainer, [*mode, f"data={missing}", f"out={out}", "progress=false"], capsys)
        assert line == f"error: data folder not found: {missing}"
        assert not out.exists()


def test_trainer_config_files_extend_a_shipped_one(tmp_path):
    from synthgen.trainers.direct_pose import DirectPoseConfig

    (tmp_path / "base.yaml").write_text("extends: direct_pose\nbatch_size: 4\n")
    (tmp_path / "mine.yaml").write_text("extends: base.yaml\nepochs: 3\n")
    cfg = load_train_config(DirectPoseConfig, [f"config={tmp_path / 'mine.yaml'}", "data=x"])
    assert (cfg.epochs, cfg.batch_size, cfg.image_size, cfg.model.fc) == (3, 4, 224, 1024)  # image_size from direct_pose


def test_trainer_config_extends_errors_are_the_recipe_engines(capsys, tmp_path):
    from synthgen.trainers.direct_pose import DirectPoseConfig

    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    (tmp_path / "c.yaml").write_text("extends: direct_poze\n")
    for name, message in (("a.yaml", "error: config: 'extends' cycle through a.yaml"),
                          ("c.yaml", "error: extends: unknown config 'direct_poze' (did you mean 'direct_pose'?)")):
        with pytest.raises(SystemExit) as exc:
            load_train_config(DirectPoseConfig, [f"config={tmp_path / name}", "data=x"])
        assert exc.value.code == 2
        assert capsys.readouterr().err.strip().startswith(message)


def test_error_groups_counts_each_row_in_every_group_that_selects_it():
    from synthgen.trainers.evaluation import error_groups
    from synthgen.trainers.inference import object_diameters

    rows = [{"obj_id": 3, "re_deg": re, "te_mm": te, "add_s_mm": add}
            for re, te, add in ((2.0, 10.0, 5.0), (4.0, 30.0, 40.0), (90.0, float("inf"), float("inf")))]
    diameters = object_diameters({3: {"diameter": 100.0}})
    parts = error_groups(rows, diameters, {"all": [True] * 3, "near": [True, True, False], "none": [False] * 3})
    assert parts["all"]["n"] == 3 and parts["all"]["add_s_0.10"] == pytest.approx(1 / 3)
    assert parts["all"]["median_te_mm"] == 20.0  # the non-finite error is left out of the median
    assert parts["near"] == {"n": 2, "median_re_deg": 3.0, "median_te_mm": 20.0, "add_s_0.10": 0.5}
    assert parts["none"] == {"n": 0, "median_re_deg": None, "median_te_mm": None, "add_s_0.10": None}
    assert error_groups(rows, object_diameters(None), {"all": [True] * 3})["all"]["add_s_0.10"] is None
