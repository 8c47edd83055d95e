"""Built-in LINEMOD-style stand-in objects, generated deterministically from trimesh primitives.

They let the whole pipeline run (and be tested) without downloading a dataset. Every model is in
millimetres, z up, with its origin at the centre of its bounding box (BOP convention), and is built
from concatenated parts (no booleans). Colours are per part with a smooth, deterministic pattern
(gradients and stripes) so feature detectors have texture; the ``can`` uses a UV map and a small
procedural label image instead.

=========  =========================================================  ======================
obj_id     name: parts                                               symmetry
=========  =========================================================  ======================
1          duck: ellipsoid body, sphere head, cone beak, eyes, tail   none
2          mug: hollow lathed cup, half-torus handle                  none
3          driller: box body, cylinder chuck + bit, handle, battery   none
4          can: cylinder with a UV-mapped label texture               none (label breaks it)
5          lamp: disc base, stick, tilted arm, cone shade             none
6          eggbox: box with 2x3 egg cups, colours symmetric           180 deg about z
7          glue: elliptic bottle, shoulder, cap, nozzle               180 deg about z
8          bowl: lathed bowl, colours depend on height/radius only    continuous about z
=========  =========================================================  ======================
"""

from __future__ import annotations

import copy
import functools

import numpy as np
import trimesh
from trimesh.transformations import rotation_matrix, translation_matrix

from synthgen.models import ObjectModel, compute_model_info

# 180 degrees about z (BOP row-major 4x4, translation in mm).
ROT_Z_180 = [-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
# Digits kept when vertices are snapped (1e-6 mm): makes mirrored vertices bit-identical.
_SNAP_DECIMALS = 6


# --------------------------------------------------------------------------------------------------
# Part generators (all return outward-facing trimesh meshes)
# --------------------------------------------------------------------------------------------------


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Flip the winding of a closed part whose signed volume is negative."""
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _densify(profile, step: float) -> np.ndarray:
    """Insert points along a polyline so consecutive points are at most ``step`` apart."""
    profile = np.asarray(profile, dtype=np.float64)
    out = [profile[:1]]
    for a, b in zip(profile[:-1], profile[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = (np.arange(1, n + 1) / n)[:, None]
        out.append(a + (b - a) * t)
    return np.concatenate(out)


def _lathe(profile, sections: int, step: float = 8.0, transform=None) -> trimesh.Trimesh:
    """Revolve an (r, z) profile (starting and ending on the axis) about z."""
    mesh = trimesh.creation.revolve(_densify(profile, step), sections=sections)
    mesh = _outward(mesh)
    if transform is not None:
        mesh.apply_transform(transform)
    return mesh


def _grid_box(extents, step: float = 10.0, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Axis-aligned box whose six faces are regular grids (vertex spacing <= ``step``)."""
    ext = np.asarray(extents, dtype=np.float64)
    div = np.maximum(1, np.ceil(ext / step).astype(int))
    verts, faces = [], []
    offset = 0
    for k in range(3):
        a, b = [i for i in range(3) if i != k]
        na, nb = div[a], div[b]
        ua = (np.arange(na + 1) / na - 0.5) * ext[a]
        ub = (np.arange(nb + 1) / nb - 0.5) * ext[b]
        A, B = np.meshgrid(ua, ub, indexing="ij")
        idx = np.arange((na + 1) * (nb + 1)).reshape(na + 1, nb + 1)
        p00, p10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        p11, p01 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        tri = np.concatenate([np.stack([p00, p10, p11], 1), np.stack([p00, p11, p01], 1)])
        # (a x b) is +k or -k depending on the axis order; flip so each face points outward.
        ab_sign = np.cross(np.eye(3)[a], np.eye(3)[b])[k]
        for side in (-1.0, 1.0):
            pts = np.zeros((A.size, 3))
            pts[:, a], pts[:, b] = A.ravel(), B.ravel()
            pts[:, k] = side * ext[k] / 2
            t = tri if side * ab_sign > 0 else tri[:, ::-1]
            verts.append(pts)
            faces.append(t + offset)
            offset += len(pts)
    mesh = trimesh.Trimesh(np.concatenate(verts) + np.asarray(center), np.concatenate(faces), process=False)
    return mesh


def _ellipsoid(semi_axes, subdivisions: int, center) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    mesh.vertices = mesh.vertices * np.asarray(semi_axes, dtype=np.float64) + np.asarray(center, float)
    return mesh


def _sphere(radius: float, subdivisions: int, center) -> trimesh.Trimesh:
    return _ellipsoid((radius, radius, radius), subdivisions, center)


def _cylinder(radius: float, length: float, sections: int, transform=None, step: float = 8.0):
    """Closed cylinder along +z from z=0 to z=length (then ``transform``)."""
    prof = [(0, 0), (radius, 0), (radius, length), (0, length)]
    return _lathe(prof, sections, step, transform)


def _cone(radius: float, length: float, sections: int, transform=None, step: float = 6.0):
    """Closed cone along +z: base disc at z=0, apex at z=length."""
    return _lathe([(0, 0), (radius, 0), (0, length)], sections, step, transform)


def _tube_arc(major: float, minor: float, u0: float, u1: float, nu: int, nv: int, transform=None):
    """Part of a torus in the xz plane (centre at origin), angles u0..u1 about y, capped ends."""
    u = np.linspace(u0, u1, nu + 1)
    v = np.arange(nv) * (2 * np.pi / nv)
    U, V = np.meshgrid(u, v, indexing="ij")
    rad = major + minor * np.cos(V)
    pts = np.stack([rad * np.cos(U), minor * np.sin(V), rad * np.sin(U)], axis=-1).reshape(-1, 3)
    idx = np.arange((nu + 1) * nv).reshape(nu + 1, nv)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1].ravel(), idx[1:].ravel(), nxt[1:].ravel(), nxt[:-1].ravel()
    side = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    # orient the side outward: its first face's normal must point away from the tube centre line
    p0 = pts[side[0]]
    n0 = np.cross(p0[1] - p0[0], p0[2] - p0[0])
    centre0 = major * np.array([np.cos(u[0]), 0.0, np.sin(u[0])])
    if n0 @ (p0.mean(axis=0) - centre0) < 0:
        side = side[:, ::-1]
    faces = [side]
    ends = []
    for ui, ring, outward_sign in ((u0, idx[0], -1.0), (u1, idx[-1], 1.0)):
        centre = major * np.array([np.cos(ui), 0.0, np.sin(ui)])
        tangent = outward_sign * np.array([-np.sin(ui), 0.0, np.cos(ui)])
        ci = len(pts) + len(ends)
        ends.append(centre)
        cap = np.stack([np.full(nv, ci), ring, np.roll(ring, -1)], 1)
        q = pts[cap[0, 1:]]
        if np.cross(q[0] - centre, q[1] - centre) @ tangent < 0:
            cap = cap[:, ::-1]
        faces.append(cap)
    mesh = trimesh.Trimesh(np.concatenate([pts, np.array(ends)]), np.concatenate(faces), process=False)
    mesh = _outward(mesh)
    if transform is not None:
        mesh.apply_transform(transform)
    return mesh


