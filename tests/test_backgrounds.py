"""Tests of synthgen.generate.backgrounds: photo folders, procedural/uniform backgrounds, linear-light compositing."""

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from synthgen.generate.color import composite_over, linear_to_srgb, srgb_to_linear
from synthgen.generate.backgrounds import (
    BackgroundError,
    PhotoBackgrounds,
    composite,
    find_images,
    image_size,
    match_colors,
    object_rgba,
    paste_object,
    procedural_background,
    uniform_background,
    value_noise,
)


def rng(seed):
    return np.random.default_rng(seed)


def write_rgb(path: Path, rgb: np.ndarray):
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix.lower()
    ok, buf = cv2.imencode(".png" if ext == ".png" else ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    path.write_bytes(buf.tobytes())


def photo(w=120, h=90, seed=0):
    return rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def mixed_folder(root: Path) -> Path:
    """3 good images, 4 bad ones (tiny, garbage, truncated JPEG, empty file) and a non-image."""
    write_rgb(root / "good1.png", photo(seed=1))
    write_rgb(root / "sub" / "good2.jpg", photo(seed=2))
    write_rgb(root / "sub" / "good3.PNG", photo(seed=3))
    write_rgb(root / "tiny.png", photo(20, 20))
    (root / "garbage.jpg").write_bytes(rng(5).integers(0, 256, 2000, dtype=np.uint8).tobytes())
    ok, buf = cv2.imencode(".jpg", photo(200, 150))
    (root / "sub" / "truncated.jpeg").write_bytes(buf.tobytes()[:60])
    (root / "empty.png").write_bytes(b"")
    (root / "readme.txt").write_text("not an image")
    return root


def record_warnings(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn()
    return result, [str(w.message) for w in caught]


# -- find_images -------------------------------------------------------------------------------------

def test_find_images_recursive_sorted_case_insensitive(tmp_path):
    for rel in ["b/x.JPG", "a/y.jpeg", "z.Png", "a/deep/er/w.jpg", "c.jpg/inner.png"]:
        write_rgb(tmp_path / rel, photo(70, 70))
    for rel in ["notes.txt", "a/img.gif", "a/deep/x.jpg.bak", "b/annotations.xml"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x")
    found = find_images(tmp_path)
    rel = [p.relative_to(tmp_path).as_posix() for p in found]
    assert rel == sorted(["b/x.JPG", "a/y.jpeg", "z.Png", "a/deep/er/w.jpg", "c.jpg/inner.png"])
    assert all(isinstance(p, Path) and p.is_file() for p in found)
    assert find_images(str(tmp_path)) == found  # str or Path, same order every time


@pytest.mark.parametrize("case", ["missing", "file", "empty"])
def test_find_images_errors_are_one_line_and_name_the_folder(tmp_path, case):
    folder = tmp_path / "bg_folder"
    if case == "file":
        folder.write_text("x")
    elif case == "empty":
        (folder / "sub").mkdir(parents=True)
        (folder / "sub" / "list.txt").write_text("x")
    with pytest.raises(BackgroundError) as err:
        find_images(folder)
    msg = str(err.value)
    assert isinstance(err.value, ValueError)
    assert str(folder) in msg and "\n" not in msg
    with pytest.raises(BackgroundError):
        PhotoBackgrounds(folder)


def test_image_size_reads_png_and_jpeg_headers(tmp_path):
    for name, (w, h) in [("a.png", (123, 45)), ("b.jpg", (64, 200))]:
        write_rgb(tmp_path / name, photo(w, h))
        assert image_size((tmp_path / name).read_bytes()) == (w, h)
    assert image_size(b"GIF89a....") is None
    assert image_size(b"\xff\xd8\xff") is None


# -- PhotoBackgrounds: validation --------------------------------------------------------------------

def test_check_skips_unreadable_and_tiny_with_one_warning(tmp_path):
    photos = PhotoBackgrounds(mixed_folder(tmp_path), min_size=64)
    assert len(photos) == 7
    usable, msgs = record_warnings(photos.check)
    assert len(msgs) == 1
    assert "skipped 4 of 7 background images" in msgs[0] and "64 px" in msgs[0] and str(tmp_path) in msgs[0]
    assert sorted(p.name for p in usable) == ["good1.png", "good2.jpg", "good3.PNG"]
    assert photos.skipped == 4
    _, msgs = record_warnings(lambda: photos.background(rng(0), 32, 32))
    assert msgs == []  # everything already checked


def test_no_usable_images_raises(tmp_path):
    (tmp_path / "bad.jpg").write_bytes(b"nope")
    write_rgb(tmp_path / "small.png", photo(30, 30))
    with pytest.raises(BackgroundError, match="none of the 2 background images"):
        record_warnings(PhotoBackgrounds(tmp_path).check)
    with pytest.raises(BackgroundError, match="none of the 2"):
        record_warnings(lambda: PhotoBackgrounds(tmp_path).background(rng(0), 32, 32))


def test_lazy_validation_skips_bad_files_and_is_deterministic(tmp_path):
    folder = mixed_folder(tmp_path)
    lazy = PhotoBackgrounds(folder)
    outs, msgs = record_warnings(lambda: [lazy.background(rng(s), 48, 40) for s in range(40)])
    assert 1 <= lazy.skipped <= 4
    assert len(msgs) == 1 and "further skips are counted" in msgs[0]  # lazy path warns once
    eager = PhotoBackgrounds(folder)
    record_warnings(eager.check)
    for s, out in enumerate(outs):  # which files were found bad earlier does not change the output
        assert np.array_equal(out, eager.background(rng(s), 48, 40))
    _, msgs = record_warnings(lazy.report)
    assert len(msgs) == 1 and f"skipped {lazy.skipped} of 7" in msgs[0]


def test_check_sample_checks_a_subset(tmp_path):
    for i in range(10):
        write_rgb(tmp_path / f"{i:02d}.png", photo(70, 70, seed=i))
    photos = PhotoBackgrounds(tmp_path)
    assert len(photos.check(sample=3)) == 3
    assert int(np.count_nonzero(photos._status)) == 3


# -- PhotoBackgrounds: crops ---------------------------------------------------------------------------

def test_background_shape_dtype_and_determinism(tmp_path):
    for i in range(5):
        write_rgb(tmp_path / f"p{i}.jpg", photo(160, 120, seed=i))
    a, b = PhotoBackgrounds(tmp_path), PhotoBackgrounds(tmp_path)
    for W, H in [(64, 48), (100, 30), (400, 300)]:  # smaller, other aspect, larger than the photos
        out = a.background(rng(7), W, H)
        assert out.shape == (H, W, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
        assert np.array_equal(out, b.background(rng(7), W, H))
    diff = [not np.array_equal(a.background(rng(7), 64, 48), a.background(rng(s), 64, 48)) for s in range(8, 13)]
    assert all(diff)


def test_crops_come_from_the_photo(tmp_path):
    w, h = 300, 200
    ramp = np.round(np.arange(w) * 255.0 / (w - 1)).astype(np.uint8)
    write_rgb(tmp_path / "ramp.png", np.repeat(np.broadcast_to(ramp[None, :, None], (h, w, 1)), 3, axis=2))
    photos = PhotoBackgrounds(tmp_path)
    flips = set()
    for s in range(30):
        out = photos.background(rng(s), 120, 90).astype(int)
        assert np.all(out == out[:, :, :1])                       # grey stays grey
        assert np.abs(out - out[:1]).max() <= 1                   # rows equal (INTER_AREA rounds +-1)
        d = np.diff(out.mean(axis=0)[:, 0])
        assert np.all(d >= 0) or np.all(d <= 0)                   # columns monotone
        assert np.ptp(out) >= 130  # crop spans >= 120 / (0.45 * 1.6) = 166 of the 300 columns
        flips.add(bool(d.sum() < 0))
    assert flips == {True, False}                                 # both orientations occur


def test_zoom_one_covers_whole_photo_of_same_aspect(tmp_path):
    w, h = 200, 100
    ramp = np.round(np.arange(w) * 255.0 / (w - 1)).astype(np.uint8)
    write_rgb(tmp_path / "ramp.png", np.repeat(np.broadcast_to(ramp[None, :, None], (h, w, 1)), 3, axis=2))
    out = PhotoBackgrounds(tmp_path, max_zoom=1.0, flip=False).background(rng(3), 100, 50)
    assert out[0, 0, 0] <= 2 and out[0, -1, 0] >= 253


def test_cache_is_bounded(tmp_path):
    for i in range(6):
        write_rgb(tmp_path / f"p{i}.png", photo(80, 80, seed=i))
    photos = PhotoBackgrounds(tmp_path, cache_size=2)
    for s in range(30):
        photos.background(rng(s), 32, 32)
    assert len(photos._cache) <= 2


# -- procedural and uniform ----------------------------------------------------------------------------

def test_procedural_deterministic_and_varied():
    a = procedural_background(rng(1), 320, 240)
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    assert np.array_equal(a, procedural_background(rng(1), 320, 240))
    b = procedural_background(rng(2), 320, 240)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 20
    odd = procedural_background(rng(3), 97, 61)
    assert odd.shape == (61, 97, 3)


def test_procedural_statistics_look_like_clutter_not_noise():
    means = []
    for s in range(12):
        img = procedural_background(rng(s), 320, 240)
        f = img.astype(np.float64)
        assert f.std() > 20                                    # not flat
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        edges = (cv2.Canny(gray, 100, 200) > 0).mean()
        assert 0.003 < edges < 0.25                            # has edges, not a noise field
        near = np.abs(np.diff(f, axis=1)).mean()               # neighbours are similar ...
        far = np.abs(f - np.roll(f, (97, 131), axis=(0, 1))).mean()
        assert near < 0.35 * far                               # ... distant pixels are not
        means.append(f.mean(axis=(0, 1)))
    assert np.std(np.array(means), axis=0).min() > 5           # colour varies across images


def test_value_noise_range_and_smoothness():
    n = value_noise(rng(0), 64, 48, octaves=3)
    assert n.shape == (48, 64) and n.dtype == np.float32
    assert n.min() == pytest.approx(0.0) and n.max() == pytest.approx(1.0)
    assert np.abs(np.diff(n, axis=1)).mean() < 0.1


def test_uniform_background():
    bg = uniform_background(rng(4), 30, 20)
    assert bg.shape == (20, 30, 3) and bg.dtype == np.uint8
    assert np.all(bg == bg[0, 0])
    c = np.random.default_rng(4).uniform(0.0, 1.0, 3)
    assert np.array_equal(bg[0, 0], np.round(c * 255).astype(np.uint8))
    grey = uniform_background(rng(5), 4, 4, 0.5, 0.5)
    assert np.all(grey == 128)


# -- compositing ---------------------------------------------------------------------------------------

def blurred_disc(h=64, w=64, r=18, sigma=3.0):
    a = np.zeros((h, w), np.float32)
    cv2.circle(a, (w // 2, h // 2), r, 1.0, -1)
    return cv2.GaussianBlur(a, (0, 0), sigma).astype(np.float64)


def test_composite_half_covered_white_over_black_is_188():
    rgba = np.zeros((2, 2, 4))
    rgba[..., :3] = 0.5  # premultiplied linear white at alpha 0.5
    rgba[..., 3] = 0.5
    out = composite(rgba, np.zeros((2, 2, 3), np.uint8))
    assert out.dtype == np.uint8 and np.all(out == 188)


def test_composite_has_no_dark_halo():
    a = blurred_disc()
    assert a.min() == 0 and a.max() > 0.99 and np.any((a > 0.2) & (a < 0.8))
    rgba = np.dstack([a, a, a, a])  # white disc, premultiplied
    white = np.full((64, 64, 3), 255, np.uint8)
    assert np.all(composite(rgba, white) == 255)
    over_black = composite(rgba, np.zeros_like(white))[..., 0]
    assert np.array_equal(over_black, np.round(linear_to_srgb(a) * 255).astype(np.uint8))


def test_composite_alpha_zero_keeps_background_and_alpha_one_keeps_object():
    bg = photo(40, 30, seed=9)
    assert np.array_equal(composite(np.zeros((30, 40, 4)), bg), bg)  # exact 8-bit round trip
    rgba = np.ones((30, 40, 4))
    rgba[..., :3] = 0.2
    assert np.all(composite(rgba, bg) == round(float(linear_to_srgb(np.array(0.2))) * 255))
    glow = np.zeros((30, 40, 4))
    glow[..., :3] = 0.1  # additive light at alpha 0 (premultiplied allows it) is still added
    assert np.all(composite(glow, np.zeros_like(bg)) == round(float(linear_to_srgb(np.array(0.1))) * 255))
    with pytest.raises(ValueError):
        composite(np.zeros((30, 40, 4)), bg[:10])


def test_composite_equals_composite_over_everywhere():
    r = rng(11)
    a = np.clip(blurred_disc(48, 64, r=14) * 1.2, 0, 1) * (r.random((48, 64)) > 0.1)
    rgba = np.dstack([a[..., None] * r.random((48, 64, 3)), a]).astype(np.float32)
    bg = photo(64, 48, seed=4)
    expect = composite_over(rgba, srgb_to_linear(bg / 255.0))
    assert np.array_equal(composite(rgba, bg), expect)


def test_paste_object_blends_in_linear_light_without_halo():
    a = blurred_disc()
    rgba = np.zeros((64, 64, 4), np.uint8)
    rgba[..., :3] = 255  # straight alpha: colour stays white where coverage is partial
    rgba[..., 3] = np.round(a * 255).astype(np.uint8)
    white = np.full((64, 64, 3), 255, np.uint8)
    assert np.all(paste_object(rgba, white) == 255)
    half = np.array([[[255, 255, 255, 128]]], np.uint8)
    assert paste_object(half, np.zeros((1, 1, 3), np.uint8))[0, 0, 0] == 188
    with pytest.raises(ValueError):
        paste_object(rgba[..., :3], white)


def test_object_rgba_round_trip_matches_composite():
    a = blurred_disc()
    colour = np.array([0.6, 0.25, 0.05])  # linear
    rgba = np.dstack([a[..., None] * colour, a])
    png = object_rgba(rgba)
    assert png.dtype == np.uint8 and png.shape == (64, 64, 4)
    inside = a > 0.05
    assert np.all(np.abs(png[inside, :3].astype(int) - np.round(linear_to_srgb(colour) * 255)) <= 1)  # straight
    for bg in (photo(64, 64, seed=3), np.full((64, 64, 3), 40, np.uint8)):
        diff = np.abs(paste_object(png, bg).astype(int) - composite(rgba, bg).astype(int))
        # 8-bit alpha is off by <= 0.5/255; near black sRGB's slope (12.92) turns that into a few levels
        assert diff.max() <= 7 and diff.mean() < 0.2


def test_match_colors_identity_and_moves_towards_background():
    h, w = 48, 64
    a8 = np.round(blurred_disc(h, w, r=15, sigma=1.5) * 255).astype(np.uint8)
    a = a8 / 255.0
    assert np.any(a == 0) and np.any((a > 0) & (a < 1))
    fg = np.zeros((h, w, 3), np.uint8)
    fg[...] = (200, 60, 40)
    fg = np.clip(fg.astype(int) + rng(0).integers(-15, 16, fg.shape), 0, 255).astype(np.uint8)
    bg = np.clip(np.array([40, 80, 190]) + rng(1).integers(-30, 31, (h, w, 3)), 0, 255).astype(np.uint8)
    same = match_colors(fg, a, bg, 0.0)
    assert np.array_equal(same, fg) and same is not fg
    moved = match_colors(fg, a, bg, 1.0)
    assert moved.dtype == np.uint8 and moved.shape == fg.shape
    inside = a > 0.5
    bg_mean = bg.reshape(-1, 3).mean(0)
    before = np.linalg.norm(fg[inside].mean(0) - bg_mean)
    after = np.linalg.norm(moved[inside].mean(0) - bg_mean)
    half = np.linalg.norm(match_colors(fg, a, bg, 0.5)[inside].mean(0) - bg_mean)
    assert after < 0.25 * before and after < half < before
    assert np.array_equal(moved[a == 0], fg[a == 0])  # untouched outside the object
    as_float = match_colors(fg / 255.0, a8, bg, 1.0)
    assert as_float.dtype == np.float64 and np.abs(as_float * 255 - moved).max() <= 3


def test_auto_exposure_brings_the_bright_end_to_the_target():
    from synthgen.generate.color import auto_exposure

    def frame(level, covered=1.0):
        rgba = np.zeros((40, 50, 4), np.float32)
        rgba[..., :3] = level
        rgba[:, : int(50 * covered), 3] = 1.0
        return rgba

    assert abs(auto_exposure(frame(0.4)) - 2.0) < 1e-6       # dim room: brightened
    assert abs(auto_exposure(frame(3.2)) - 0.25) < 1e-6      # blown lamp-lit frame: darkened (clamped)
    assert abs(auto_exposure(frame(1.6)) - 0.5) < 1e-6
    assert auto_exposure(frame(0.001)) == 4.0                # never more than 4x
    assert auto_exposure(frame(1.0, covered=0.0)) == 1.0     # nothing rendered: unchanged
    ramp = frame(0.0)
    ramp[..., :3] = np.linspace(0, 1, 50)[None, :, None]
    level = np.percentile(np.tile(np.linspace(0, 1, 50, dtype=np.float32), 40).astype(float), 97)
    assert abs(auto_exposure(ramp) - 0.8 / level) < 1e-6
