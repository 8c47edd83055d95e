"""BOP imagewise webdataset export: COCO RLE, tar layout, determinism, refusals."""

from __future__ import annotations

import itertools
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.dataset.bop_reader import read_split
from synthgen.dataset.wds import export_wds, rle_decode, rle_encode
from synthgen.cli.export_wds import main

MEMBERS = {"rgb.jpg", "depth.png", "camera.json", "gt.json", "gt_info.json", "mask.json", "mask_visib.json",
           "synthgen.json"}


def _rle_reference(mask) -> list[int]:
    """Brute-force uncompressed COCO RLE: run lengths of the column-major pixels, zeros first."""
    counts, expect = [], False
    for value, run in itertools.groupby(np.asarray(mask).ravel(order="F").tolist()):
        value = bool(value)
        if value != expect:
            counts.append(0)
        counts.append(len(list(run)))
        expect = not value
    return counts


def _masks():
    rng = np.random.default_rng(7)
    out = [np.zeros((5, 7), bool), np.ones((5, 7), bool), np.zeros((1, 1), bool), np.ones((1, 1), bool),
           np.zeros((0, 4), bool)]
    for h, w in [(1, 9), (9, 1), (3, 4), (17, 23), (48, 64)]:
        for p in (0.02, 0.5, 0.97):
            m = rng.random((h, w)) < p
            out.append(m)
            corner = m.copy()
            corner[0, 0] = True  # the classic inversion trap: foreground at pixel (0, 0)
            out.append(corner)
    blob = np.zeros((40, 30), bool)
    blob[0:12, 0:9] = True
    out.append(blob)
    return out


@pytest.mark.parametrize("mask", _masks(), ids=lambda m: f"{m.shape}-{int(m.sum())}")
def test_rle_round_trip_and_reference(mask):
    rle = rle_encode(mask)
    assert rle["size"] == list(mask.shape)
    assert rle["counts"] == (_rle_reference(mask) if mask.size else [])
    assert all(isinstance(c, int) for c in rle["counts"])
    assert sum(rle["counts"]) == mask.size
    if mask.size and mask.ravel(order="F")[0]:
        assert rle["counts"][0] == 0
    back = rle_decode(json.loads(json.dumps(rle)))
    assert back.dtype == bool and back.shape == mask.shape
    assert np.array_equal(back, mask)


def test_rle_uint8_255_mask_is_not_inverted():
    m = np.zeros((6, 5), np.uint8)
    m[0, 0] = m[2:5, 1:3] = 255
    assert rle_encode(m) == rle_encode(m > 0)
    assert rle_encode(m)["counts"][0] == 0
    assert np.array_equal(rle_decode(rle_encode(m)), m > 0)


def test_rle_edge_cases():
    assert rle_encode(np.ones((3, 4), bool))["counts"] == [0, 12]
    assert rle_encode(np.zeros((3, 4), bool))["counts"] == [12]
    with pytest.raises(ValueError, match="sum"):
        rle_decode({"counts": [3, 2], "size": [2, 2]})
    with pytest.raises(ValueError, match="compressed"):
        rle_decode({"counts": "0<", "size": [3, 4]})
    with pytest.raises(ValueError, match="2-D"):
        rle_encode(np.zeros((2, 2, 2), bool))


def test_rle_matches_pycocotools():
    mask_util = pytest.importorskip("pycocotools.mask")
    for m in _masks():
        if m.size == 0:
            continue
        h, w = m.shape
        ours = rle_encode(m)
        theirs = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
        assert mask_util.frPyObjects(ours, h, w)["counts"] == theirs["counts"]
        assert np.array_equal(mask_util.decode(mask_util.frPyObjects(ours, h, w)).astype(bool), m)
        assert int(mask_util.area(theirs)) == int(m.sum())


# ------------------------------------------------------------------------- a fake BOP dataset (no bpy)