def _place(z_axis, origin) -> np.ndarray:
    """4x4 transform taking the local +z axis to ``z_axis`` and the origin to ``origin``."""
    z = np.asarray(z_axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    ref = np.array([0.0, 0.0, 1.0])
    axis = np.cross(ref, z)
    s, c = np.linalg.norm(axis), float(ref @ z)
    T = np.eye(4)
    if s > 1e-12:
        T = rotation_matrix(np.arctan2(s, c), axis / s)
    elif c < 0:
        T = rotation_matrix(np.pi, [1.0, 0.0, 0.0])
    T[:3, 3] = origin
    return T


# --------------------------------------------------------------------------------------------------
# Assembly and colours
# --------------------------------------------------------------------------------------------------


def _assemble(parts):
    """Concatenate ``(mesh, part_index)`` pairs; return vertices, faces and per-vertex part ids."""
    verts, faces, pid = [], [], []
    offset = 0
    for i, mesh in enumerate(parts):
        v = np.asarray(mesh.vertices, dtype=np.float64)
        verts.append(v)
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        pid.append(np.full(len(v), i))
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(pid)


def _centre(vertices: np.ndarray) -> np.ndarray:
    """Move the bounding-box centre to the origin and snap to 1e-6 mm."""
    c = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    v = np.round(vertices - c, _SNAP_DECIMALS)
    return v + 0.0  # turn -0.0 into 0.0


def _shade(base_rgb, factor) -> np.ndarray:
    """Per-vertex colour: base RGB times a (N,) brightness factor, as uint8."""
    base = np.asarray(base_rgb, dtype=np.float64)
    return np.clip(np.round(base[None, :] * np.asarray(factor, float)[:, None]), 0, 255).astype(np.uint8)


def _finish(obj_id, name, parts, colour_fn, symmetries_discrete=None, symmetries_continuous=None):
    """Assemble parts, colour via ``colour_fn(vertices, part_ids)``, centre and compute the info.

    Colours are evaluated in the build frame (before centring: lathed parts have their axis at
    x = y = 0 there) on vertices snapped to 1e-6 mm, so mirrored vertices get identical colours.
    """
    v, f, pid = _assemble(parts)
    colors = colour_fn(np.round(v, _SNAP_DECIMALS), pid) if colour_fn is not None else None
    v = _centre(v)
    info = compute_model_info(v, symmetries_discrete, symmetries_continuous)
    return dict(obj_id=obj_id, name=name, vertices=v, faces=f, vertex_colors=colors, info=info)


def _stripes(t, period, lo=0.78, hi=1.0):
    """Smooth stripes between ``lo`` and ``hi`` brightness along coordinate ``t``."""
    return lo + (hi - lo) * 0.5 * (1.0 + np.cos(2.0 * np.pi * np.asarray(t) / period))


# --------------------------------------------------------------------------------------------------
# The objects
# --------------------------------------------------------------------------------------------------


def _duck():
    body = _ellipsoid((50.0, 36.0, 30.0), 3, (0.0, 0.0, 30.0))
    head = _sphere(22.0, 3, (34.0, 0.0, 70.0))
    beak = _cone(9.0, 22.0, 24, _place((1.0, 0.0, -0.15), (52.0, 0.0, 67.0)), step=4.0)
    eye_l = _sphere(4.0, 1, (48.0, 11.0, 78.0))
    eye_r = _sphere(4.0, 1, (48.0, -11.0, 78.0))
    tail = _cone(14.0, 26.0, 24, _place((-1.0, 0.0, 0.8), (-40.0, 0.0, 40.0)), step=5.0)
    palette = np.array([[232, 196, 38], [240, 206, 60], [240, 120, 20], [25, 25, 30], [25, 25, 30], [214, 170, 30]])

    def colour(v, pid):
        x, y, z = v.T
        feathers = _stripes(x + 0.6 * z, 18.0, 0.72, 1.0) * (0.85 + 0.15 * (z - z.min()) / np.ptp(z))
        factor = np.where(pid >= 3, 1.0, feathers)
        factor = np.where(pid == 2, _stripes(y, 6.0, 0.85, 1.0), factor)
        return np.concatenate([_shade(palette[i], factor[pid == i]) for i in range(len(palette))])

    return _finish(1, "duck", [body, head, beak, eye_l, eye_r, tail], colour)


def _mug():
    r_out, r_in, height, bottom = 40.0, 35.0, 95.0, 6.0
    body = _lathe([(0, 0), (r_out, 0), (r_out, height), (r_in, height), (r_in, bottom), (0, bottom)], 48, 6.0)
    major, minor = 28.0, 6.0
    delta = np.arcsin(3.0 / major)
    handle = _tube_arc(
        major, minor, -np.pi / 2 - delta, np.pi / 2 + delta, 28, 14, translation_matrix((r_out, 0.0, 50.0))
    )
    blue, white = np.array([30, 80, 190]), np.array([235, 235, 240])

    def colour(v, pid):
        x, y, z = v.T
        zr = z - z.min()
        r = np.hypot(x, y)
        base = np.where(((zr > 38) & (zr < 58) & (r > 38.5))[:, None], white, blue)
        ang = np.arctan2(y, x)
        factor = _stripes(ang, 2 * np.pi / 12, 0.8, 1.0) * (0.8 + 0.2 * zr / np.ptp(zr))
        inside = (r < 36.5) & (zr > 5.5) & (pid == 0)
        factor = np.where(inside, 0.95, factor)
        base = np.where(inside[:, None], white, base)
        base = np.where((pid == 1)[:, None], blue, base)
        return np.clip(np.round(base * factor[:, None]), 0, 255).astype(np.uint8)

    return _finish(2, "mug", [body, handle], colour)


def _driller():
    body = _grid_box((150.0, 60.0, 70.0), 12.0, (0.0, 0.0, 175.0))
    chuck = _cylinder(20.0, 45.0, 32, _place((1.0, 0.0, 0.0), (75.0, 0.0, 180.0)), step=8.0)
    bit = _cone(6.0, 40.0, 16, _place((1.0, 0.0, 0.0), (120.0, 0.0, 180.0)), step=8.0)
    handle = _grid_box((48.0, 50.0, 110.0), 12.0, (-35.0, 0.0, 85.0))
    battery = _grid_box((90.0, 76.0, 35.0), 12.0, (-30.0, 0.0, 12.5))
    palette = np.array([[40, 150, 70], [70, 70, 75], [190, 190, 200], [30, 30, 32], [40, 150, 70]])

    def colour(v, pid):
        x, y, z = v.T
        factor = _stripes(x, 30.0, 0.75, 1.0) * (0.85 + 0.15 * np.cos(y / 12.0))
        factor = np.where(pid == 3, _stripes(z, 10.0, 0.6, 1.0), factor)  # grip ribs
        factor = np.where(pid == 1, _stripes(x, 8.0, 0.7, 1.0), factor)
        return np.concatenate([_shade(palette[i], factor[pid == i]) for i in range(len(palette))])

    return _finish(3, "driller", [body, chuck, bit, handle, battery], colour)


def _can_texture(size: int = 128) -> np.ndarray:
    """Procedural 128x128 can texture: label (red, white band, pseudo text, checker) + lid metal.

    Rows 0..size/4 (top of the image, v in [0.75, 1]) hold the metal used by the lids.
    """
    h = w = size
    img = np.zeros((h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    lid_rows = h // 4
    metal = 170 + 40 * np.cos(np.hypot(xx - w / 2, yy - lid_rows / 2) / 2.0)
    img[:lid_rows] = np.stack([metal, metal, metal * 1.03], -1)[:lid_rows].clip(0, 255).astype(np.uint8)
    label = yy >= lid_rows
    img[label] = (200, 30, 35)
    band = (yy >= lid_rows + 30) & (yy < lid_rows + 56)
    img[band] = (245, 245, 240)
    rng = np.random.default_rng(20240611)  # fixed seed: deterministic pseudo-text blocks
    for row in (lid_rows + 34, lid_rows + 45):
        x = 4
        while x < w - 8:
            wl = int(rng.integers(3, 9))
            img[row : row + 7, x : x + wl] = (20, 20, 25)
            x += wl + int(rng.integers(2, 4))
    checker = (yy >= h - 16) & ((((xx // 8) + (yy // 8)) % 2) == 0)
    img[checker] = (250, 210, 40)
    diag = (yy >= lid_rows + 4) & (yy < lid_rows + 24) & (((xx + yy) // 6) % 2 == 0)
    img[diag] = (120, 10, 20)
    return img


def _can():
    radius, height, ns, nz = 40.0, 130.0, 64, 15
    tex = _can_texture(128)
    lid_v0 = 0.75
    # side: ns + 1 columns so the seam has u = 0 and u = 1 on separate vertices
    theta = np.arange(ns + 1) * (2 * np.pi / ns)
    zs = np.arange(nz + 1) / nz * height
    T, Z = np.meshgrid(theta, zs, indexing="ij")
    side_v = np.stack([radius * np.cos(T), radius * np.sin(T), Z], -1).reshape(-1, 3)
    side_uv = np.stack([T / (2 * np.pi), Z / height * lid_v0], -1).reshape(-1, 2)
    idx = np.arange((ns + 1) * (nz + 1)).reshape(ns + 1, nz + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    side_f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    verts, uvs, faces = [side_v], [side_uv], [side_f]
    offset = len(side_v)
    # lids: centre + 3 rings, uv inside the metal strip (a disc of radius 14 px around its centre)
    th = np.arange(ns) * (2 * np.pi / ns)
    rings = np.array([1.0 / 3.0, 2.0 / 3.0, 1.0])
    for z, up in ((height, True), (0.0, False)):
        pts = [np.array([[0.0, 0.0, z]])]
        uv = [np.array([[0.5, 0.875]])]
        for rho in rings:
            pts.append(np.stack([rho * radius * np.cos(th), rho * radius * np.sin(th), np.full(ns, z)], -1))
            uv.append(np.stack([0.5 + 14 / 128 * rho * np.cos(th), 0.875 + 14 / 128 * rho * np.sin(th)], -1))
        ring_idx = [np.arange(ns) + 1 + i * ns for i in range(len(rings))]
        f = [np.stack([np.zeros(ns, int), ring_idx[0], np.roll(ring_idx[0], -1)], 1)]
        for r0, r1 in zip(ring_idx[:-1], ring_idx[1:]):
            f.append(np.stack([r0, r1, np.roll(r1, -1)], 1))
            f.append(np.stack([r0, np.roll(r1, -1), np.roll(r0, -1)], 1))
        f = np.concatenate(f)
        if not up:
            f = f[:, ::-1]
        p = np.concatenate(pts)
        verts.append(p)
        uvs.append(np.concatenate(uv))
        faces.append(f + offset)
        offset += len(p)
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    out = _finish(4, "can", [mesh], None)
    out["uv"] = np.concatenate(uvs)
    out["texture"] = tex
    return out


def _lamp():
    base = _lathe([(0, 0), (55, 0), (55, 10), (48, 16), (0, 16)], 48, 6.0)
    stick = _cylinder(6.0, 150.0, 20, translation_matrix((-30.0, 0.0, 15.0)), step=12.0)
    arm_dir = np.array([np.sin(np.radians(55)), 0.0, np.cos(np.radians(55))])
    arm_start = np.array([-30.0, 0.0, 160.0])
    arm_len = 120.0
    arm = _cylinder(5.0, arm_len, 20, _place(arm_dir, arm_start), step=12.0)
    joint = _sphere(9.0, 2, arm_start)
    tip = arm_start + arm_dir * arm_len
    shade_axis = np.array([0.35, 0.0, -1.0])
    shade = _lathe(
        [(0, 0), (48, 0), (40, 14), (22, 52), (0, 58)], 48, 6.0, _place(-shade_axis, tip + shade_axis * 0.9 * 50)
    )
    palette = np.array([[45, 45, 50], [190, 190, 198], [190, 190, 198], [120, 120, 128], [200, 40, 40]])

    def colour(v, pid):
        x, y, z = v.T
        factor = 0.8 + 0.2 * (z - z.min()) / np.ptp(z)
        factor = np.where(pid == 4, _stripes(z + 0.3 * x, 12.0, 0.7, 1.0), factor)
        factor = np.where(pid == 0, _stripes(np.hypot(x + 0.0, y), 9.0, 0.7, 1.0), factor)
        return np.concatenate([_shade(palette[i], factor[pid == i]) for i in range(len(palette))])

    return _finish(5, "lamp", [base, stick, arm, joint, shade], colour)


def _eggbox():
    # Everything is placed symmetrically about the z axis; colours use |x|, |y|, z and radius only,
    # so the 180 degree rotation about z maps vertices AND colours onto themselves.
    box = _grid_box((165.0, 110.0, 40.0), 11.0, (0.0, 0.0, 20.0))
    cups = [_sphere(19.0, 2, (x, y, 36.0)) for x in (-52.0, 0.0, 52.0) for y in (-27.0, 27.0)]
    latch = _grid_box((20.0, 8.0, 10.0), 5.0, (0.0, 0.0, 45.0))  # centred ridge between the cups
    cardboard, cup = np.array([150, 160, 175]), np.array([205, 170, 150])

    def colour(v, pid):
        x, y, z = np.abs(v[:, 0]), np.abs(v[:, 1]), v[:, 2]
        zr = z - z.min()
        pattern = (0.8 + 0.2 * np.cos(2 * np.pi * x / 44.0) * np.cos(2 * np.pi * y / 36.0)) * (
            0.8 + 0.2 * zr / np.ptp(zr)
        )
        pattern = np.where((pid == 0) & (zr < 12.0), 0.65 * pattern, pattern)  # darker bottom strip
        cup_r = np.hypot(np.minimum(np.abs(x - 52.0), x), y - 27.0)  # distance to the cup's axis
        pattern = np.where((pid >= 1) & (pid <= 6), 0.75 + 0.25 * _stripes(cup_r + z, 9.0, 0.6, 1.0), pattern)
        base = np.where(((pid >= 1) & (pid <= 6))[:, None], cup, cardboard)
        base = np.where((pid == 7)[:, None], np.array([60, 70, 90]), base)
        return np.clip(np.round(base * pattern[:, None]), 0, 255).astype(np.uint8)

    return _finish(6, "eggbox", [box, *cups, latch], colour, symmetries_discrete=[ROT_Z_180])


def _glue():
    prof = [(0, 0), (26, 0), (28, 8), (28, 110), (12, 128), (12, 132), (0, 132)]
    body = _lathe(prof, 48, 6.0)
    body.vertices = body.vertices * np.array([1.0, 0.62, 1.0])
    cap = _lathe([(0, 0), (13, 0), (13, 22), (4, 30), (2.5, 52), (0, 53)], 48, 5.0, translation_matrix((0, 0, 131.0)))
    white, orange, blue = np.array([238, 238, 232]), np.array([245, 140, 20]), np.array([30, 90, 200])

    def colour(v, pid):
        ax, ay, z = np.abs(v[:, 0]), np.abs(v[:, 1]), v[:, 2]
        zr = z - z.min()
        label = (pid == 0) & (zr > 30) & (zr < 95)
        base = np.where(label[:, None], blue, white)
        base = np.where((pid == 1)[:, None], orange, base)
        factor = np.where(label, _stripes(ax, 14.0, 0.7, 1.0) * _stripes(zr, 16.0, 0.85, 1.0), 0.9 + 0.1 * ay / 18.0)
        factor = np.where(pid == 1, _stripes(zr, 5.0, 0.75, 1.0), factor)
        return np.clip(np.round(base * factor[:, None]), 0, 255).astype(np.uint8)

    return _finish(7, "glue", [body, cap], colour, symmetries_discrete=[ROT_Z_180])


def _bowl():
    prof = [(0, 0), (38, 0), (40, 4), (58, 22), (72, 42), (76, 58), (71, 58), (67, 44), (54, 26), (36, 9), (0, 9)]
    bowl = _lathe(prof, 64, 5.0)
    glaze, rim = np.array([90, 160, 150]), np.array([240, 235, 220])

    def colour(v, pid):
        z = v[:, 2]
        r = np.round(np.hypot(v[:, 0], v[:, 1]), 3)  # radius only: colours share the z-axis symmetry
        zr = z - z.min()
        base = np.where((zr > 50)[:, None], rim, glaze)
        factor = _stripes(zr + 0.25 * r, 9.0, 0.7, 1.0)
        return np.clip(np.round(base * factor[:, None]), 0, 255).astype(np.uint8)

    return _finish(
        8, "bowl", [bowl], colour, symmetries_continuous=[{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    )


def _car():
    """A toy car (front along +x): body, cabin set back, four wheels, headlights and tail lights."""
    body = _grid_box((420.0, 180.0, 70.0), 14.0, (0.0, 0.0, 70.0))
    cabin = _grid_box((210.0, 160.0, 65.0), 14.0, (-30.0, 0.0, 137.5))
    wheels = [_cylinder(38.0, 30.0, 32, _place((0.0, 1.0, 0.0), (x, y, 38.0)), step=8.0)
              for x in (135.0, -135.0) for y in (-90.0, 90.0)]
    lights = [_grid_box((8.0, 34.0, 18.0), 6.0, (x, y, 85.0)) for x in (212.0, -212.0) for y in (-60.0, 60.0)]
    palette = np.array([[185, 30, 35], [60, 90, 120], *[[25, 25, 28]] * 4, [240, 235, 200], [240, 235, 200],
                        [200, 20, 20], [200, 20, 20]])

    def colour(v, pid):
        x, y, z = v.T
        factor = 0.85 + 0.15 * np.cos(z / 20.0)
        factor = np.where(pid == 1, _stripes(x, 70.0, 0.55, 1.0), factor)  # window frames
        factor = np.where((pid >= 2) & (pid <= 5), _stripes(np.arctan2(z - 38.0, x) * 40.0, 25.0, 0.5, 1.0), factor)
        return np.concatenate([_shade(palette[i], factor[pid == i]) for i in range(len(palette))])

    return _finish(1, "car", [body, cabin, *wheels, *lights], colour)


_BUILDERS = (_duck, _mug, _driller, _can, _lamp, _eggbox, _glue, _bowl)
EXTRA_BUILDERS = {"car": _car}


def builtin_extra(name: str) -> ObjectModel:
    """An extra built-in object outside the LINEMOD-style set (``objects.source=builtin:car``), obj_id 1.

    Example: ``builtin_extra("car").name  # 'car'``.
    """
    if name not in EXTRA_BUILDERS:
        raise ValueError(f"unknown built-in object '{name}' (have: {', '.join(sorted(EXTRA_BUILDERS))})")
    return ObjectModel(**EXTRA_BUILDERS[name]())


@functools.lru_cache(maxsize=1)
def _built() -> tuple[dict, ...]:
    return tuple(b() for b in _BUILDERS)


def builtin_models() -> list[ObjectModel]:
    """The built-in stand-in objects (obj_ids 1..8), identical on every call (fresh copies).

    Example: ``names = [m.name for m in builtin_models()]  # ['duck', 'mug', ...]``.
    """
    out = []
    for spec in _built():
        kw = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in spec.items()}
        kw["info"] = _copy_info(spec["info"])
        out.append(ObjectModel(**kw))
    return out


def _copy_info(info: dict) -> dict:
    return copy.deepcopy(info)
