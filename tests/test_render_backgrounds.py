"""The voc recipe: photo and procedural backgrounds composited under exact GT (real Blender renders)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from synthgen.dataset import bop_io
from synthgen.generate.backgrounds import PhotoBackgrounds, frame_background, paste_object
from synthgen.generate.config import load_recipe
from synthgen.dataset.validate import validate_dataset

from .conftest import run_cli, tiny_overrides

pytestmark = pytest.mark.bpy


def photo_folder(root):
    """Six gradient photos in nested folders, plus one corrupt and one tiny file."""
    (root / "a" / "b").mkdir(parents=True)
    for i in range(6):
        x = np.linspace(0, 255, 200)[None, :, None]
        img = np.broadcast_to(x, (150, 200, 3)).astype(np.uint8).copy()
        img[..., i % 3] = 255 - img[..., i % 3]
        cv2.imwrite(str(root / ("a/b" if i % 2 else "a") / f"photo{i}.JPG"), img)
    (root / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    cv2.imwrite(str(root / "tiny.png"), np.zeros((8, 8, 3), np.uint8))
    return root


def test_voc_with_photo_folder(tmp_path):
    photos = photo_folder(tmp_path / "photos")
    out = tmp_path / "voc"
    args = tiny_overrides(out, "num_images=3", f"backgrounds.dir={photos}")
    result = run_cli("render", "recipe=voc", *args)
    assert result.returncode == 0, result.stderr
    warnings = [l for l in result.stderr.splitlines() if "warning" in l]
    assert len(warnings) == 1 and "skipped 2 of 8" in warnings[0], result.stderr
    assert validate_dataset(out) == []
    cfg = load_recipe("voc", args)
    shard = out / "train_pbr" / "000000"
    for im_id in range(3):
        rgb = bop_io.load_rgb(bop_io.rgb_path(shard, im_id)).astype(int)
        mask = bop_io.load_mask(bop_io.mask_path(shard, im_id, 0))
        far = ~cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        bg = frame_background(cfg.backgrounds, cfg.seed, im_id, 160, 120, None, PhotoBackgrounds(photos))
        assert np.abs(rgb[far] - bg[far]).mean() < 3  # JPEG noise only: the photo is behind the object
        assert bg.std() > 20
        rgba = bop_io.load_rgba(shard / "rgba" / f"{im_id:06d}.png")
        assert ((rgba[..., 3] > 127) == mask).mean() > 0.98
        # Re-pasting the stored object on the same background reproduces the image.
        assert np.abs(paste_object(rgba, bg).astype(int) - rgb).mean() < 3


def test_voc_defaults_to_procedural_backgrounds(tmp_path):
    out = tmp_path / "voc"
    result = run_cli("render", "recipe=voc", *tiny_overrides(out, "num_images=2"))
    assert result.returncode == 0, result.stderr
    assert validate_dataset(out) == []
    rgb = bop_io.load_rgb(bop_io.rgb_path(out / "train_pbr" / "000000", 0))
    assert rgb.std() > 20


def test_empty_photo_folder_is_a_clear_error(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "never"
    result = run_cli("render", "recipe=voc", *tiny_overrides(out, "num_images=1", f"backgrounds.dir={empty}"))
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and str(empty) in result.stderr
    assert not out.exists()
