"""Backgrounds behind the rendered object: photos (VOC/COCO folder), procedural clutter, uniform colour.

The renderer puts the object alone on transparent film (premultiplied linear RGBA); this module makes
the 8-bit sRGB background and composites over it in linear light (thesis §4.5.4/§5.4: a third of the
images on uniform colour, a third on PASCAL-VOC photos; §3.4.3: a new MS-COCO photo per batch).

Everything here is a pure function of an explicit ``np.random.Generator``; draw it with
``synthgen.generate.sampling.frame_rng(seed, index, stream)`` so image ``index`` is reproducible alone.
No bpy; numpy + OpenCV only, vectorised over pixels.
"""

from __future__ import annotations

import os
import struct
from statistics import NormalDist
import warnings
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from synthgen.generate.color import composite_over, linear_to_srgb, srgb_to_linear
from synthgen.errors import SynthgenError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")

# srgb_to_linear evaluated once per 8-bit code: indexing is exact and ~20x faster than the power law.
_SRGB8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0)


# Standard normal quantiles at the 256 byte-bin centres: maps uniform random bytes to Gaussian noise.
_NORMAL_QUANTILES = np.array([NormalDist().inv_cdf((k + 0.5) / 256.0) for k in range(256)])


class BackgroundError(SynthgenError, ValueError):
    """A background source cannot be used (missing folder, no images, none readable); a ValueError.

    Example: ``except BackgroundError as e: sys.exit(f"error: {e}")``.
    """


# --------------------------------------------------------------------------------------------------
# Photo backgrounds
# --------------------------------------------------------------------------------------------------