def _fake_dataset(root: Path, png_scene: int | None = 1) -> Path:
    """Two scenes (3 and 2 images, 1-2 instances each) written with bop_io; scene ``png_scene`` uses PNG RGB."""
    rng = np.random.default_rng(3)
    H, W = 12, 16
    bop_io.save_json(root / "camera.json", {"cx": 8.0, "cy": 6.0, "depth_scale": 0.1, "fx": 20.0, "fy": 20.0,
                                            "height": H, "width": W})
    for scene, n_im in ((0, 3), (1, 2)):
        sd = bop_io.shard_dir(root, "train_pbr", scene)
        cams, gts, infos, labels = {}, {}, {}, {}
        for im in range(n_im):
            ext = "png" if scene == png_scene else "jpg"
            bop_io.save_rgb(bop_io.rgb_path(sd, im, ext), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
            bop_io.save_depth(bop_io.depth_path(sd, im), rng.uniform(0, 900, (H, W)), 0.1)
            n_gt = 1 + (im + scene) % 2
            gts[im], infos[im] = [], []
            for g in range(n_gt):
                m = rng.random((H, W)) < 0.4
                m[0, 0] = g == 0  # first instance covers pixel (0, 0)
                bop_io.save_mask(bop_io.mask_path(sd, im, g), m)
                bop_io.save_mask(bop_io.mask_visib_path(sd, im, g), m & (rng.random((H, W)) < 0.8))
                gts[im].append({"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0.0, 0.0, 500.0 + g],
                                "obj_id": 1 + g})
                infos[im].append({"visib_fract": 0.5, "px_count_visib": int(m.sum())})
            cams[im] = {"cam_K": [20.0, 0, 8.0, 0, 20.0, 6.0, 0, 0, 1], "depth_scale": 0.1}
            labels[im] = {"view": {"distance": 500.0, "elevation": 90.0, "azimuth": 0.0, "inplane": 0.0, "tries": 1}}
        bop_io.save_json(bop_io.scene_camera_path(sd), cams)
        bop_io.save_json(bop_io.scene_gt_path(sd), gts)
        bop_io.save_json(bop_io.scene_gt_info_path(sd), infos)
        bop_io.save_json(sd / "synthgen_labels.json", labels)
    return root


def _tar_members(path: Path) -> dict[str, bytes]:
    with tarfile.open(path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}


def _check_export(ds: Path, out: Path, per_shard: int) -> None:
    """Everything in ``out`` agrees with the scenewise files of ``ds``."""
    samples = read_split(ds)
    shards = sorted(out.glob("shard-*.tar"))
    assert len(shards) == -(-len(samples) // per_shard)
    key_to_shard = json.loads((out / "key_to_shard.json").read_text())
    assert sorted(key_to_shard) == [s.key for s in samples]
    seen = {}
    for shard in shards:
        idx = int(shard.stem.split("-")[1])
        members = _tar_members(shard)
        names = list(members)
        assert names == sorted(names)
        for name in names:
            seen.setdefault(name.split(".", 1)[0], {})[name.split(".", 1)[1]] = members[name]
            assert key_to_shard[name.split(".", 1)[0]] == idx
    assert sorted(seen) == sorted(key_to_shard)
    for s in samples:
        sample, sd, im = seen[s.key], s.shard_dir, s.im_id
        rgb_ext = "png" if bop_io.rgb_path(sd, im, "png").is_file() else "jpg"
        assert set(sample) == (MEMBERS - {"rgb.jpg"}) | {f"rgb.{rgb_ext}"}
        assert sample[f"rgb.{rgb_ext}"] == bop_io.rgb_path(sd, im, rgb_ext).read_bytes()
        assert sample["depth.png"] == bop_io.depth_path(sd, im).read_bytes()
        assert json.loads(sample["gt.json"]) == bop_io.load_json(bop_io.scene_gt_path(sd))[str(im)]
        assert json.loads(sample["gt_info.json"]) == bop_io.load_json(bop_io.scene_gt_info_path(sd))[str(im)]
        assert json.loads(sample["camera.json"]) == bop_io.load_json(bop_io.scene_camera_path(sd))[str(im)]
        assert json.loads(sample["synthgen.json"]) == bop_io.load_json(sd / "synthgen_labels.json")[str(im)]
        for sub, path_fn in (("mask", bop_io.mask_path), ("mask_visib", bop_io.mask_visib_path)):
            rles = json.loads(sample[f"{sub}.json"])
            assert sorted(rles, key=int) == [str(g) for g in range(len(s.gt))]
            for g, rle in rles.items():
                assert np.array_equal(rle_decode(rle), bop_io.load_mask(path_fn(sd, im, int(g))))


def test_export_fake_dataset(tmp_path):
    ds = _fake_dataset(tmp_path / "ds")
    res = export_wds(ds, tmp_path / "wds", max_samples_per_shard=2)
    assert res["num_samples"] == 5 and res["num_shards"] == 3
    _check_export(ds, tmp_path / "wds", 2)
    # the first instance covers pixel (0, 0): its RLE starts with an empty zero-run
    first = json.loads(_tar_members(tmp_path / "wds" / "shard-000000.tar")["000000_000000.mask.json"])["0"]
    assert first["counts"][0] == 0


def test_export_is_deterministic_and_atomic(tmp_path):
    ds = _fake_dataset(tmp_path / "ds")
    export_wds(ds, tmp_path / "a", max_samples_per_shard=2)
    # touching the sources' mtimes must not change a byte
    for p in (ds / "train_pbr").rglob("*"):
        p.touch()
    export_wds(ds, tmp_path / "b", max_samples_per_shard=2)
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    assert not [n for n in names if n.endswith(".tmp")]
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n
    with tarfile.open(tmp_path / "a" / "shard-000000.tar") as tar:
        for m in tar.getmembers():
            assert (m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) == (0, 0, 0, "", "", 0o644)


def test_reexport_same_dataset_replaces_shards(tmp_path):
    ds = _fake_dataset(tmp_path / "ds")
    out = tmp_path / "wds"
    export_wds(ds, out, max_samples_per_shard=1)
    assert len(list(out.glob("shard-*.tar"))) == 5
    res = export_wds(ds, out, max_samples_per_shard=3)
    assert res["num_shards"] == 2
    assert sorted(p.name for p in out.glob("shard-*.tar")) == ["shard-000000.tar", "shard-000001.tar"]
    _check_export(ds, out, 3)


def test_refuses_foreign_or_other_dataset_folder(tmp_path):
    ds = _fake_dataset(tmp_path / "ds")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty") as exc:
        export_wds(ds, foreign)
    assert "\n" not in str(exc.value)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    out = tmp_path / "wds"
    export_wds(ds, out)
    other = _fake_dataset(tmp_path / "other", png_scene=None)
    with pytest.raises(ValueError, match="another dataset"):
        export_wds(other, out)
    with pytest.raises(ValueError, match="split"):
        export_wds(ds, tmp_path / "x", split="test")
    with pytest.raises(ValueError, match="positive"):
        export_wds(ds, tmp_path / "y", max_samples_per_shard=0)
    with pytest.raises(ValueError, match="no such dataset"):
        export_wds(tmp_path / "missing", tmp_path / "z")


def test_missing_mask_file_is_one_line_error(tmp_path):
    ds = _fake_dataset(tmp_path / "ds")
    bop_io.mask_visib_path(bop_io.shard_dir(ds, "train_pbr", 1), 1, 0).unlink()
    with pytest.raises(ValueError) as exc:
        export_wds(ds, tmp_path / "wds")
    assert "000001_000000.png" in str(exc.value) and "\n" not in str(exc.value)
    assert not list((tmp_path / "wds").glob("*.tmp")) and not list((tmp_path / "wds").glob(".*"))


def test_main_cli(tmp_path, capsys):
    ds = _fake_dataset(tmp_path / "ds")
    assert main([str(ds), str(tmp_path / "wds"), "--per-shard", "4"]) == 0
    out = capsys.readouterr().out
    assert "samples: 5 in 2 shard(s)" in out
    assert main([str(tmp_path / "nope"), str(tmp_path / "w2")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("synthgen: error: export-wds:") and err.count("\n") == 1
    assert main([str(ds)]) == 2
    assert main([str(ds), str(tmp_path / "w3"), "--per-shard", "x"]) == 2


# ---------------------------------------------------------------------------- the real tiny dataset


@pytest.mark.bpy
def test_export_tiny_dataset_reads_back_with_webdataset(tiny_dataset, tmp_path):
    wds = pytest.importorskip("webdataset")
    out = tmp_path / "wds"
    res = export_wds(tiny_dataset, out, max_samples_per_shard=4)
    assert res["num_samples"] == 6 and res["num_shards"] == 2
    urls = [str(p) for p in res["shards"]]
    samples = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False))
    keys = [s["__key__"] for s in samples]
    expected_keys, scene_gt = [], {}
    for sd in sorted((tiny_dataset / "train_pbr").iterdir()):
        gt = json.loads((sd / "scene_gt.json").read_text())
        for im in sorted(gt, key=int):
            key = f"{int(sd.name):06d}_{int(im):06d}"
            expected_keys.append(key)
            scene_gt[key] = (sd, int(im), gt[im])
    assert keys == expected_keys
    k2s = json.loads((out / "key_to_shard.json").read_text())
    for s in samples:
        sd, im, gts = scene_gt[s["__key__"]]
        assert set(s) - {"__key__", "__url__", "__local_path__"} == MEMBERS
        assert k2s[s["__key__"]] == urls.index(s["__url__"])
        assert json.loads(s["gt.json"]) == gts
        assert s["rgb.jpg"] == bop_io.rgb_path(sd, im).read_bytes()
        assert s["depth.png"] == bop_io.depth_path(sd, im).read_bytes()
        for sub, path_fn in (("mask", bop_io.mask_path), ("mask_visib", bop_io.mask_visib_path)):
            rles = json.loads(s[f"{sub}.json"])
            assert len(rles) == len(gts)
            for g in range(len(gts)):
                png = bop_io.load_mask(path_fn(sd, im, g))
                assert png.any()
                assert np.array_equal(rle_decode(rles[str(g)]), png)
        view = json.loads(s["synthgen.json"])["view"]
        assert {"distance", "elevation", "azimuth", "inplane"} <= set(view)
    _check_export(tiny_dataset, out, 4)


@pytest.mark.bpy
def test_export_tiny_dataset_twice_is_byte_identical(tiny_dataset, tmp_path):
    a = export_wds(tiny_dataset, tmp_path / "a", max_samples_per_shard=4)
    b = export_wds(tiny_dataset, tmp_path / "b", max_samples_per_shard=4)
    for pa, pb in zip(a["shards"] + [a["key_to_shard"]], b["shards"] + [b["key_to_shard"]]):
        assert pa.read_bytes() == pb.read_bytes()
    # a second export into the same folder gives the same bytes again
    copy = tmp_path / "a_copy"
    shutil.copytree(tmp_path / "a", copy)
    export_wds(tiny_dataset, tmp_path / "a", max_samples_per_shard=4)
    for p in copy.iterdir():
        assert p.read_bytes() == (tmp_path / "a" / p.name).read_bytes()