def find_images(folder) -> list[Path]:
    """All .jpg/.jpeg/.png files (any case) under ``folder``, recursively, in a sorted, stable order.

    The order is by the POSIX path relative to ``folder``, so it does not depend on the file system's
    listing order (an index drawn from a seed names the same photo on every machine).

    Example: ``paths = find_images("/data/VOCdevkit/VOC2012/JPEGImages")``.
    """
    root = Path(folder)
    if not root.exists():
        raise BackgroundError(f"background folder {str(root)!r} does not exist")
    if not root.is_dir():
        raise BackgroundError(f"background folder {str(root)!r} is not a folder")
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in filenames:
            if name.lower().endswith(IMAGE_SUFFIXES):
                p = Path(dirpath) / name
                if p.is_file():
                    found.append(p)
    if not found:
        raise BackgroundError(f"background folder {str(root)!r} holds no .jpg/.jpeg/.png images")
    found.sort(key=lambda p: p.relative_to(root).as_posix())
    return found


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header in ``data``, or None if it is neither / truncated.

    Reads only the header, so sizes of many files can be checked without decoding them.

    Example: ``image_size(Path("a.jpg").read_bytes())  # (640, 480)``.
    """
    n = len(data)
    if n >= 24 and data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # stand-alone markers
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # EOI / start of scan before any frame header
            return None
        (seglen,) = struct.unpack(">H", data[i + 2:i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return int(w), int(h)
        i += 2 + seglen
    return None


class PhotoBackgrounds:
    """Random crops of photos from a VOC/COCO-like folder, validated lazily.

    The folder is scanned once (:func:`find_images`). A file is validated the first time it is drawn:
    an unreadable file or one smaller than ``min_size`` px on a side is marked bad, counted in
    :attr:`skipped`, and the next file in sorted order is used instead. Because a bad file is bad
    whenever it is tried, the photo used for a given generator state does not depend on which files
    were found bad earlier: output stays a pure function of ``(seed, image index)``. The first lazy
    skip issues one warning; :meth:`report` warns once with the total, and :meth:`check` validates
    everything (or a sample) up front with a single warning.

    Decoded photos are kept in an LRU cache bounded by ``cache_size`` images and ``cache_mb``.

    Example::

        photos = PhotoBackgrounds("/data/coco/train2017")
        bg = photos.background(frame_rng(seed, i, 3), 640, 480)
    """

    def __init__(self, folder, min_size: int = 64, cache_size: int = 32, cache_mb: float = 512.0,
                 max_zoom: float = 1.6, flip: bool = True):
        self.folder = Path(folder)
        self.paths = find_images(self.folder)
        self.min_size = int(min_size)
        self.cache_size = max(1, int(cache_size))
        self.cache_bytes = int(cache_mb * 2**20)
        if max_zoom < 1.0:
            raise ValueError(f"max_zoom must be >= 1, got {max_zoom}")
        self.max_zoom = float(max_zoom)
        self.flip = bool(flip)
        # 0 = not checked yet, 1 = usable, -1 = skipped (unreadable or too small)
        self._status = np.zeros(len(self.paths), np.int8)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cached_bytes = 0
        self._warned_lazy = False

    def __len__(self) -> int:
        return len(self.paths)

    def __getstate__(self):  # workers get the file list and what is known about it, not the cache
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()
        state["_cached_bytes"] = 0
        return state

    @property
    def skipped(self) -> int:
        """Number of files found unusable so far.

        Example: ``photos.skipped  # 0``.
        """
        return int(np.count_nonzero(self._status < 0))

    def _why(self) -> str:
        return f"unreadable or smaller than {self.min_size} px"

    def _decode(self, i: int, reduced: bool = False) -> np.ndarray | None:
        """Decode file ``i`` as BGR (None when unreadable or too small by its header or its pixels).

        ``reduced``: decode at 1/8 scale (JPEG DCT scaling) when the header gives the size, to check
        readability cheaply.
        """
        try:
            data = self.paths[i].read_bytes()
        except OSError:
            return None
        size = image_size(data)
        if size is not None and min(size) < self.min_size:
            return None
        flags = cv2.IMREAD_REDUCED_COLOR_8 if reduced and size is not None else cv2.IMREAD_COLOR
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
        if img is None or img.ndim != 3:
            return None
        if size is None and min(img.shape[:2]) < self.min_size:  # no header size (odd format)
            return None
        return img

    def _load(self, i: int) -> np.ndarray | None:
        """RGB uint8 photo ``i`` from the cache or the file; marks it good or bad."""
        img = self._cache.get(i)
        if img is not None:
            self._cache.move_to_end(i)
            return img
        bgr = self._decode(i)
        if bgr is None or min(bgr.shape[:2]) < self.min_size:
            self._status[i] = -1
            if not self._warned_lazy:
                self._warned_lazy = True
                warnings.warn(f"skipped background image {str(self.paths[i])!r} ({self._why()}); further "
                              f"skips are counted in PhotoBackgrounds.skipped", stacklevel=3)
            return None
        self._status[i] = 1
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        self._cache[i] = img
        self._cached_bytes += img.nbytes
        while len(self._cache) > self.cache_size or (self._cached_bytes > self.cache_bytes and len(self._cache) > 1):
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= old.nbytes
        return img

    def check(self, sample: int | None = None) -> list[Path]:
        """Validate all files (or ``sample`` of them, evenly spaced) now; return the usable ones checked.

        Sizes come from the file headers; pixels are decoded at reduced resolution to prove the file
        reads. Issues one warning with the number skipped (if any). Raises :class:`BackgroundError`
        when none of the checked files is usable.

        Example: ``photos.check()  # UserWarning: skipped 3 of 120 background images in '/data/bg' ...``.
        """
        n = len(self.paths)
        if sample is None or int(sample) >= n:
            idx = np.arange(n)
        else:
            idx = np.unique(np.linspace(0, n - 1, max(1, int(sample))).round().astype(int))
        for i in idx:
            if self._status[i] == 0:
                ok = self._decode(int(i), reduced=True) is not None
                self._status[i] = 1 if ok else -1
        bad = int(np.count_nonzero(self._status[idx] < 0))
        what = "background images" if len(idx) == n else "sampled background images"
        if bad == len(idx):
            raise BackgroundError(f"none of the {len(idx)} {what} in {str(self.folder)!r} is usable ({self._why()})")
        if bad:
            warnings.warn(f"skipped {bad} of {len(idx)} {what} in {str(self.folder)!r} ({self._why()})",
                          stacklevel=2)
        return [self.paths[i] for i in idx if self._status[i] > 0]

    def report(self) -> int:
        """Warn once with the number of files skipped so far (if any) and return that number.

        Meant for the end of a run that used lazy validation.

        Example: ``n_bad = photos.report()``.
        """
        bad = self.skipped
        if bad:
            warnings.warn(f"skipped {bad} of {len(self.paths)} background images in {str(self.folder)!r} "
                          f"({self._why()})", stacklevel=2)
        return bad

    def _first_usable(self, start: int) -> np.ndarray:
        n = len(self.paths)
        for k in range(n):
            j = (start + k) % n
            if self._status[j] < 0:
                continue
            img = self._load(j)
            if img is not None:
                return img
        raise BackgroundError(f"none of the {n} background images in {str(self.folder)!r} is usable ({self._why()})")

    def background(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        """A random photo crop covering ``width`` x ``height``: uint8 RGB (height, width, 3).

        Scale = max(W/w, H/h) times a random zoom in [1, max_zoom] (the crop always covers the output),
        random crop position, horizontal flip with probability 1/2 (if ``flip``), INTER_AREA resize.
        Always draws the same five numbers from ``rng``, whichever photo ends up used.

        Example: ``bg = photos.background(np.random.default_rng(0), 640, 480)``.
        """
        W, H = _size(width, height)
        u_photo, u_zoom, u_x, u_y, u_flip = rng.random(5)
        n = len(self.paths)
        img = self._first_usable(min(int(u_photo * n), n - 1))
        h, w = img.shape[:2]
        scale = max(W / w, H / h) * (1.0 + u_zoom * (self.max_zoom - 1.0))
        cw = int(np.clip(round(W / scale), 1, w))
        ch = int(np.clip(round(H / scale), 1, h))
        x0 = int(round(u_x * (w - cw)))
        y0 = int(round(u_y * (h - ch)))
        crop = img[y0:y0 + ch, x0:x0 + cw]
        if (cw, ch) == (W, H):
            out = crop.copy()
        else:
            out = cv2.resize(crop, (W, H), interpolation=cv2.INTER_AREA)
        if self.flip and u_flip < 0.5:
            out = cv2.flip(out, 1)
        return np.ascontiguousarray(out)


def _size(width, height) -> tuple[int, int]:
    W, H = int(width), int(height)
    if W < 1 or H < 1:
        raise ValueError(f"background size must be positive, got {width}x{height}")
    return W, H


# --------------------------------------------------------------------------------------------------
# Uniform and procedural backgrounds
# --------------------------------------------------------------------------------------------------

def uniform_background(rng: np.random.Generator, width: int, height: int,
                       color_min: float = 0.0, color_max: float = 1.0) -> np.ndarray:
    """One random sRGB colour (each channel uniform in [color_min, color_max]) as uint8 RGB (H, W, 3).

    Same draw as the frame plan's ``background_rgb`` (three uniforms, sRGB in [0, 1]).

    Example: ``bg = uniform_background(np.random.default_rng(0), 640, 480, 0.2, 0.8)``.
    """
    W, H = _size(width, height)
    c = rng.uniform(color_min, color_max, 3)
    c8 = np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)
    row = np.tile(c8, W)  # one row, then rows: contiguous copies instead of a 3-wide broadcast loop
    return np.broadcast_to(row, (H, 3 * W)).reshape(H, W, 3).copy()


def value_noise(rng: np.random.Generator, width: int, height: int, octaves: int = 4, cells: int = 4,
                persistence: float = 0.5) -> np.ndarray:
    """Fractal value noise in [0, 1], float32 (height, width): ``octaves`` bicubically upsampled random grids.

    Octave ``o`` has ``cells * 2**o`` cells across and amplitude ``persistence**o``.

    Example: ``n = value_noise(np.random.default_rng(0), 160, 120, octaves=3)``.
    """
    W, H = _size(width, height)
    out = np.zeros((H, W), np.float32)
    amp, total = 1.0, 0.0
    for o in range(int(octaves)):
        gx = cells * 2**o + 1
        gy = max(2, int(round((gx - 1) * H / W)) + 1)
        grid = rng.random((gy, gx), dtype=np.float32)
        out += np.float32(amp) * cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
    out /= np.float32(total)
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _palette(rng: np.random.Generator, k: int) -> np.ndarray:
    """k sRGB colours in [0, 1] around a scene hue (some off-hue), mostly muted like indoor photos."""
    h0 = rng.random()
    hue = np.where(rng.random(k) < 0.35, rng.random(k), (h0 + rng.normal(0.0, 0.06, k)) % 1.0)
    sat = rng.beta(1.3, 2.2, k)
    val = rng.uniform(0.12, 0.95, k)
    hsv = np.stack([hue * 360.0, sat, val], -1).astype(np.float32).reshape(-1, 1, 3)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).reshape(-1, 3).astype(np.float64)


def _colours(rng: np.random.Generator, pal: np.ndarray, n: int) -> np.ndarray:
    """n colours (0..255 floats) drawn from the palette with brightness and hue jitter."""
    c = pal[rng.integers(len(pal), size=n)] * rng.uniform(0.7, 1.25, (n, 1)) + rng.normal(0.0, 0.05, (n, 3))
    wild = rng.random(n) < 0.12  # the odd saturated object
    c = np.where(wild[:, None], rng.random((n, 3)), c)
    return np.clip(c, 0.0, 1.0) * 255.0


def _shape_polys(rng: np.random.Generator, n: int, W: int, H: int, size_lo: float, size_hi: float):
    """n random shapes as (points (k,2) float, closed, kind) in pixel coordinates."""
    m = min(W, H)
    kinds = rng.choice(4, size=n, p=[0.35, 0.3, 0.2, 0.15])  # rect, ellipse, polygon, line
    centres = rng.uniform([-0.05 * W, -0.05 * H], [1.05 * W, 1.05 * H], (n, 2))
    radii = m * np.exp(rng.uniform(np.log(size_lo), np.log(size_hi), n))
    aspect = np.exp(rng.uniform(-0.9, 0.9, n))
    angles = rng.uniform(0.0, np.pi, n)
    axis_aligned = rng.random(n) < 0.5  # man-made clutter is often upright
    angles = np.where(axis_aligned & (kinds == 0), 0.0, angles)
    shapes = []
    for kind, (cx, cy), r, a, th in zip(kinds, centres, radii, aspect, angles):
        if kind == 0:
            hw, hh = r * np.sqrt(a), r / np.sqrt(a)
            pts = np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])
        elif kind == 1:
            t = np.linspace(0.0, 2 * np.pi, 36, endpoint=False)
            pts = np.stack([r * np.sqrt(a) * np.cos(t), r / np.sqrt(a) * np.sin(t)], -1)
        elif kind == 2:
            k = int(rng.integers(3, 9))
            t = np.sort(rng.uniform(0.0, 2 * np.pi, k))
            rr = r * rng.uniform(0.4, 1.0, k)
            pts = np.stack([rr * np.cos(t), rr * np.sin(t)], -1)
        else:
            k = int(rng.integers(2, 5))
            pts = np.cumsum(rng.normal(0.0, r, (k, 2)), axis=0)
        c, s = np.cos(th), np.sin(th)
        pts = pts @ np.array([[c, s], [-s, c]]) + (cx, cy)
        shapes.append((pts, kind != 3, int(kind)))
    return shapes


def _draw(img: np.ndarray, pts: np.ndarray, closed: bool, filled: bool, colour, thickness: int, scale=1.0,
          offset=(0.0, 0.0)):
    """Draw one shape anti-aliased (4 bits of sub-pixel precision)."""
    p = np.round((pts * scale + offset) * 16.0).astype(np.int32).reshape(-1, 1, 2)
    if filled and closed:
        cv2.fillPoly(img, [p], colour, cv2.LINE_AA, shift=4)
    else:
        cv2.polylines(img, [p], closed, colour, max(1, thickness), cv2.LINE_AA, shift=4)


def _texture_patch(rng: np.random.Generator, canvas: np.ndarray, pal: np.ndarray):
    """Blend one textured patch (stripes, checks, fractal noise or shaded blob) into ``canvas`` in place.

    The pattern is a scalar field t in [-1, 1] mapped through a two-colour 256-entry LUT, lit by a
    random bilinear light gradient, masked by a rectangle, ellipse or polygon.
    """
    H, W = canvas.shape[:2]
    pw = max(8, int(W * rng.uniform(0.12, 0.5)))
    ph = max(8, int(H * rng.uniform(0.12, 0.5)))
    x0 = int(rng.integers(-pw // 4, max(1, W - 3 * pw // 4)))
    y0 = int(rng.integers(-ph // 4, max(1, H - 3 * ph // 4)))
    kind = int(rng.integers(4))
    c1, c2 = _colours(rng, pal, 2)
    th = rng.uniform(0.0, np.pi)
    ct, st = np.float32(np.cos(th)), np.float32(np.sin(th))
    yy = np.arange(ph, dtype=np.float32)[:, None]
    xx = np.arange(pw, dtype=np.float32)[None, :]
    if kind == 0:  # stripes, soft to hard
        k = np.float32(2 * np.pi / rng.uniform(4.0, 0.25 * min(pw, ph) + 5.0))
        sharp = np.float32(rng.uniform(1.0, 6.0))
        t = np.sin((xx * ct + yy * st) * k + np.float32(rng.uniform(0, 6.3))) * sharp
    elif kind == 1:  # checks (product of two square waves, slightly soft)
        k = np.float32(np.pi / rng.uniform(4.0, 0.2 * min(pw, ph) + 5.0))
        t = np.sin((xx * ct + yy * st) * k) * np.sin((yy * ct - xx * st) * k) * np.float32(40.0)
    elif kind == 2:  # stone / wood / fabric-like fractal noise, optionally veined
        t = value_noise(rng, pw, ph, octaves=int(rng.integers(3, 6)), cells=int(rng.integers(2, 8)),
                        persistence=rng.uniform(0.4, 0.65))
        if rng.random() < 0.4:
            t = np.abs(np.sin(t * np.float32(rng.uniform(6.0, 20.0))))
        t = t * np.float32(2.0) - np.float32(1.0)
    else:  # shaded blob / lit surface
        cx, cy = rng.uniform(0.2, 0.8, 2)
        d2 = (xx * np.float32(1.0 / pw) - np.float32(cx)) ** 2 + (yy * np.float32(1.0 / ph) - np.float32(cy)) ** 2
        t = np.float32(1.0) - d2 * np.float32(2.0 * rng.uniform(1.5, 4.0))
    # t in [-1, 1] -> 8-bit index -> two-colour LUT (gamma gives soft/hard ramps)
    t8 = cv2.convertScaleAbs(np.clip(t, -1.0, 1.0), alpha=127.5, beta=127.5)
    ramp = (np.arange(256) / 255.0) ** rng.uniform(0.6, 1.6)
    lut = np.clip(c1 + (c2 - c1) * ramp[:, None], 0, 255).astype(np.uint8).reshape(256, 1, 3)
    tex = cv2.LUT(cv2.cvtColor(t8, cv2.COLOR_GRAY2RGB), lut)
    light = cv2.resize(rng.uniform(0.65, 1.15, (2, 2)).astype(np.float32), (pw, ph), interpolation=cv2.INTER_LINEAR)
    tex = cv2.multiply(tex, cv2.cvtColor(light, cv2.COLOR_GRAY2RGB), dtype=cv2.CV_8U)
    mask = np.zeros((ph, pw), np.uint8)
    shape = int(rng.integers(3))
    if shape == 0:
        mask[:] = 255
    elif shape == 1:
        cv2.ellipse(mask, (pw // 2, ph // 2), (pw // 2, ph // 2), 0, 0, 360, 255, -1, cv2.LINE_AA)
    else:
        k = int(rng.integers(4, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        pts = np.stack([(0.5 + 0.5 * np.cos(ang) * rng.uniform(0.6, 1.0, k)) * (pw - 1),
                        (0.5 + 0.5 * np.sin(ang) * rng.uniform(0.6, 1.0, k)) * (ph - 1)], -1)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 255, cv2.LINE_AA)
    opacity = rng.uniform(0.7, 1.0) / 255.0
    # clip the patch to the canvas
    ax0, ay0, ax1, ay1 = max(x0, 0), max(y0, 0), min(x0 + pw, W), min(y0 + ph, H)
    if ax1 <= ax0 or ay1 <= ay0:
        return
    sx, sy = ax0 - x0, ay0 - y0
    sub = (slice(sy, sy + ay1 - ay0), slice(sx, sx + ax1 - ax0))
    w = mask[sub].astype(np.float32) * np.float32(opacity)
    roi = canvas[ay0:ay1, ax0:ax1]
    roi[:] = cv2.blendLinear(np.ascontiguousarray(tex[sub]), np.ascontiguousarray(roi), w, np.float32(1.0) - w)


def procedural_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """Photo-like clutter, uint8 RGB (height, width, 3), a pure function of the generator state.

    Layers: smooth colour gradients with a soft wall/floor split and low-frequency tint; textured
    patches (stripes, checks, multi-octave value noise, shaded blobs); three layers of random filled or
    outlined rectangles, ellipses, polygons and lines (palette colours, per-layer alpha) with blurred
    drop shadows; defocus blur in random regions; vignette, white balance and sensor noise.

    Example: ``bg = procedural_background(np.random.default_rng(7), 640, 480)``.
    """
    W, H = _size(width, height)
    pal = _palette(rng, int(rng.integers(4, 8)))
    pal = np.clip(pal * rng.uniform(0.85, 1.15) * np.exp(rng.normal(0.0, 0.04, 3)), 0.0, 1.0)  # exposure, WB

    # 1. base: gradients at 1/8 resolution, upsampled (smooth anyway)
    lw, lh = max(4, W // 8), max(4, H // 8)
    x = np.linspace(0.0, 1.0, lw)[None, :, None]
    y = np.linspace(0.0, 1.0, lh)[:, None, None]
    c = _colours(rng, pal, 5) / 255.0
    th = rng.uniform(0.0, 2 * np.pi)
    t = x * np.cos(th) + y * np.sin(th)
    t = (t - t.min()) / max(np.ptp(t), 1e-6)
    base = c[0] + (c[1] - c[0]) * t
    if rng.random() < 0.6:  # wall / floor or table edge
        y0 = rng.uniform(0.35, 0.85) + rng.uniform(-0.15, 0.15) * (x - 0.5)
        floor = c[2] + (c[3] - c[2]) * y
        base += (floor - base) / (1.0 + np.exp(-(y - y0) / rng.uniform(0.005, 0.03)))
    for _ in range(int(rng.integers(1, 3))):  # soft light pools
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.15, 0.6)
        d = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / r**2)
        base += (c[4] * rng.uniform(0.8, 1.4) - base) * d * rng.uniform(0.2, 0.7)
    tint = value_noise(rng, lw, lh, octaves=3, cells=2)[..., None] - 0.5
    base *= 1.0 + rng.uniform(0.1, 0.45) * tint
    base8 = np.clip(base * 255.0 + 0.5, 0, 255).astype(np.uint8)
    canvas = cv2.resize(base8, (W, H), interpolation=cv2.INTER_LINEAR)

    # 2. textured patches (more are placed between the shape layers)
    for _ in range(int(rng.integers(1, 4))):
        _texture_patch(rng, canvas, pal)

    # 3. shape layers, big to small, each with a soft shadow underneath
    sw, sh = max(2, W // 4), max(2, H // 4)
    light_dir = rng.normal(0.0, 1.0, 2)
    light_dir /= max(np.linalg.norm(light_dir), 1e-9)
    layers = [(0.08, 0.45, 4, 9, 0.9, 2), (0.03, 0.25, 8, 16, 0.7, 2), (0.008, 0.1, 15, 35, 0.0, 0)]
    for lo, hi, n_lo, n_hi, p_shadow, n_patches in layers:
        n = int(rng.integers(n_lo, n_hi))
        shapes = _shape_polys(rng, n, W, H, lo, hi)
        cols = _colours(rng, pal, n)
        filled = rng.random(n) < 0.75
        thick = rng.integers(1, 7, n)
        if rng.random() < p_shadow:
            shadow = np.zeros((sh, sw), np.uint8)
            off = light_dir * min(W, H) * rng.uniform(0.005, 0.03) * 0.25
            for (pts, closed, _), f in zip(shapes, filled):
                if closed and f:
                    _draw(shadow, pts, closed, True, 255, 1, 0.25, off)
            shadow = cv2.GaussianBlur(shadow, (0, 0), rng.uniform(1.0, 4.0))
            k = rng.uniform(0.25, 0.6)
            shade = cv2.cvtColor((255.0 - k * shadow).astype(np.uint8), cv2.COLOR_GRAY2RGB)
            canvas = cv2.multiply(canvas, cv2.resize(shade, (W, H), interpolation=cv2.INTER_LINEAR), scale=1.0 / 255.0)
        a = rng.uniform(0.55, 1.0) if rng.random() < 0.6 else 1.0  # translucent or opaque layer
        top = canvas.copy() if a < 1.0 else canvas
        for (pts, closed, _), col, f, tk in zip(shapes, cols, filled, thick):
            _draw(top, pts, closed, f, col.tolist(), int(tk))
        if a < 1.0:
            canvas = cv2.addWeighted(top, a, canvas, 1.0 - a, 0.0)
        for _ in range(int(rng.integers(0, n_patches + 1))):  # textured things in front of this layer
            _texture_patch(rng, canvas, pal)

    # 4. defocus in places (blur at half resolution), vignette, white balance, sensor noise
    small = cv2.resize(canvas, (max(1, W // 2), max(1, H // 2)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), rng.uniform(0.4, 1.5))
    blurred = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    m = value_noise(rng, lw, lh, octaves=2, cells=2)
    m = np.clip((m - rng.uniform(0.3, 0.7)) * 4.0, 0.0, 1.0).astype(np.float32)
    m = cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR)
    canvas = cv2.blendLinear(canvas, blurred, 1.0 - m, m)
    vx = (np.linspace(0.0, 1.0, lw, dtype=np.float32) - np.float32(rng.uniform(0.4, 0.6))) ** 2
    vy = (np.linspace(0.0, 1.0, lh, dtype=np.float32) - np.float32(rng.uniform(0.4, 0.6))) ** 2
    vig = np.float32(1.0) - np.float32(rng.uniform(0.2, 0.8)) * (vx[None, :] + vy[:, None])
    vig8 = cv2.cvtColor(np.clip(vig * 255.0 + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    canvas = cv2.multiply(canvas, cv2.resize(vig8, (W, H), interpolation=cv2.INTER_LINEAR), scale=1.0 / 255.0)
    # Gaussian sensor noise per channel: uniform random bytes through the normal quantile table
    sigma = rng.uniform(1.0, 4.5)
    noise = cv2.LUT(np.frombuffer(rng.bytes(H * W * 3), np.uint8).reshape(H, W, 3),
                    np.round(sigma * _NORMAL_QUANTILES).astype(np.int16))
    return cv2.add(canvas, noise, dtype=cv2.CV_8U)


# --------------------------------------------------------------------------------------------------
# Compositing
# --------------------------------------------------------------------------------------------------

def _check_pair(fg: np.ndarray, channels: int, bg: np.ndarray, what: str):
    if bg.dtype != np.uint8:
        raise ValueError(f"{what}: background must be uint8 sRGB, got {bg.dtype}")
    if fg.ndim != 3 or fg.shape[2] != channels:
        raise ValueError(f"{what}: foreground must be (H, W, {channels}), got {fg.shape}")
    if bg.shape != fg.shape[:2] + (3,):
        raise ValueError(f"{what}: background must be {fg.shape[:2] + (3,)} RGB, got {bg.shape}")


def _over_where_covered(rgba: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """``composite_over`` evaluated only where the render has coverage or colour.

    Elsewhere the result is the background itself: its sRGB -> linear -> sRGB round trip is exact for
    all 256 codes, so skipping those pixels changes nothing and saves most of the work.
    """
    sel = (rgba[..., 3] > 0) | (rgba[..., 0] != 0) | (rgba[..., 1] != 0) | (rgba[..., 2] != 0)
    out = bg.copy()
    if sel.any():
        out[sel] = composite_over(rgba[sel], _SRGB8_TO_LINEAR[bg[sel]])
    return out


def composite(rgba_premult_linear: np.ndarray, background_rgb_uint8: np.ndarray) -> np.ndarray:
    """Premultiplied linear RGBA render (float, H,W,4) over an 8-bit sRGB background: uint8 sRGB (H,W,3).

    The background is decoded to linear light, ``out = fg + (1 - alpha) * bg`` is taken there
    (``annotate.composite_over``) and encoded back to sRGB, so anti-aliased edges have neither dark
    nor bright fringes.

    Example: ``rgb = composite(rgba, photos.background(rng, 640, 480))``.
    """
    rgba = np.asarray(rgba_premult_linear)
    bg = np.asarray(background_rgb_uint8)
    _check_pair(rgba, 4, bg, "composite")
    return _over_where_covered(rgba, bg)


def object_rgba(rgba_premult_linear: np.ndarray) -> np.ndarray:
    """What a recipe stores for :func:`paste_object`: straight-alpha 8-bit sRGB RGBA of the object alone.

    Colour is un-premultiplied (``rgb / alpha``) and sRGB-encoded; alpha is the render's anti-aliased
    coverage, so a pixel half-covered by a white object is (255, 255, 255, 128). Save it as a PNG
    (``cv2.imwrite(p, cv2.cvtColor(x, cv2.COLOR_RGBA2BGRA))``); fully transparent pixels are 0.

    Example: ``png = object_rgba(rgba)``.
    """
    rgba = np.asarray(rgba_premult_linear, np.float64)
    a = np.clip(rgba[..., 3:4], 0.0, 1.0)
    rgb = np.divide(rgba[..., :3], a, out=np.zeros_like(rgba[..., :3]), where=a > 0)
    out = np.concatenate([linear_to_srgb(rgb), a], axis=-1)
    return np.round(out * 255.0).astype(np.uint8)


def paste_object(rgba_straight_uint8: np.ndarray, background_rgb_uint8: np.ndarray) -> np.ndarray:
    """Re-paste a stored object image over a new background: uint8 sRGB (H, W, 3).

    For trainers that draw a new background per batch (thesis §3.4.3). The recipe must store, per
    image, an RGBA PNG of the object alone on transparent film (:func:`object_rgba`): straight
    (not premultiplied) sRGB colour, alpha = anti-aliased coverage, same size as the RGB image. The
    blend is done in linear light like :func:`composite`, so the result matches compositing the
    original render up to 8-bit rounding.

    Example: ``rgb = paste_object(cv2.cvtColor(cv2.imread(p, cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA), bg)``.
    """
    fg = np.asarray(rgba_straight_uint8)
    bg = np.asarray(background_rgb_uint8)
    _check_pair(fg, 4, bg, "paste_object")
    if fg.dtype != np.uint8:
        raise ValueError(f"paste_object: expects uint8 straight-alpha RGBA, got {fg.dtype}")
    sel = fg[..., 3] > 0
    out = bg.copy()
    if sel.any():
        px = fg[sel]
        a = px[:, 3:4] * (1.0 / 255.0)
        premult = np.concatenate([_SRGB8_TO_LINEAR[px[:, :3]] * a, a], axis=-1)
        out[sel] = composite_over(premult, _SRGB8_TO_LINEAR[bg[sel]])
    return out


def match_colors(fg_rgb: np.ndarray, alpha: np.ndarray, bg_rgb: np.ndarray, strength: float) -> np.ndarray:
    """Move the object's colour statistics towards the background's (LAB mean and std, by ``strength``).

    ``fg_rgb``: straight (not premultiplied) sRGB colour of the object, uint8 or float in [0, 1];
    ``alpha``: (H, W) or (H, W, 1) coverage, float in [0, 1] or uint8; ``bg_rgb``: the background,
    same encoding rules. Foreground stats are alpha-weighted over pixels with alpha > 0; the mean
    of each LAB channel moves by ``strength`` of the way to the background's and the std is scaled
    by ``(std_bg / std_fg) ** strength`` (ratio clipped to [1/4, 4]). Only pixels with alpha > 0
    change; ``strength == 0`` returns an unchanged copy. Returns the dtype of ``fg_rgb``.

    Example::

        png = object_rgba(rgba)
        png[..., :3] = match_colors(png[..., :3], png[..., 3], bg, 0.3)
        rgb = paste_object(png, bg)
    """
    s = float(strength)
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"match_colors: strength must be in [0, 1], got {strength}")
    fg = np.asarray(fg_rgb)
    a = np.asarray(alpha)
    a = (a.astype(np.float32) / 255.0) if a.dtype == np.uint8 else a.astype(np.float32)
    if a.ndim == 3:
        a = a[..., 0]
    if a.shape != fg.shape[:2]:
        raise ValueError(f"match_colors: alpha shape {a.shape} does not match foreground {fg.shape[:2]}")
    sel = a > 0
    if s == 0.0 or not sel.any():
        return fg.copy()

    def unit(x):
        x = np.asarray(x)
        return x.astype(np.float32) / np.float32(255.0) if x.dtype == np.uint8 else x.astype(np.float32)

    fgf = unit(fg)
    lab_f = cv2.cvtColor(np.clip(fgf[sel], 0, 1).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 3).astype(np.float64)
    lab_b = cv2.cvtColor(np.clip(unit(bg_rgb), 0, 1).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 3).astype(np.float64)
    w = a[sel].astype(np.float64)
    mu_f = np.average(lab_f, axis=0, weights=w)
    sd_f = np.sqrt(np.average((lab_f - mu_f) ** 2, axis=0, weights=w))
    mu_b, sd_b = lab_b.mean(axis=0), lab_b.std(axis=0)
    gain = np.clip(sd_b / np.maximum(sd_f, 1e-3), 0.25, 4.0) ** s
    new = (lab_f - mu_f) * gain + mu_f + s * (mu_b - mu_f)
    rgb = cv2.cvtColor(new.astype(np.float32).reshape(-1, 1, 3), cv2.COLOR_Lab2RGB).reshape(-1, 3)
    out = fgf.copy()
    out[sel] = np.clip(rgb, 0.0, 1.0)
    if fg.dtype == np.uint8:
        return np.round(out * 255.0).astype(np.uint8)
    return out.astype(fg.dtype)


BACKGROUND_STREAM = 1  # frame_rng stream reserved for background choice (stream 0 plans the frame)


def frame_background(backgrounds_cfg, seed: int, index: int, width: int, height: int, uniform_rgb,
                     photos: "PhotoBackgrounds | None" = None) -> np.ndarray:
    """The 8-bit sRGB background of image ``index``, a pure function of (seed, index) and the recipe.

    ``uniform`` fills with ``uniform_rgb`` (the frame plan's colour in [0, 1]); ``photos`` crops from
    ``photos`` (or uses the procedural generator when ``photos`` is None); ``procedural`` always
    uses the generator.

    Example: ``bg = frame_background(cfg.backgrounds, cfg.seed, 7, 640, 480, spec.background_rgb, photos)``.
    """
    kind = backgrounds_cfg.kind
    if kind == "uniform":
        color = np.round(np.clip(np.asarray(uniform_rgb, np.float64), 0, 1) * 255.0).astype(np.uint8)
        return np.broadcast_to(color, (height, width, 3)).copy()
    from synthgen.generate.sampling import frame_rng

    rng = frame_rng(seed, index, BACKGROUND_STREAM)
    if kind == "photos" and photos is not None:
        return photos.background(rng, width, height)
    return procedural_background(rng, width, height)


def render_over_background(rgba_premult_linear: np.ndarray, background_rgb_uint8: np.ndarray,
                           color_match: float = 0.0) -> np.ndarray:
    """Final 8-bit sRGB image: the render over its background, with optional colour matching.

    Example: ``rgb = render_over_background(rgba, bg, color_match=0.3)``.
    """
    if color_match <= 0:
        return composite(rgba_premult_linear, background_rgb_uint8)
    fg = object_rgba(rgba_premult_linear)
    fg[..., :3] = match_colors(fg[..., :3], fg[..., 3], background_rgb_uint8, color_match)
    return paste_object(fg, background_rgb_uint8)
