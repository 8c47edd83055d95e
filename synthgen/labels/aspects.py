"""Pseudo-aspect graphs of an object's view sphere (Dede 2022, thesis §4.4, §4.5.1, §4.8.1). Pure numpy.

An *aspect* is a contiguous region of the view sphere from which the object looks qualitatively the
same. Following the thesis, the object is replaced by a delegate polyhedron (the smallest enclosing
regular icosahedron, or the convex hull of the mesh), every viewpoint of a dense sphere sampling gets
a *visibility set* (which polyhedron faces it sees), and the visibility sets are merged into a fixed
number of classes ``n_aspects`` (64 in the thesis) that serve as classification targets.

Conventions (as everywhere in synthgen): poses ``(R, t)`` map ``x_cam = R @ x_model + t``; OpenCV
camera (x right, y down, z forward); millimetres. A viewpoint is a unit *direction* ``d`` in the model
frame: the camera sits at ``center + distance * d`` and looks at ``center``.

Note that with the icosahedron delegate the aspects only depend on the icosahedron (its canonical
orientation is fixed and visibility is scale invariant), so every object gets the same partition of
the view sphere; only the canonical views' distance and the keypoints (:mod:`synthgen.labels.keypoints`)
depend on the mesh. The convex-hull delegate makes the aspects object specific.
"""

from __future__ import annotations

import heapq
import json
import os
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from synthgen.geometry import look_at_rotation

__all__ = [
    "Aspect",
    "Aspects",
    "aspect_of",
    "compute_aspects",
    "enclosing_icosahedron",
    "group_aspects",
    "HullProblem",
    "hull_problem",
    "hull_visibility_sets",
    "neighbor_edges",
    "save_aspect_figure",
    "view_directions",
    "visibility_sets",
    "VisibilityBits",
]

#: Default camera distance as a multiple of the polyhedron's circumradius.
DEFAULT_DISTANCE_FACTOR = 3.0
#: Neighbours per viewpoint in the view-sphere graph used for contiguity.
DEFAULT_NEIGHBORS = 6

_PHI = (1.0 + 5.0**0.5) / 2.0
# Canonical icosahedron: vertices (0, +-1, +-phi) and cyclic permutations, circumradius sqrt(1 + phi^2).
_ICO_V = np.array(
    [[0, s1, s2 * _PHI] for s1 in (-1, 1) for s2 in (-1, 1)]
    + [[s1, s2 * _PHI, 0] for s1 in (-1, 1) for s2 in (-1, 1)]
    + [[s2 * _PHI, 0, s1] for s1 in (-1, 1) for s2 in (-1, 1)],
    dtype=np.float64,
)


def _ico_faces() -> np.ndarray:
    """The 20 triangles of the canonical icosahedron, outward (counter-clockwise) and sorted."""
    from itertools import combinations

    edge = 2.0
    tris = []
    for i, j, k in combinations(range(12), 3):
        d = [np.linalg.norm(_ICO_V[a] - _ICO_V[b]) for a, b in ((i, j), (j, k), (i, k))]
        if np.allclose(d, edge):
            a, b, c = _ICO_V[i], _ICO_V[j], _ICO_V[k]
            if np.dot(np.cross(b - a, c - a), a + b + c) < 0:
                j, k = k, j
            tris.append((i, j, k))
    return np.array(tris, dtype=np.int64)


_ICO_F = _ico_faces()


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _face_planes(V: np.ndarray, F: np.ndarray, center: np.ndarray):
    """Outward unit normals (M, 3) and offsets (M,) with ``n . x = d`` on the face plane."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(norm > 0, norm, 1.0)
    cen = (a + b + c) / 3.0
    flip = np.einsum("ij,ij->i", n, cen - center) < 0
    n[flip] *= -1
    return n, np.einsum("ij,ij->i", n, a)


def enclosing_icosahedron(vertices, center=None):
    """Smallest regular icosahedron in the canonical orientation, centred on ``center``, containing ``vertices``.

    The orientation is fixed in the object frame (vertices ``(0, +-1, +-phi)`` and their cyclic
    permutations, so the x, y and z axes pass through edge midpoints). With orientation and centre fixed, the smallest enclosing icosahedron has inradius
    ``max over faces f of max over points x of n_f . (x - center)`` (the support of the point set in
    every face direction), so it touches the mesh with at least one face plane.

    Returns ``(ico_vertices (12, 3), ico_faces (20, 3))`` with outward (counter-clockwise) faces.

    Example: ``P, PF = enclosing_icosahedron(mesh.vertices)``.
    """
    X = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64).reshape(3)
    n, d = _face_planes(_ICO_V, _ICO_F, np.zeros(3))
    inradius_unit = float(d[0])
    support = float(np.max((X - c) @ n.T)) if len(X) else 0.0
    scale = support / inradius_unit if support > 0 else 1e-9
    return _ICO_V * scale + c, _ICO_F.copy()


def view_directions(n: int) -> np.ndarray:
    """``n`` unit directions spread evenly over the sphere (Fibonacci lattice), deterministic.

    Point ``i`` has ``z = 1 - (2 i + 1) / n`` (so the order runs from the north pole down) and longitude
    ``i`` times the golden angle.

    Example: ``D = view_directions(2562)``.
    """
    n = int(n)
    if n < 1:
        raise ValueError("view_directions needs n >= 1")
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    lon = i * np.pi * (3.0 - 5.0**0.5)
    return np.stack([r * np.cos(lon), r * np.sin(lon), z], axis=1)


def _look_at_batch(dirs: np.ndarray) -> np.ndarray:
    """(n, 3, 3) world-to-camera rotations of cameras at ``d`` looking at the origin (as geometry.look_at_rotation)."""
    z = -_unit(dirs)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), z.shape).copy()
    par = np.abs(z[:, 2]) > 1 - 1e-9
    up[par] = (0.0, 1.0, 0.0)
    x = _unit(np.cross(z, up))
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _poly_center(poly_vertices: np.ndarray) -> np.ndarray:
    return poly_vertices.mean(axis=0)


def _default_distance(poly_vertices: np.ndarray, center: np.ndarray) -> float:
    return DEFAULT_DISTANCE_FACTOR * float(np.max(np.linalg.norm(poly_vertices - center, axis=1)))


def visibility_sets(poly_vertices, poly_faces, directions, theta: float = 0.2, distance=None, center=None):
    """Thesis §4.4 visibility sets: which polyhedron faces each viewpoint sees.

    For viewpoint ``d`` the camera sits at ``center + distance * d`` (``center`` defaults to the mean of
    the polyhedron vertices, ``distance`` to ``DEFAULT_DISTANCE_FACTOR`` times its circumradius) and
    looks at the centre. Faces are projected perspectively onto the image plane; among front-facing
    faces the one with the largest projected area is the *anchor*, and a front-facing face is visible
    when its projected area is at least ``theta`` times the anchor's. Vectorized over views.

    Returns a bool array (n_views, n_faces).

    Example: ``vis = visibility_sets(*enclosing_icosahedron(V), view_directions(2562), theta=0.2)``.
    """
    P = np.asarray(poly_vertices, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(poly_faces, dtype=np.int64).reshape(-1, 3)
    D = _unit(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
    c = _poly_center(P) if center is None else np.asarray(center, float).reshape(3)
    dist = _default_distance(P, c) if distance is None else float(distance)
    n_f, d_f = _face_planes(P, F, c)
    out = np.zeros((len(D), len(F)), dtype=bool)
    chunk = max(1, 2_000_000 // max(1, len(F)))
    for s in range(0, len(D), chunk):
        d = D[s : s + chunk]
        cams = c + dist * d  # (n, 3)
        R = _look_at_batch(d)
        pc = np.einsum("nij,nvj->nvi", R, P[None] - cams[:, None])  # (n, Vp, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[..., :2] / pc[..., 2:3]
        tri = uv[:, F]  # (n, M, 3, 2)
        e1 = tri[:, :, 1] - tri[:, :, 0]
        e2 = tri[:, :, 2] - tri[:, :, 0]
        area = 0.5 * np.abs(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])
        front = (cams @ n_f.T - d_f[None]) > 0
        ok = front & np.all(pc[:, F, 2] > 0, axis=2) & np.isfinite(area)
        a = np.where(ok, area, 0.0)
        anchor = a.max(axis=1, keepdims=True)
        out[s : s + chunk] = ok & (a >= theta * anchor) & (anchor > 0)
    return out


# --------------------------------------------------------------------------------------------------
# Convex-hull delegate (§4.8.1): ray visibility of hull vertices.
#
# The per-view flags are bit-packed tables (rows x views, np.packbits order along the views), so
# unions over incident faces and the "two of three vertices" rule are byte operations on whole rows.

#: Triangles of the float32 ray-casting scene are grown in their planes by this fraction of the hull
#: radius, so the scene reports every triangle that the exact float64 segment test could hit.
GROW = 1e-4
#: Casts per segment before it is tested against every triangle instead (near misses, grazing rays).
MAX_CASTS = 8
#: Float32 results within this fraction of the largest term of the true value are recomputed in float64.
FLOAT32_MARGIN = 3e-6
_BLOCK = 1 << 18  # elements per block of the dense (rows x views) products
ROW_BLOCK = 64  # rows per block of similar planes in _above_bits
#: Most threads :func:`hull_visibility_sets` splits its views over by default.
MAX_THREADS = 4


def _groups(keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of ``keys`` (values in 0..n-1): ``(order, ptr)``, group g is ``order[ptr[g]:ptr[g + 1]]`` (positions into keys)."""
    order = np.argsort(keys, kind="stable")
    return order, np.searchsorted(keys[order], np.arange(n + 1))


def _byte_order(points: np.ndarray) -> np.ndarray:
    """Permutation putting ``points`` in runs of 8 close ones (recursive halving along the widest axis).

    Example: ``perm = _byte_order(view_directions(5000))``.
    """
    order, stack = [], [np.arange(len(points))]
    while stack:
        idx = stack.pop()
        if len(idx) <= 8:
            order.append(idx)
            continue
        X = points[idx]
        srt = idx[np.argsort(X[:, int(np.argmax(X.max(axis=0) - X.min(axis=0)))], kind="stable")]
        k = max(8, 8 * (len(idx) // 16))  # the first part a multiple of 8
        stack += [srt[k:], srt[:k]]
    return np.concatenate(order)


def _dense_above_bits(normals: np.ndarray, offsets: np.ndarray, points: np.ndarray, beta: float) -> np.ndarray:
    """Bit-packed ``normals @ points.T > offsets[:, None]``: float32, and float64 for rows with an entry within ``beta``."""
    G = normals.astype(np.float32) @ np.ascontiguousarray(points.T, dtype=np.float32)  # C order: a fast BLAS call
    G -= offsets.astype(np.float32)[:, None]
    out = np.packbits(G > np.float32(beta), axis=1)
    unsure = np.nonzero((np.abs(G) <= np.float32(beta)).any(axis=1))[0]
    if len(unsure):
        out[unsure] = np.packbits((normals[unsure] @ points.T) > offsets[unsure, None], axis=1)
    return out


def _row_order(normals: np.ndarray, offsets: np.ndarray, reach: float) -> np.ndarray:
    """Rows in an order that keeps similar planes together (points up to ``reach`` from the origin): :func:`_above_bits`'s blocks."""
    return cKDTree(np.column_stack([normals, offsets / max(reach, 1e-300)])).indices


def _above_bits(normals: np.ndarray, offsets: np.ndarray, points: np.ndarray, order: np.ndarray | None = None) -> np.ndarray:
    """Bit-packed ``normals @ points.T > offsets[:, None]`` (rows x points), exactly as float64 decides it.

    Points go 8 to a byte (callers order them so that consecutive points are close) and rows in
    blocks of ``ROW_BLOCK`` similar normals and offsets, bounded all at once and filled in a
    block-major table (contiguous rows); a (block, byte) whose bounds decide it is filled at once,
    the others are computed (:func:`_dense_above_bits`; its float32 is trusted ``beta`` =
    ``FLOAT32_MARGIN`` times the largest term away from the threshold, far above its error).
    ``order`` (default :func:`_row_order`) is the order of the rows that makes the blocks.
    """
    n_rows, n_pts = len(normals), len(points)
    nb = (n_pts + 7) // 8
    out = np.zeros((n_rows, nb), np.uint8)
    if n_rows == 0 or n_pts == 0:
        return out
    P = np.concatenate([points, np.repeat(points[-1:], 8 * nb - n_pts, axis=0)]).reshape(nb, 8, 3)
    pc = P.mean(axis=1)  # byte centres, radii and largest |p|
    pr = np.linalg.norm(P - pc[:, None], axis=2).max(axis=1)
    pm = np.linalg.norm(P, axis=2).max(axis=1)
    beta = FLOAT32_MARGIN * (float(np.abs(normals).sum(axis=1).max()) * float(pm.max()) + float(np.abs(offsets).max()))
    if order is None:  # the blocks only decide how much is computed, never a bit
        order = _row_order(normals, offsets, float(pm.max()))
    n_blk = -(-n_rows // ROW_BLOCK)
    rows = np.concatenate([order, np.repeat(order[-1:], n_blk * ROW_BLOCK - n_rows)]).reshape(n_blk, ROW_BLOCK)
    N, O = normals[rows], offsets[rows]  # blocks of similar rows, (blocks, ROW_BLOCK, 3) and (blocks, ROW_BLOCK)
    nm = N.mean(axis=1)  # n . p = nm . pc + nm . (p - pc) + (n - nm) . p
    c = nm @ pc.T
    w = np.linalg.norm(nm, axis=1)[:, None] * pr + np.linalg.norm(N - nm[:, None], axis=2).max(axis=1)[:, None] * pm + beta
    full = c - w > O.max(axis=1)[:, None]
    mixed = ~full & (c + w >= O.min(axis=1)[:, None])
    by_block = np.repeat(np.where(full, np.uint8(0xFF), np.uint8(0))[:, None], ROW_BLOCK, axis=1)  # (blocks, ROW_BLOCK, bytes)
    for b in np.nonzero(mixed.any(axis=1))[0]:
        cols = np.nonzero(mixed[b])[0]
        by_block[b][:, cols] = _dense_above_bits(N[b], O[b], P[cols].reshape(-1, 3), beta)
    out = np.empty((n_rows, nb), np.uint8)
    out[order] = by_block.reshape(n_blk * ROW_BLOCK, nb)[:n_rows]
    out[:, -1] &= (0xFF << (8 * nb - n_pts)) & 0xFF  # bits past the last point stay 0
    return out


def _reduce_groups(op: np.ufunc, bits: np.ndarray, rows: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """Per group g, ``op`` (bitwise or/and) over the rows ``bits[rows[ptr[g]:ptr[g + 1]]]``; empty groups give 0.

    Runs over the j-th member of every group with more than j members (``ufunc.reduceat`` along
    rows is far slower).
    """
    out = np.zeros((len(ptr) - 1, bits.shape[1]), np.uint8)
    size = np.diff(ptr)
    for j in range(int(size.max()) if len(size) else 0):
        g = np.nonzero(size > j)[0]
        vals = bits[rows[ptr[g] + j]]
        if j == 0:
            out[g] = vals
        elif len(g) == len(out):
            op(out, vals, out=out)
        else:
            out[g] = op(out[g], vals)
    return out


def _two_of_three(bits: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Bit-packed "at least two of ``bits[tri[i, 0]]``, ``bits[tri[i, 1]]``, ``bits[tri[i, 2]]``" per row i."""
    out = np.empty((len(tri), bits.shape[1]), np.uint8)
    step = max(1, (_BLOCK * 8) // max(1, bits.shape[1]))
    for s in range(0, len(tri), step):
        a, b, c = (bits[tri[s : s + step, k]] for k in range(3))
        out[s : s + step] = (a & b) | (c & (a | b))
    return out


def _segment_hits(O: np.ndarray, D: np.ndarray, A: np.ndarray, E1: np.ndarray, E2: np.ndarray, eps: float, tol: float = 1e-9) -> np.ndarray:
    """Moller-Trumbore in float64 for pairs (segment ``O[i] -> O[i] + D[i]``, triangle ``A[i] + (E1[i], E2[i])``).

    A pair hits when ``0 <= t <= 1``, the barycentrics are within ``tol`` of the triangle (a small
    positive tol makes rays through shared edges count, i.e. blocking is conservative) and the hit
    lies farther than ``eps`` from the segment's end.
    """
    ax, ay, az = A.T
    e1x, e1y, e1z = E1.T
    e2x, e2y, e2z = E2.T
    dx, dy, dz = D.T
    px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    ok = np.abs(det) > 1e-30
    inv = 1.0 / np.where(ok, det, 1.0)
    sx, sy, sz = O[:, 0] - ax, O[:, 1] - ay, O[:, 2] - az
    u = (sx * px + sy * py + sz * pz) * inv
    qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    hit = ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t >= 0) & (t <= 1)
    return hit & ((1.0 - t) * np.linalg.norm(D, axis=1) > eps)


def _float32_slack(far: float, longest: float) -> float:
    """A bound far above the float32 errors of rays starting up to ``far`` from the scene origin, ``longest`` long."""
    return 1e-5 * (far + longest)


class _Occluder:
    """Any-hit segment queries against a triangle mesh: float32 Embree finds, float64 decides.

    Embree casts against the triangles grown in their planes by ``grow``, so it reports (at least
    the nearest of) every triangle the exact float64 test :func:`_segment_hits` could hit. Every
    reported triangle is checked exactly, together with the triangles sharing a vertex with it (a
    ray through a shared edge may be reported on the wrong side); an unconfirmed report is stepped
    past and the segment cast again. A segment with no report is unblocked; one still open after
    ``MAX_CASTS`` casts is tested against every triangle.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, grow: float):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.V, self.F = vertices, faces
        self.A = vertices[faces[:, 0]]
        self.E1 = vertices[faces[:, 1]] - self.A
        self.E2 = vertices[faces[:, 2]] - self.A
        self.origin = vertices.mean(axis=0)  # float32 coordinates about the middle of the mesh
        T = vertices[faces] - self.origin
        la, lb, lc = (np.linalg.norm(T[:, (k + 1) % 3] - T[:, (k + 2) % 3], axis=1) for k in range(3))
        area2 = np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1)
        per = la + lb + lc
        incenter = (la[:, None] * T[:, 0] + lb[:, None] * T[:, 1] + lc[:, None] * T[:, 2]) / np.maximum(per, 1e-300)[:, None]
        inradius = area2 / np.maximum(per, 1e-300)
        # Scaling about the incentre by 1 + grow / inradius moves every edge outward by ``grow``.
        scale = 1.0 + grow / np.maximum(inradius, grow * 1e-6)
        G = incenter[:, None] + scale[:, None, None] * (T - incenter[:, None])
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, G.astype(np.float32))
        self.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), dists=np.zeros(1, np.float32))  # commits: threads may query it at once
        order, ptr = _groups(faces.ravel(), len(vertices))
        self.vf_faces, self.vf_ptr = order // 3, ptr  # mesh vertex -> incident faces
        self.step = 1e-2 * grow
        # Original barycentrics of a hit are (1 - scale) * incentre's + scale * grown triangle's.
        self.scale = scale
        self.mu = np.stack([la, lb, lc], axis=1) / np.maximum(per, 1e-300)[:, None]
        self.mu_in = (1.0 - scale[:, None]) * self.mu  # the incentre's share
        self.h_min = area2 / np.maximum(np.max([la, lb, lc], axis=0), 1e-300)  # smallest altitude
        self.normal = np.cross(self.E1, self.E2) / np.maximum(area2, 1e-300)[:, None]

    def _near(self, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (index into ``tri``, other triangle sharing a vertex with ``tri[i]``), each pair once."""
        corner, near = _incident(self.vf_ptr, self.vf_faces, self.F[tri].ravel())
        key = np.unique((corner // 3) * len(self.F) + near)
        owner, near = key // len(self.F), key % len(self.F)
        keep = near != tri[owner]
        return owner[keep], near[keep]

    def _sure(self, tri, u, v, t, U, t_max, slack) -> np.ndarray:
        """Hits that the exact test confirms for certain: inside the original triangle and before ``t_max`` by more than the float32 error.

        The error of a float32 hit point grows as 1 / sin(angle between ray and triangle plane).
        """
        s, mu = self.scale[tri], self.mu_in[tri]
        lam = np.minimum(np.minimum(mu[:, 0] + s * (1.0 - u - v), mu[:, 1] + s * u), mu[:, 2] + s * v)  # smallest barycentric
        m = slack / np.maximum(np.abs(np.einsum("ij,ij->i", self.normal[tri], U)), 1e-12)
        return (lam * self.h_min[tri] >= m) & (t + m < t_max)

    def _exact(self, S0: np.ndarray, D: np.ndarray, tri: np.ndarray, eps: float) -> np.ndarray:
        return _segment_hits(S0, D, self.A[tri], self.E1[tri], self.E2[tri], eps)

    def _brute(self, S0: np.ndarray, D: np.ndarray, eps: float) -> np.ndarray:
        out = np.zeros(len(S0), dtype=bool)
        allt = np.arange(len(self.F))
        for i in range(len(S0)):
            out[i] = self._exact(np.broadcast_to(S0[i], (len(allt), 3)), np.broadcast_to(D[i], (len(allt), 3)), allt, eps).any()
        return out

    def blocked(self, starts: np.ndarray, ends: np.ndarray, eps: float, slack: float | None = None) -> np.ndarray:
        """Whether each segment ``start -> end`` hits a triangle farther than ``eps`` from ``end``.

        ``slack`` bounds the float32 errors of the hits (default: :func:`_float32_slack` of these
        segments); a larger one only sends more hits to the exact test. The result of a segment does
        not depend on the others.

        Example: ``_Occluder(V, F, 0.01).blocked(cams, targets, 1e-2)``.
        """
        D = ends - starts
        L = np.linalg.norm(D, axis=1)
        U = D / np.maximum(L, 1e-300)[:, None]
        t_end = L - eps + 0.1 * eps  # farthest distance from the start a hit can count at, plus float32 slack
        if slack is None:
            slack = _float32_slack(float(np.abs(starts - self.origin).max()), float(L.max()))
        out = np.zeros(len(starts), dtype=bool)
        active = np.nonzero(t_end > 0)[0]
        t0 = np.zeros(len(starts))
        U32 = U.astype(np.float32)
        for k in range(MAX_CASTS):
            if len(active) == 0:
                return out
            if k == 0 and len(active) == len(starts):  # t0 = 0: the same float32 rays, fewer copies
                O, dists, U_a = (starts - self.origin).astype(np.float32), t_end.astype(np.float32), U32
            elif k == 0:
                O, dists, U_a = (starts[active] - self.origin).astype(np.float32), t_end[active].astype(np.float32), U32[active]
            else:
                O = (starts[active] + t0[active, None] * U[active] - self.origin).astype(np.float32)
                dists, U_a = (t_end[active] - t0[active]).astype(np.float32), U32[active]
            res = self.scene.run(O, U_a, dists=dists, output=1)
            prim = np.asarray(res["primID"])
            got = prim >= 0
            seg, tri = active[got], prim[got].astype(np.int64)
            t_hit = np.asarray(res["tfar"], np.float64)[got]
            hit = self._sure(tri, np.asarray(res["u"])[got], np.asarray(res["v"])[got], t0[seg] + t_hit, U[seg], L[seg] - eps, slack)
            if not hit.all():
                hit[~hit] = self._exact(starts[seg[~hit]], D[seg[~hit]], tri[~hit], eps)
            if not hit.all():
                miss = np.nonzero(~hit)[0]
                owner, near = self._near(tri[miss])
                ok = self._exact(starts[seg[miss[owner]]], D[seg[miss[owner]]], near, eps)
                hit[miss[np.unique(owner[ok])]] = True
            out[seg[hit]] = True
            active = seg[~hit]
            t0[active] += t_hit[~hit] + self.step
            active = active[t0[active] < t_end[active]]
        if len(active):
            out[active] = self._brute(starts[active], D[active], eps)
        return out


def _face_normals_outward(V: np.ndarray, F: np.ndarray) -> np.ndarray | None:
    """Unit face normals pointing out of a closed, consistently wound mesh (None if it has no volume)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    vol = float(np.einsum("ij,ij->", V[F[:, 0]], n)) / 6.0
    if not np.isfinite(vol) or abs(vol) < 1e-300:
        return None
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n if vol > 0 else -n


def _point_triangle_dist2(p: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Squared distances from points ``p`` ((3,) or (M, 3)) to triangles ``(A, B, C)`` (M, 3) (Ericson's closest point)."""
    ab, ac = B - A, C - A
    ap, bp, cp = p - A, p - B, p - C
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        q = A + (vb / den)[:, None] * ab + (vc / den)[:, None] * ac
        cases = [
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), A + (d1 / (d1 - d3))[:, None] * ab),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), A + (d2 / (d2 - d6))[:, None] * ac),
            ((va <= 0) & (d4 >= d3) & (d5 >= d6), B + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None] * (C - B)),
            ((d1 <= 0) & (d2 <= 0), A),
            ((d3 >= 0) & (d4 <= d3), B),
            ((d6 >= 0) & (d5 <= d6), C),
        ]
    for m, x in cases:
        q = np.where(m[:, None], x, q)
    r = q - p
    return np.einsum("ij,ij->i", r, r)


def _winding_number(p: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> float:
    """Generalised winding number of point ``p`` with respect to the triangles (1 inside a closed outward mesh, 0 outside)."""
    a, b, c = A - p, B - p, C - p
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb + np.einsum("ij,ij->i", b, c) * la
    return float(np.sum(np.arctan2(num, den))) / (2.0 * np.pi)


def _apart_from_others(V: np.ndarray, F: np.ndarray, verts: np.ndarray, eps: float) -> np.ndarray:
    """Whether every mesh triangle not incident to vertex ``verts[i]`` lies farther than ``eps`` from it."""
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cen = (A + B + C) / 3.0
    rad = np.sqrt(np.max([np.einsum("ij,ij->i", X - cen, X - cen) for X in (A, B, C)], axis=0))
    big = rad > 4.0 * np.median(rad)
    small = np.nonzero(~big)[0]
    P = V[verts]
    pv, pt = [], []
    if len(small):
        lists = cKDTree(cen[small]).query_ball_point(P, eps + float(rad[small].max()))
        cnt = np.array([len(x) for x in lists], dtype=np.int64)
        pv.append(np.repeat(np.arange(len(verts)), cnt))
        pt.append(small[np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])] if cnt.sum() else np.zeros(0, np.int64))
    bigi = np.nonzero(big)[0]  # large triangles: (vertex, triangle) pairs whose eps-inflated box holds the vertex
    lo = np.minimum(np.minimum(A[bigi], B[bigi]), C[bigi]) - eps
    hi = np.maximum(np.maximum(A[bigi], B[bigi]), C[bigi]) + eps
    step = max(1, _BLOCK // max(1, len(verts)))
    for s in range(0, len(bigi), step):
        inbox = np.all((P[:, None] >= lo[None, s : s + step]) & (P[:, None] <= hi[None, s : s + step]), axis=2)
        i, j = np.nonzero(inbox)
        pv.append(i)
        pt.append(bigi[s + j])
    pv, pt = np.concatenate(pv).astype(np.int64), np.concatenate(pt).astype(np.int64)
    other = np.all(F[pt] != verts[pv][:, None], axis=1)
    pv, pt = pv[other], pt[other]
    close = _point_triangle_dist2(P[pv], A[pt], B[pt], C[pt]) <= eps * eps
    ok = np.ones(len(verts), dtype=bool)
    ok[pv[close]] = False
    return ok


def _incident(ptr: np.ndarray, members: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, member) for every member of CSR group ``keys[i]`` (``members[ptr[g]:ptr[g + 1]]``)."""
    cnt = ptr[keys + 1] - ptr[keys]
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return np.repeat(np.arange(len(keys)), cnt), members[np.repeat(ptr[keys], cnt) + k]


def _flush_vertices(V, F, HV, HF, hv2mv, n_h, d_h, tol) -> np.ndarray:
    """Hull vertices whose incident mesh faces all lie in planes of incident hull faces.

    A mesh face with the vertices of a hull face is in its plane; the others are tested vertex by vertex.
    """
    nH = len(HV)
    order, ptr = _groups(F.ravel(), len(V))
    pv, pg = _incident(ptr, order // 3, hv2mv)  # pairs (hull vertex, incident mesh face)
    if len(V) < 2**21:  # sorted vertex triples as one int64
        key = [(T[:, 0] * len(V) + T[:, 1]) * len(V) + T[:, 2] for T in (np.sort(F[pg], axis=1), np.sort(hv2mv[HF], axis=1))]
        pair_on = np.isin(key[0], key[1])
    else:
        pair_on = np.zeros(len(pv), dtype=bool)
    rest = np.nonzero(~pair_on)[0]
    horder, hptr = _groups(HF.ravel(), nH)
    rep, ph = _incident(hptr, horder // 3, pv[rest])  # (pair, incident hull face)
    g = F[pg[rest[rep]]]
    on = np.ones(len(rep), dtype=bool)
    for j in range(3):
        on &= np.abs(np.einsum("ij,ij->i", V[g[:, j]], n_h[ph]) - d_h[ph]) <= 1e3 * tol
    pair_on[rest[rep[on]]] = True
    not_flush = np.zeros(nH, dtype=bool)
    not_flush[pv[~pair_on]] = True
    return ~not_flush & (np.bincount(pv, minlength=nH) > 0)


class _Solid:
    """Exact shortcuts for a closed mesh: "the segment passes through the inside, farther than eps from its end".

    * Into the solid at the end (any vertex): if the camera is strictly behind the planes of all
      mesh faces at a vertex, the segment arrives from inside the solid's tangent cone there (a
      direction below every face plane of a vertex star lies inside it), so it crossed the surface
      farther from the vertex than the nearest non-incident triangle; valid where that distance
      exceeds ``eps`` (checked).
    * Through the inner ball: the largest ball about the view centre free of the surface, when the
      centre is inside the solid.
    """

    def __init__(self, V, F, normals, center, hv2mv, HV, eps, radius):
        self.V, self.F, self.N, self.c, self.hv2mv, self.HV, self.eps = V, F, normals, center, hv2mv, HV, eps
        self.tol = 1e-9 * radius
        order, ptr = _groups(F.ravel(), len(V))
        self.vf_faces, self.vf_ptr = order // 3, ptr
        A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        inside = abs(_winding_number(center, A, B, C)) > 0.5
        self.ball = float(np.sqrt(_point_triangle_dist2(center, A, B, C).min())) * (1 - 1e-9) if inside else 0.0

    def behind_all(self, rows: np.ndarray, cams: np.ndarray) -> np.ndarray:
        """Bit-packed (len(rows), views): camera strictly behind every mesh face plane at hull vertex ``rows[i]``."""
        mv = self.hv2mv[rows]
        owner, fj = _incident(self.vf_ptr, self.vf_faces, mv)
        n = self.N[fj]
        bits = _above_bits(-n, -np.einsum("ij,ij->i", n, self.HV[rows][owner]) + self.tol, cams)
        out = _reduce_groups(np.bitwise_and, bits, np.arange(len(fj)), np.searchsorted(owner, np.arange(len(rows) + 1)))
        out[~_apart_from_others(self.V, self.F, mv, self.eps)] = 0
        return out

    def through_ball(self, rows: np.ndarray, cams: np.ndarray) -> np.ndarray:
        """Bit-packed (len(rows), views): segment camera -> hull vertex passes through the inner ball, farther than eps from the vertex.

        Computed in float32 with margins far above its error (it only ever decides "blocked").
        """
        out = np.zeros((len(rows), (len(cams) + 7) // 8), np.uint8)
        if self.ball <= 0:
            return out
        H = (self.HV[rows] - self.c).astype(np.float32)
        Cr = (cams - self.c).astype(np.float32)
        CrT = np.ascontiguousarray(Cr.T)  # C order: a fast BLAS call
        cc = np.einsum("ij,ij->i", Cr, Cr)[None]
        hh = np.einsum("ij,ij->i", H, H)[:, None]
        r2 = np.float32(self.ball**2 * (1 - 1e-4))
        slack = np.float32(self.eps + 1e-4 * float(np.sqrt(cc.max())))
        step = max(1, _BLOCK // max(1, len(cams)))
        for s in range(0, len(rows), step):
            g = H[s : s + step] @ CrT  # h . C
            dd = hh[s : s + step] - 2 * g + cc  # |h - C|^2
            t = np.clip((cc - g) / dd, 0, 1)  # closest point C + t (h - C) to the centre
            q2 = cc + 2 * t * (g - cc) + t * t * dd
            out[s : s + step] = np.packbits((q2 < r2) & ((1 - t) * np.sqrt(dd) > slack), axis=1)
        return out


def _flip_anti_diagonal(x: np.ndarray) -> np.ndarray:
    """Each uint64 as an 8x8 bit matrix (bit 8r + c: row r, column c) flipped about its anti-diagonal, (r, c) -> (7 - c, 7 - r)."""
    t = x ^ (x << np.uint64(36))
    x ^= np.uint64(0xF0F0F0F00F0F0F0F) & (t ^ (x >> np.uint64(36)))
    t = np.uint64(0xCCCC0000CCCC0000) & (x ^ (x << np.uint64(18)))
    x ^= t ^ (t >> np.uint64(18))
    t = np.uint64(0xAA00AA00AA00AA00) & (x ^ (x << np.uint64(9)))
    x ^= t ^ (t >> np.uint64(9))
    return x


def _transpose_bits(bits: np.ndarray, n_cols: int, cols: np.ndarray, table: np.ndarray | None = None) -> np.ndarray:
    """The bit-packed transpose of a bit-packed (rows, bytes) table, its column j written to output row ``cols[j]``.

    The output is ``table`` when given (its other rows are left as they are), else a new (n_cols, ceil(rows / 8)) table.

    Output row ``cols[j]`` is ``np.packbits`` of bit j of every input row. Eight input rows and one byte
    of columns make an 8x8 bit block, one uint64 whose anti-diagonal flip is the block of the output
    (the bytes run along the rows, the bits from the most significant one, as np.packbits orders them);
    blocks of 512 rows keep the strided reads in cache.
    """
    n_rows, n_bytes = bits.shape
    groups = -(-n_rows // 8)
    if groups * 8 != n_rows:
        bits = np.concatenate([bits, np.zeros((groups * 8 - n_rows, n_bytes), np.uint8)])
    by_group = bits.reshape(groups, 8, n_bytes)
    out = np.empty((n_bytes * 8, groups), np.uint8)
    for g0 in range(0, groups, 64):
        g1 = min(groups, g0 + 64)
        words = np.ascontiguousarray(by_group[g0:g1].transpose(0, 2, 1)).view("<u8")[..., 0]  # byte k: row 8g + k
        flipped = _flip_anti_diagonal(words).view(np.uint8).reshape(g1 - g0, n_bytes, 8)  # byte j: column 8b + j
        out[:, g0:g1] = flipped.transpose(1, 2, 0).reshape(n_bytes * 8, g1 - g0)
    if table is None:
        table = np.empty((n_cols, groups), np.uint8)
    table[cols] = out[:n_cols]
    return table


class _StageClock:
    """CPU seconds (``clock``: ``time.process_time``, or ``time.thread_time`` in a worker thread) between laps, added into ``stages`` when it is a dict."""

    def __init__(self, stages: dict | None, clock=time.process_time):
        self.stages, self.clock = stages, clock
        self.t = clock()

    def lap(self, name: str, **counts) -> None:
        """Add the CPU seconds since the last lap under ``name`` (and ``counts`` as given)."""
        if self.stages is not None:
            t = self.clock()
            self.stages[name] = self.stages.get(name, 0.0) + t - self.t
            self.stages.update(counts)
            self.t = t

    def skip(self) -> None:
        """Start the next lap now, without counting the time since the last one (worker threads count theirs)."""
        self.t = self.clock()

    def add(self, others: list[dict]) -> None:
        """Add the seconds of other clocks' ``stages`` dicts (worker threads) into ``stages``."""
        if self.stages is not None:
            for other in others:
                for name, sec in other.items():
                    self.stages[name] = self.stages.get(name, 0.0) + sec


def _unpack_pairs(bits: np.ndarray, n_views: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, view) indices of the set bits of a bit-packed table (views past ``n_views`` are padding, 0), by row then view."""
    rows = np.nonzero(bits.any(axis=1))[0]
    r, b = np.nonzero(bits[rows])  # only the nonzero bytes are unpacked
    c, k = np.nonzero(np.unpackbits(bits[rows[r], b][:, None], axis=1))
    return rows[r[c]], 8 * b[c] + k


@dataclass
class HullProblem:
    """A mesh (duplicate vertices merged), its convex hull and the settings of :func:`hull_visibility_sets`.

    Attributes: ``mesh`` (trimesh), ``V``/``F`` its vertices and faces, ``HV``/``HF`` the hull's,
    ``D`` unit view directions, ``c`` centre, ``radius`` hull radius about it, ``dist`` camera
    distance, ``eps`` end tolerance of the segments, ``tol`` coincidence tolerance, ``hv2mv`` hull
    vertex -> mesh vertex, ``watertight``, ``n_h``/``d_h`` outward hull face planes.

    Example: ``p = hull_problem(V, F, view_directions(500)); p.HF.shape``.
    """

    mesh: object
    V: np.ndarray
    F: np.ndarray
    HV: np.ndarray
    HF: np.ndarray
    D: np.ndarray
    c: np.ndarray
    radius: float
    dist: float
    eps: float
    tol: float
    hv2mv: np.ndarray
    watertight: bool
    n_h: np.ndarray
    d_h: np.ndarray


def _convex_hull(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(vertices, faces, index)`` of ``mesh.convex_hull`` (trimesh's qhull call and outward winding), without building its Trimesh.

    ``index`` gives each hull vertex's position in ``mesh.vertices`` (None when trimesh built the hull).

    trimesh orients qhull's triangles away from the area-weighted centre, then builds a processed
    mesh and repairs its winding if needed; when ``mesh`` is processed (its vertices merged, so the
    hull's are too) and the oriented triangles already form a closed, consistently wound surface of
    positive volume (every directed edge once, its reverse present), that mesh has the same vertices
    and faces, so it is skipped. Otherwise ``mesh.convex_hull`` is used.
    """
    from scipy.spatial import ConvexHull
    from scipy.spatial._qhull import QhullError
    from trimesh import convex, triangles, util

    points = np.asarray(mesh.vertices)
    try:
        hull = ConvexHull(points, qhull_options=str(convex.QHULL_DEFAULT))
    except QhullError:
        return (*_trimesh_hull(mesh), None)
    vid = np.sort(hull.vertices)
    mask = np.zeros(len(hull.points), dtype=np.int64)
    mask[vid] = np.arange(len(vid))
    faces, vertices = mask[hull.simplices], hull.points[vid].copy()
    crosses = triangles.cross(vertices[faces])
    normals, valid = util.unitize(crosses, check_valid=True)
    faces, crosses = faces[valid], crosses[valid]
    centers = vertices[faces].mean(axis=1)
    centroid = np.average(centers, weights=triangles.area(crosses=crosses), axis=0)
    backwards = util.diagonal_dot(normals, centers - centroid) < 0.0
    faces[backwards] = np.fliplr(faces[backwards])
    n = len(vertices)
    directed = (faces * n + np.roll(faces, -1, axis=1)).ravel()
    reverse = (np.roll(faces, -1, axis=1) * n + faces).ravel()
    closed = len(np.unique(directed)) == len(directed) and np.array_equal(np.sort(directed), np.sort(reverse))
    volume = float(np.einsum("ij,ij->", vertices[faces[:, 0]], np.cross(vertices[faces[:, 1]], vertices[faces[:, 2]])))
    distinct = bool(mesh.metadata.get("processed"))  # vertices already merged: the hull's processing merges nothing
    if not (closed and volume > 0 and distinct):
        return (*_trimesh_hull(mesh), None)
    return vertices, faces.astype(np.int64), vid.astype(np.int64)


def _trimesh_hull(mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices, faces)`` of ``mesh.convex_hull``."""
    hull = mesh.convex_hull
    return np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64)


def hull_problem(mesh_vertices, mesh_faces, directions, distance=None, eps=None, center=None) -> HullProblem:
    """Set up :class:`HullProblem` (arguments as :func:`hull_visibility_sets`).

    Example: ``p = hull_problem(mesh.vertices, mesh.faces, view_directions(500))``.
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(mesh_vertices, np.float64), np.asarray(mesh_faces, np.int64), process=True)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    HV, HF, index = _convex_hull(mesh)
    c = np.zeros(3) if center is None else np.asarray(center, np.float64).reshape(3)
    radius = float(np.max(np.linalg.norm(HV - c, axis=1)))
    tol = 1e-7 * radius
    # Hull vertex -> mesh vertex (qhull picks input points; merged mesh has unique positions).
    dmin, hv2mv = (np.zeros(len(HV)), index) if index is not None else cKDTree(V).query(HV)
    n_h, d_h = _face_planes(HV, HF, _poly_center(HV))  # orient by an interior point
    return HullProblem(
        mesh=mesh,
        V=V,
        F=F,
        HV=HV,
        HF=HF,
        D=_unit(np.asarray(directions, np.float64).reshape(-1, 3)),
        c=c,
        radius=radius,
        dist=_default_distance(HV, c) if distance is None else float(distance),
        eps=1e-4 * radius if eps is None else float(eps),
        tol=tol,
        hv2mv=hv2mv,
        watertight=bool(mesh.is_watertight) and bool(np.all(dmin <= tol)),
        n_h=n_h,
        d_h=d_h,
    )


def _view_parts(n_views: int, n_parts: int) -> list[tuple[int, int]]:
    """Split views ``0..n_views`` into up to ``n_parts`` runs ``(start, stop)`` of whole bytes (8 views)."""
    n_bytes = (n_views + 7) // 8
    edges = np.unique(np.linspace(0, n_bytes, max(1, min(n_parts, n_bytes)) + 1).round().astype(int))
    return [(8 * int(a), min(n_views, 8 * int(b))) for a, b in zip(edges[:-1], edges[1:])]


def _default_threads() -> int:
    """Threads for :func:`hull_visibility_sets`: the CPUs this process may use, at most ``MAX_THREADS``."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(MAX_THREADS, n))


class _HullViews:
    """The view-independent parts of :func:`hull_visibility_sets` and its steps on a run of views.

    Every step works on the views ``start..stop`` alone (whole bytes of the bit tables), so runs can
    go to separate threads (numpy and Embree release the GIL) and give the same bits as one run.
    """

    def __init__(self, p: HullProblem):
        self.p = p
        self.perm = _byte_order(p.D)  # views reordered so that each byte of the bit tables holds 8 neighbours
        self.cams = p.c + p.dist * p.D[self.perm]
        nH = len(p.HV)
        self.flush = _flush_vertices(p.V, p.F, p.HV, p.HF, p.hv2mv, p.n_h, p.d_h, p.tol) if p.watertight else np.zeros(nH, dtype=bool)
        order, self.ptr = _groups(p.HF.ravel(), nH)
        self.vf_faces = order // 3  # hull vertex -> incident hull faces
        self.mixed = np.nonzero(~self.flush[p.HF].all(axis=1))[0]  # faces of flush vertices only are decided either way
        self.face_order = _row_order(p.n_h, p.d_h, float(np.linalg.norm(self.cams, axis=1).max()))  # shared by all runs
        self._solid, self._lock = None, threading.Lock()

    @property
    def solid(self) -> "_Solid | None":
        """The solid shortcuts of a watertight, consistently wound mesh (None otherwise), built on first use."""
        with self._lock:
            if self._solid is None:
                p = self.p
                normals = _face_normals_outward(p.V, p.F) if p.watertight and p.mesh.is_winding_consistent else None
                self._solid = False if normals is None else _Solid(p.V, p.F, normals, p.c, p.hv2mv, p.HV, p.eps, p.radius)
            return self._solid or None

    def decide(self, part: tuple[int, int], stages: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(reach, hi, vi)``: the bit table (hull vertices x views of ``part``) reachable by the shortcuts, and the (vertex, view) pairs still to cast."""
        clock = _StageClock(stages, time.thread_time)
        p, cams = self.p, self.cams[part[0] : part[1]]
        nV = len(cams)
        pad = np.full((1, (nV + 7) // 8), 0xFF, np.uint8)  # masks the real views (packbits pads the last byte)
        pad[0, -1] = (0xFF << (8 * pad.shape[1] - nV)) & 0xFF
        reach = _reduce_groups(np.bitwise_or, _above_bits(p.n_h, p.d_h, cams, self.face_order), self.vf_faces, self.ptr)  # vertices of front-facing faces
        clock.lap("front")
        todo = np.zeros_like(reach)  # (vertex, view) pairs still to decide
        if len(self.mixed):
            HF = p.HF[self.mixed]
            blocked = ~reach & np.where(self.flush[:, None], pad, np.uint8(0))
            open_f = np.zeros((len(p.HF), pad.shape[1]), np.uint8)
            open_f[self.mixed] = ~_two_of_three(reach, HF) & ~_two_of_three(blocked, HF)
            todo = _reduce_groups(np.bitwise_or, open_f, self.vf_faces, self.ptr) & ~reach & ~blocked & pad
        solid = self.solid if todo.any() else None
        if solid is not None:
            rows = np.nonzero(todo.any(axis=1))[0]
            todo[rows] &= ~solid.behind_all(rows, cams)
            rows = rows[todo[rows].any(axis=1)]
            todo[rows] &= ~solid.through_ball(rows, cams)
        clock.lap("solid")
        hi, vi = _unpack_pairs(todo, nV)
        clock.lap("cast")
        return reach, hi, vi

    def finish(self, part: tuple[int, int], reach: np.ndarray, hi: np.ndarray, vi: np.ndarray, occ, slack: float, table: np.ndarray,
               stages: dict) -> None:
        """Write the bit-packed visibility rows of the views of ``part`` into ``table`` (views x hull faces) once the pairs ``(hi, vi)`` are cast."""
        clock = _StageClock(stages, time.thread_time)
        if len(hi):
            cams = self.cams[part[0] : part[1]]
            free = ~occ.blocked(cams[vi], self.p.HV[hi], self.p.eps, slack)
            np.bitwise_or.at(reach, (hi[free], vi[free] >> 3), (0x80 >> (vi[free] & 7)).astype(np.uint8))
        clock.lap("cast")
        _transpose_bits(_two_of_three(reach, self.p.HF), part[1] - part[0], self.perm[part[0] : part[1]], table)
        clock.lap("table")

    def cast_slack(self, parts, decided, origin: np.ndarray) -> float:
        """The float32 slack of :meth:`_Occluder.blocked` for all segments to cast: the used cameras' largest
        distance from ``origin`` and, for the longest segment, its triangle-inequality bound (that distance plus
        the used hull vertices' largest one). A larger slack only sends more hits to the exact test, so the
        result does not depend on it; the bound needs no pass over the segments."""
        far, hv_far = 0.0, 0.0
        for (a, b), (_, hi, vi) in zip(parts, decided):
            if len(hi):
                cams, verts = np.zeros(b - a, bool), np.zeros(len(self.p.HV), bool)
                cams[vi], verts[hi] = True, True
                far = max(far, float(np.abs(self.cams[a:b][cams] - origin).max()))
                hv_far = max(hv_far, float(np.linalg.norm(self.p.HV[verts] - origin, axis=1).max()))
        return _float32_slack(far, far * np.sqrt(3.0) + hv_far)


def _build_occluder(p: HullProblem, stages: dict) -> "_Occluder":
    """The :class:`_Occluder` of ``p``'s mesh, its thread's CPU seconds added to ``stages["cast"]``."""
    clock = _StageClock(stages, time.thread_time)
    occ = _Occluder(p.V, p.F, GROW * p.radius)
    clock.lap("cast")
    return occ


def _run_parts(fn, parts, threads: int) -> list:
    """``[fn(part) for part in parts]``, on up to ``threads`` threads."""
    if threads <= 1 or len(parts) <= 1:
        return [fn(part) for part in parts]
    with ThreadPoolExecutor(min(threads, len(parts))) as ex:
        return list(ex.map(fn, parts))


def hull_visibility_sets(mesh_vertices, mesh_faces, directions, distance=None, eps=None, center=None, return_hull=False,
                         stages: dict | None = None, packed: bool = False, threads: int | None = None):
    """Thesis §4.8.1 visibility sets on the convex hull: a hull face is visible when >= 2 of its vertices are reachable.

    The delegate polyhedron is the convex hull of the mesh (trimesh/qhull). From viewpoint ``d`` (camera
    at ``center + distance * d``, ``center`` defaulting to the model origin, default distance
    ``DEFAULT_DISTANCE_FACTOR`` times the hull radius about the centre) a hull vertex is *reachable*
    when the segment from the camera centre to it hits no mesh triangle farther than ``eps`` (default
    1e-4 times the hull radius) from the vertex; a hull face is visible when at least two of its three
    vertices are reachable. As the thesis notes this is crude: besides the front-facing hull faces it also marks the ring of back faces that share a
    silhouette edge (their two silhouette vertices are reachable), and faces seen through concavities.

    Exact shortcuts decide most (view, vertex) pairs on bit-packed tables, all views at once:

    * a vertex of a front-facing hull face is reachable (the segment stays outside the hull, which
      contains the mesh);
    * for a watertight mesh, a vertex whose incident mesh faces all lie on the hull boundary and that
      has no front-facing hull face is blocked (the segment reaches it from inside the solid);
    * faces already decided by two reachable or two blocked vertices need no more tests;
    * for a watertight mesh, a segment that arrives at its vertex from inside the solid (the camera
      behind every mesh face plane at the vertex) or passes through the largest surface-free ball
      about the centre is blocked (:class:`_Solid`).

    The remaining segments are cast with Embree against slightly grown triangles and every reported
    hit is confirmed with an exact float64 segment-triangle test (:class:`_Occluder`), so the result
    is that of the exact test on every segment. The shortcuts assume a watertight mesh has no
    self-intersections; grazing rays that re-enter the solid within ``eps`` of a flush vertex count
    as blocked. The views are split into ``threads`` runs (default: the CPUs available, at most
    ``MAX_THREADS``) worked on in parallel; the result does not depend on the split. Cost with 5000
    viewpoints: about 2-3 CPU seconds for a 100k-face torus or an 82k-face sphere (qhull 0.5-0.8 s
    of it) and 4-5 for the sphere with 2 % radial noise, where 1.5 M grazing segments are cast
    (Embree's casts and their exact confirmation about 3 s).

    Returns a bool array (n_views, n_hull_faces), a :class:`VisibilityBits` of it when ``packed`` is true
    (eight times smaller; what :func:`compute_aspects` uses), or ``(visibility, hull_vertices, hull_faces)``
    when ``return_hull`` is true. A dict passed as ``stages`` receives the CPU seconds of each step,
    summed over the threads (``hull``: the merged mesh and its hull; ``front``: flush vertices and the
    front-face test; ``solid``: decided faces and the solid shortcuts; ``cast``: the Embree casts and
    their exact confirmation; ``table``: the output) and the number of segments cast (``rays``).

    Example: ``vis, HV, HF = hull_visibility_sets(mesh.vertices, mesh.faces, view_directions(2562), return_hull=True)``.
    """
    clock = _StageClock(stages)
    p = hull_problem(mesh_vertices, mesh_faces, directions, distance, eps, center)
    clock.lap("hull")
    h = _HullViews(p)
    clock.lap("front")
    threads = _default_threads() if threads is None else max(1, int(threads))
    parts = _view_parts(len(p.D), threads)
    part_stages: list[dict] = [{} for _ in parts]  # CPU seconds of the worker threads, per part
    build_stages: dict = {}
    with ThreadPoolExecutor(1) as pool:
        # Segments are cast only where a hull face is not decided by flush vertices: build the occluder meanwhile.
        building = pool.submit(_build_occluder, p, build_stages) if len(h.mixed) else None
        decided = _run_parts(lambda k: h.decide(parts[k], part_stages[k]), range(len(parts)), threads)
        occ = building.result() if building is not None else None
    clock.skip()
    slack = 0.0
    if any(len(hi) for _, hi, _ in decided):  # only pairs of faces in h.mixed are cast, so occ was built
        slack = h.cast_slack(parts, decided, occ.origin)
    clock.lap("cast")
    part_stages.append(build_stages)
    table = np.empty((len(p.D), (len(p.HF) + 7) // 8), np.uint8)
    _run_parts(lambda k: h.finish(parts[k], *decided[k], occ, slack, table, part_stages[k]), range(len(parts)), threads)  # disjoint rows
    clock.skip()
    out = VisibilityBits(table, len(p.HF))
    if not packed:
        out = out.to_bool()
    clock.lap("table", rays=sum(len(hi) for _, hi, _ in decided))
    clock.add(part_stages)
    if return_hull:
        return out, p.HV, p.HF
    return out


# --------------------------------------------------------------------------------------------------
# Merging visibility sets into aspects.


@dataclass(frozen=True)
class VisibilityBits:
    """A (viewpoints x faces) visibility table, bit-packed along the faces (``np.packbits(vis, axis=1)``).

    Eight times smaller than the bool table; :func:`group_aspects` and :func:`build_aspects` take either.

    Example: ``vb = VisibilityBits.of(vis); assert (vb.to_bool() == vis).all()``.
    """

    bits: np.ndarray  # (n_views, ceil(n_faces / 8)) uint8
    n_faces: int

    @classmethod
    def of(cls, visibility) -> "VisibilityBits":
        """``visibility`` itself when it is a VisibilityBits, else the packed bool table."""
        if isinstance(visibility, cls):
            return visibility
        vis = np.asarray(visibility, dtype=bool)
        return cls(np.packbits(vis, axis=1), vis.shape[1])

    def rows(self, index) -> np.ndarray:
        """Bool rows ``index`` (an int array) of the table, (len(index), n_faces)."""
        return np.unpackbits(self.bits[index], axis=1, count=self.n_faces).view(bool)

    def to_bool(self) -> np.ndarray:
        """The whole bool table (n_views, n_faces)."""
        return self.rows(np.arange(len(self.bits)))


def neighbor_edges(directions, k: int = DEFAULT_NEIGHBORS) -> np.ndarray:
    """Undirected edges (E, 2), ``i < j``, of the symmetric k-nearest-neighbour graph of viewpoints.

    Example: ``E = neighbor_edges(view_directions(2562))``.
    """
    D = _unit(np.asarray(directions, np.float64).reshape(-1, 3))
    n = len(D)
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    kk = min(int(k), n - 1)
    _, idx = cKDTree(D).query(D, k=kk + 1)
    idx = idx.reshape(n, -1)
    a = np.repeat(np.arange(n), idx.shape[1] - 1)
    b = idx[:, 1:].ravel()
    e = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def _as_int(packed: np.ndarray) -> int:
    """A bit-packed row as one Python int (``&`` and ``int.bit_count`` on it are C loops over machine words)."""
    return int.from_bytes(packed.tobytes(), "big")


class _Groups:
    """Merge state: sizes, majority sets (Python-int bitsets), member counts per face and adjacency of view groups."""

    def __init__(self, packed_rows: np.ndarray, n_faces: int, row_of: np.ndarray, sizes: np.ndarray):
        self.packed_rows = packed_rows  # (U, ceil(F / 8)) unique visibility rows, np.packbits order
        self.n_faces = n_faces
        self.row_sets = [_as_int(r) for r in packed_rows]
        self.row_sizes = [x.bit_count() for x in self.row_sets]
        self.row_of = row_of  # group -> row (initial groups)
        self.size = sizes.astype(np.int64).copy()
        self.counts: dict[int, np.ndarray] = {}
        self.maj: dict[int, tuple] = {}  # merged group -> (majority set, its size)
        self.version = np.zeros(len(sizes), dtype=np.int64)
        self.alive = np.ones(len(sizes), dtype=bool)
        self.nb: list[set] = [set() for _ in range(len(sizes))]
        self.parent = np.arange(len(sizes))
        self._dtype = np.uint16 if sizes.sum() < 65535 else np.uint32

    def get_counts(self, g: int) -> np.ndarray:
        if g in self.counts:
            return self.counts[g]
        row = np.unpackbits(self.packed_rows[self.row_of[g]], count=self.n_faces)
        return row.astype(self._dtype) * self._dtype(self.size[g])

    def majority(self, g: int):
        """(majority set as an int bitset, its size): faces visible from at least half of the members."""
        if g not in self.counts:
            r = self.row_of[g]
            return self.row_sets[r], self.row_sizes[r]
        if g not in self.maj:
            m = _as_int(np.packbits(self.counts[g] >= (self.size[g] + 1) // 2))  # 2 * count >= size
            self.maj[g] = (m, m.bit_count())
        return self.maj[g]

    def score(self, a: int, b: int, overlap: float):
        (A, na), (B, nb) = self.majority(a), self.majority(b)
        m = min(na, nb)
        if m == 0:
            return 0.0, False
        inter = (A & B).bit_count()
        return inter / m, inter >= overlap * m - 1e-9

    def merge(self, a: int, b: int) -> int:
        keep, gone = min(a, b), max(a, b)
        self.counts[keep] = self.get_counts(keep) + self.get_counts(gone)
        self.counts.pop(gone, None)
        self.maj.pop(keep, None)
        self.maj.pop(gone, None)
        self.size[keep] += self.size[gone]
        self.alive[gone] = False
        self.parent[gone] = keep
        self.version[keep] += 1
        self.version[gone] += 1
        for x in self.nb[gone]:
            self.nb[x].discard(gone)
            if x != keep:
                self.nb[x].add(keep)
                self.nb[keep].add(x)
        self.nb[keep].discard(gone)
        self.nb[keep].discard(keep)
        self.nb[gone] = set()
        return keep


def _unique_rows(bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first row of each distinct row, distinct-row id of every row), ids in order of first appearance."""
    ids: dict[bytes, int] = {}
    row_id = np.array([ids.setdefault(r.tobytes(), len(ids)) for r in bits], dtype=np.int64)
    first = np.full(len(ids), len(bits), dtype=np.int64)
    np.minimum.at(first, row_id, np.arange(len(bits)))
    return first, row_id


def group_aspects(visibility, directions, n_aspects: int = 64, overlap: float = 0.8, k: int = DEFAULT_NEIGHBORS) -> np.ndarray:
    """Merge per-viewpoint visibility sets into ``n_aspects`` spatially contiguous classes (thesis §4.5.1).

    The thesis only names "a simple recursive algorithm based on the similarities of the visibility
    sets", with two sets similar when they share at least ``overlap`` (80 %) of the smaller one. This
    implementation is agglomerative and deterministic:

    1. Viewpoints are linked by the symmetric k-nearest-neighbour graph on the sphere
       (:func:`neighbor_edges`); the initial groups are the connected components of viewpoints with
       identical visibility sets, and two groups are adjacent when a graph edge joins them.
    2. A group's set is the *majority set* of its members (faces visible from at least half of them).
    3. While more than ``n_aspects`` groups remain, among the adjacent pairs whose sets are similar
       (``|A & B| >= overlap * min(|A|, |B|)``) the one with the smallest combined member count is
       merged; ties go to the higher overlap ``|A & B| / min(|A|, |B|)``, then the smallest group ids.
       (Ranking by overlap first snowballs: neighbouring sets are mostly subsets of each other, tie at
       overlap 1.0, and big groups keep absorbing; on the icosahedron it gave a 6x spread of class
       sizes against 3x for size first. Aspects are classification targets, so balance wins.)
    4. If no adjacent pair is similar any more, the smallest group (ties: smallest id) is merged into
       its most similar neighbour (ties: smaller neighbour, then smaller id), and step 3 resumes.

    Only adjacent groups merge, so every class stays connected in the viewpoint graph. If there are
    fewer initial groups than ``n_aspects``, a warning is issued and the initial groups are returned.
    Labels are renumbered ``0 .. n-1`` by each class's canonical viewpoint index (the member closest
    to the normalised mean member direction), so they are stable across runs.

    Returns labels (n_views,) int64.

    Example: ``labels = group_aspects(vis, D, n_aspects=64)``.
    """
    vis = VisibilityBits.of(visibility)
    D = _unit(np.asarray(directions, np.float64).reshape(-1, 3))
    n = len(vis.bits)
    if n_aspects < 1:
        raise ValueError("n_aspects must be >= 1")
    edges = neighbor_edges(D, k)
    first_of_row, row_id = _unique_rows(vis.bits)
    same = row_id[edges[:, 0]] == row_id[edges[:, 1]]
    e = edges[same]
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    n_comp, comp = connected_components(adj, directed=False)
    # Number components by their smallest member index.
    first = np.full(n_comp, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    order = np.argsort(first)
    rank = np.empty(n_comp, dtype=np.int64)
    rank[order] = np.arange(n_comp)
    comp = rank[comp]
    sizes = np.bincount(comp, minlength=n_comp)
    row_of = np.zeros(n_comp, dtype=np.int64)
    row_of[comp] = row_id
    G = _Groups(vis.bits[first_of_row], vis.n_faces, row_of, sizes)
    ce = np.unique(np.sort(np.stack([comp[edges[:, 0]], comp[edges[:, 1]]], axis=1), axis=1), axis=0)
    ce = ce[ce[:, 0] != ce[:, 1]]
    for a, b in ce:
        G.nb[a].add(int(b))
        G.nb[b].add(int(a))

    if n_comp < n_aspects:
        warnings.warn(f"only {n_comp} distinct contiguous visibility sets; returning {n_comp} aspects instead of {n_aspects}")

    heap: list = []
    size_heap: list = []

    def push_pair(a: int, b: int):
        sc, sim = G.score(a, b, overlap)
        if sim:
            lo, hi = min(a, b), max(a, b)
            heapq.heappush(heap, (int(G.size[a] + G.size[b]), -sc, lo, hi, int(G.version[lo]), int(G.version[hi])))

    for a, b in ce:
        push_pair(int(a), int(b))
    for g in range(n_comp):
        heapq.heappush(size_heap, (int(G.size[g]), g, 0))

    n_alive = n_comp
    while n_alive > n_aspects:
        pair = None
        while heap:
            _, _, a, b, va, vb = heapq.heappop(heap)
            if G.alive[a] and G.alive[b] and G.version[a] == va and G.version[b] == vb:
                pair = (a, b)
                break
        if pair is None:
            # No similar adjacent pair: smallest group into its most similar neighbour.
            while size_heap:
                sz, g, ver = heapq.heappop(size_heap)
                if G.alive[g] and G.version[g] == ver and G.nb[g]:
                    break
            else:  # disconnected leftovers (cannot happen on a connected graph)
                break
            best = min(G.nb[g], key=lambda x: (-G.score(g, x, overlap)[0], int(G.size[x]), x))
            pair = (g, best)
        keep = G.merge(*pair)
        n_alive -= 1
        heapq.heappush(size_heap, (int(G.size[keep]), keep, int(G.version[keep])))
        for x in sorted(G.nb[keep]):
            push_pair(keep, x)

    parent = G.parent.copy()
    while True:
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    return _renumber(parent[comp], D)


def _canonical_index(D: np.ndarray, members: np.ndarray) -> int:
    """Member viewpoint closest to the normalised mean member direction (first member if the mean vanishes)."""
    m = D[members].mean(axis=0)
    nm = np.linalg.norm(m)
    if nm < 1e-9:
        return int(members[0])
    return int(members[np.argmax(D[members] @ (m / nm))])


def _renumber(labels: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Relabel classes 0..n-1 in order of their canonical viewpoint index."""
    uniq, inv = np.unique(labels, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
    canon = np.array([_canonical_index(D, order[bounds[i] : bounds[i + 1]]) for i in range(len(uniq))])
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(canon)] = np.arange(len(uniq))
    return rank[inv.ravel()]


# --------------------------------------------------------------------------------------------------
# Aspect tables.


@dataclass
class Aspect:
    """One aspect class.

    Attributes:
        id: class id, ``0 .. n-1`` in order of ``canonical_index``.
        members: (k,) indices of the member viewpoints (into ``Aspects.directions``).
        canonical_index: the member viewpoint closest to the normalised mean member direction.
        canonical_direction: (3,) unit direction of that viewpoint (object centre -> camera, model frame).
        R_m2c: (3, 3) canonical model-to-camera rotation: OpenCV look-at from ``canonical_direction``
            towards the centre with +z up (:func:`synthgen.geometry.look_at_rotation`); with the camera at
            ``center + s * canonical_direction`` the translation is ``t_m2c = -R_m2c @ camera``.
        visibility: sorted polyhedron face ids visible from at least half of the members (majority set).

    Example: ``a = aspects.aspects[0]; a.R_m2c @ a.canonical_direction  # -> (0, 0, -1)``.
    """

    id: int
    members: np.ndarray
    canonical_index: int
    canonical_direction: np.ndarray
    R_m2c: np.ndarray
    visibility: np.ndarray


@dataclass
class Aspects:
    """Viewpoint sampling, per-viewpoint aspect labels and per-aspect data of one object.

    Attributes:
        directions: (n_views, 3) unit viewpoint directions (model frame, centre -> camera).
        labels: (n_views,) aspect id of every viewpoint.
        aspects: list of :class:`Aspect`, index = id.
        theta: visibility threshold (icosahedron delegate only; recorded but unused for the hull).
        n_views: number of viewpoints.
        polyhedron: ``"icosahedron"`` or ``"hull"``.
        overlap: set-similarity threshold used by :func:`group_aspects`.
        poly_vertices, poly_faces: the delegate polyhedron (model frame, mm).
        center: (3,) point the viewpoint cameras look at (the model origin by default).
        distance: camera distance used for the visibility sets (mm).

    Example: ``asp = compute_aspects(V, F); asp.to_json()``.
    """

    directions: np.ndarray
    labels: np.ndarray
    aspects: list
    theta: float
    n_views: int
    polyhedron: str
    overlap: float
    poly_vertices: np.ndarray
    poly_faces: np.ndarray
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    distance: float = 0.0
    _tree: object = field(default=None, init=False, repr=False, compare=False)

    @property
    def n_aspects(self) -> int:
        """Number of aspect classes.

        Example: ``compute_aspects(V, F).n_aspects  # 64``.
        """
        return len(self.aspects)

    def tree(self) -> cKDTree:
        """KD-tree on ``directions`` (built on first use and cached).

        Example: ``_, i = asp.tree().query([0, 0, 1.0])``.
        """
        if self._tree is None:
            self._tree = cKDTree(self.directions)
        return self._tree

    def to_dict(self) -> dict:
        """JSON-ready dict (rotations as 9-element row-major lists, as in BOP).

        Example: ``json.dumps(asp.to_dict())``.
        """
        return {
            "format": "synthgen-aspects",
            "version": 1,
            "units": "mm",
            "polyhedron": self.polyhedron,
            "theta": float(self.theta),
            "overlap": float(self.overlap),
            "n_views": int(self.n_views),
            "n_aspects": self.n_aspects,
            "center": [float(x) for x in self.center],
            "distance": float(self.distance),
            "poly_vertices": np.asarray(self.poly_vertices, float).tolist(),
            "poly_faces": np.asarray(self.poly_faces, int).tolist(),
            "directions": np.asarray(self.directions, float).tolist(),
            "labels": np.asarray(self.labels, int).tolist(),
            "aspects": [
                {
                    "id": int(a.id),
                    "members": np.asarray(a.members, int).tolist(),
                    "canonical_index": int(a.canonical_index),
                    "canonical_direction": np.asarray(a.canonical_direction, float).tolist(),
                    "R_m2c": np.asarray(a.R_m2c, float).reshape(9).tolist(),
                    "visibility": np.asarray(a.visibility, int).tolist(),
                }
                for a in self.aspects
            ],
        }

    def to_json(self, path=None) -> str:
        """Serialise to a JSON string; also write it to ``path`` when given.

        Example: ``asp.to_json("obj_000001_aspects/aspects.json")``.
        """
        text = json.dumps(self.to_dict())
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_dict(cls, d: dict) -> "Aspects":
        """Inverse of :meth:`to_dict`.

        Example: ``Aspects.from_dict(json.load(open("aspects.json")))``.
        """
        asp = [
            Aspect(
                id=int(a["id"]),
                members=np.asarray(a["members"], dtype=np.int64),
                canonical_index=int(a["canonical_index"]),
                canonical_direction=np.asarray(a["canonical_direction"], float),
                R_m2c=np.asarray(a["R_m2c"], float).reshape(3, 3),
                visibility=np.asarray(a["visibility"], dtype=np.int64),
            )
            for a in d["aspects"]
        ]
        return cls(
            directions=np.asarray(d["directions"], float).reshape(-1, 3),
            labels=np.asarray(d["labels"], dtype=np.int64),
            aspects=asp,
            theta=float(d["theta"]),
            n_views=int(d["n_views"]),
            polyhedron=str(d["polyhedron"]),
            overlap=float(d["overlap"]),
            poly_vertices=np.asarray(d["poly_vertices"], float).reshape(-1, 3),
            poly_faces=np.asarray(d["poly_faces"], dtype=np.int64).reshape(-1, 3),
            center=np.asarray(d.get("center", [0, 0, 0]), float),
            distance=float(d.get("distance", 0.0)),
        )

    @classmethod
    def from_json(cls, text_or_path) -> "Aspects":
        """Load from a JSON string or a path to an ``aspects.json`` file.

        Example: ``asp = Aspects.from_json(Path("aspects.json"))``.
        """
        if isinstance(text_or_path, Path) or (isinstance(text_or_path, str) and not text_or_path.lstrip().startswith("{")):
            text_or_path = Path(text_or_path).read_text()
        return cls.from_dict(json.loads(text_or_path))


def build_aspects(visibility, directions, labels, polyhedron, poly_vertices, poly_faces, theta, overlap, center, distance) -> Aspects:
    """Assemble an :class:`Aspects` table from per-viewpoint labels (canonical views, majority sets).

    Example: ``asp = build_aspects(vis, D, group_aspects(vis, D), "icosahedron", P, PF, 0.2, 0.8, np.zeros(3), 300.0)``.
    """
    vis = VisibilityBits.of(visibility)
    D = _unit(np.asarray(directions, float))
    labels = np.asarray(labels, dtype=np.int64)
    center = np.asarray(center, float).reshape(3)
    out = []
    for a in range(int(labels.max()) + 1 if len(labels) else 0):
        members = np.nonzero(labels == a)[0]
        ci = _canonical_index(D, members)
        d = D[ci]
        R = look_at_rotation(center + d, center, up=(0.0, 0.0, 1.0))
        maj = np.nonzero(2 * vis.rows(members).sum(axis=0) >= len(members))[0]
        out.append(Aspect(a, members, ci, d.copy(), R, maj))
    return Aspects(
        directions=D,
        labels=labels,
        aspects=out,
        theta=float(theta),
        n_views=len(D),
        polyhedron=polyhedron,
        overlap=float(overlap),
        poly_vertices=np.asarray(poly_vertices, float),
        poly_faces=np.asarray(poly_faces, np.int64),
        center=center,
        distance=float(distance),
    )


def compute_aspects(
    vertices,
    faces,
    n_aspects: int = 64,
    theta: float = 0.2,
    n_views: int = 2562,
    polyhedron: str = "icosahedron",
    overlap: float = 0.8,
    distance=None,
    center=None,
) -> Aspects:
    """Aspects of a mesh: delegate polyhedron, visibility sets of ``n_views`` viewpoints, merged classes.

    ``polyhedron="icosahedron"`` uses :func:`enclosing_icosahedron` and the area-ratio visibility of
    :func:`visibility_sets` (thesis §4.5.1, ``theta``); ``"hull"`` uses the mesh's convex hull and the
    ray visibility of :func:`hull_visibility_sets` (§4.8.1, ``theta`` unused). Cameras look at
    ``center`` (default: the model origin, which BOP models are centred on) from ``distance`` (default
    ``DEFAULT_DISTANCE_FACTOR`` times the polyhedron's radius about the centre).

    Example: ``asp = compute_aspects(mesh.vertices, mesh.faces, n_aspects=64, theta=0.2)``.
    """
    if n_aspects < 1:
        raise ValueError("n_aspects must be >= 1")
    if not 0 < theta <= 1:
        raise ValueError("theta must be in (0, 1]")
    V = np.asarray(vertices, float).reshape(-1, 3)
    c = np.zeros(3) if center is None else np.asarray(center, float).reshape(3)
    D = view_directions(n_views)
    if polyhedron == "icosahedron":
        P, PF = enclosing_icosahedron(V, c)
        dist = _default_distance(P, c) if distance is None else float(distance)
        vis = visibility_sets(P, PF, D, theta=theta, distance=dist, center=c)
    elif polyhedron == "hull":
        vis, P, PF = hull_visibility_sets(V, faces, D, distance=distance, center=c, return_hull=True, packed=True)
        dist = _default_distance(P, c) if distance is None else float(distance)
    else:
        raise ValueError(f"unknown polyhedron {polyhedron!r} (icosahedron or hull)")
    vis = VisibilityBits.of(vis)  # packed once for both the merge and the majority sets
    labels = group_aspects(vis, D, n_aspects=n_aspects, overlap=overlap)
    return build_aspects(vis, D, labels, polyhedron, P, PF, theta, overlap, c, dist)


def aspect_of(aspects: Aspects, R_m2c, t_m2c):
    """Aspect id(s) of pose(s): the viewpoint nearest to the camera's direction seen from the object centre.

    The camera centre in the model frame is ``-R^T t``; its direction from ``aspects.center`` (the
    model origin by default) is matched to the nearest viewpoint (cached KD-tree) and that viewpoint's
    label is returned. Accepts one pose ((3, 3) or 9-list, (3,)) -> int, or a batch ((B, 3, 3),
    (B, 3)) -> (B,) int64 array.

    Example: ``aspect_of(asp, scene_gt[0]["cam_R_m2c"], scene_gt[0]["cam_t_m2c"])``.
    """
    R = np.asarray(R_m2c, float)
    t = np.asarray(t_m2c, float)
    single = R.size == 9 and t.size == 3
    R = R.reshape(-1, 3, 3)
    t = t.reshape(-1, 3)
    cam = -np.einsum("bji,bj->bi", R, t) - aspects.center
    d = cam / np.linalg.norm(cam, axis=1, keepdims=True)
    _, idx = aspects.tree().query(d)
    ids = np.asarray(aspects.labels)[idx]
    return int(ids[0]) if single else ids


# --------------------------------------------------------------------------------------------------
# Figure.


def _palette(n: int) -> np.ndarray:
    """(n, 3) uint8 BGR colours, golden-ratio hue steps so consecutive ids differ."""
    import cv2

    h = (np.arange(n) * 0.618033988749895) % 1.0
    s = np.where(np.arange(n) % 2 == 0, 0.55, 0.85)
    v = np.where(np.arange(n) % 3 == 1, 0.80, 0.97)
    hsv = np.stack([h * 180, s * 255, v * 255], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]


def _text(img, s, org, scale=0.5, color=(0, 0, 0), thick=1, outline=False, center=False):
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    if center:
        (w, h), _ = cv2.getTextSize(s, font, scale, thick)
        org = (int(org[0] - w / 2), int(org[1] + h / 2))
    if outline:
        cv2.putText(img, s, org, font, scale, (255, 255, 255), thick + 2, cv2.LINE_AA)
    cv2.putText(img, s, org, font, scale, color, thick, cv2.LINE_AA)


def save_aspect_figure(aspects: Aspects, poly_vertices=None, poly_faces=None, path="aspects.png") -> Path:
    """Write a PNG of the aspect map: both view hemispheres coloured by aspect, plus the polyhedron wireframe.

    Left: the upper hemisphere (z >= 0) seen from above (+z, x right, y up); middle: the lower
    hemisphere seen from below (-z, so x points left); every point of a disc is coloured by the aspect
    of its nearest viewpoint, class borders are dark and each class id is written at its canonical
    viewpoint. Right: the delegate polyhedron (``aspects.poly_vertices``/``poly_faces`` when not given)
    in an oblique orthographic view with the model axes (x red, y green, z blue) and, for small
    polyhedra, face ids. Drawn with OpenCV (matplotlib is not a synthgen dependency).

    Example: ``save_aspect_figure(asp, None, None, "out/aspects.png")``.
    """
    import cv2

    P = np.asarray(aspects.poly_vertices if poly_vertices is None else poly_vertices, float)
    PF = np.asarray(aspects.poly_faces if poly_faces is None else poly_faces, np.int64)
    n_cls = max(1, aspects.n_aspects)
    pal = _palette(n_cls)
    R_disc, pad, top = 250, 30, 70
    Wimg = 3 * (2 * R_disc + 2 * pad)
    Himg = top + 2 * R_disc + 2 * pad + 40
    img = np.full((Himg, Wimg, 3), 255, np.uint8)
    tree = aspects.tree()
    labels = np.asarray(aspects.labels)
    ys, xs = np.mgrid[-R_disc : R_disc + 1, -R_disc : R_disc + 1]
    x = xs / R_disc
    y = -ys / R_disc
    r2 = x * x + y * y
    inside = r2 <= 1.0
    zpos = np.sqrt(np.clip(1 - r2, 0, None))
    for panel, sign in enumerate((1.0, -1.0)):
        cx, cy = pad + R_disc + panel * (2 * R_disc + 2 * pad), top + pad + R_disc
        # Seen from below the image x axis is the model's -x.
        dirs = np.stack([x * sign, y, sign * zpos], axis=-1)[inside]
        _, idx = tree.query(dirs)
        lab = np.full(x.shape, -1, np.int64)
        lab[inside] = labels[idx]
        tile = np.full(x.shape + (3,), 255, np.uint8)
        tile[inside] = pal[lab[inside] % n_cls]
        edge = np.zeros(x.shape, bool)
        edge[:, :-1] |= (lab[:, :-1] != lab[:, 1:]) & inside[:, :-1] & inside[:, 1:]
        edge[:-1, :] |= (lab[:-1, :] != lab[1:, :]) & inside[:-1, :] & inside[1:, :]
        tile[edge] = (60, 60, 60)
        sl = (slice(cy - R_disc, cy + R_disc + 1), slice(cx - R_disc, cx + R_disc + 1))
        img[sl] = tile
        cv2.circle(img, (cx, cy), R_disc, (0, 0, 0), 1, cv2.LINE_AA)
        for a in aspects.aspects:
            d = a.canonical_direction
            if d[2] * sign >= 0:
                u = cx + int(round(d[0] * sign * R_disc))
                v = cy - int(round(d[1] * R_disc))
                cv2.circle(img, (u, v), 2, (0, 0, 0), -1)
                _text(img, str(a.id), (u, v - 9), 0.38, outline=True, center=True)
        title = "upper hemisphere, seen from +z" if sign > 0 else "lower hemisphere, seen from -z"
        _text(img, title, (cx - R_disc, top + 12), 0.55)
        right, left = ("+x", "-x") if sign > 0 else ("-x", "+x")
        _text(img, right, (cx + R_disc + 4, cy + 5), 0.45)
        _text(img, left, (cx - R_disc - 24, cy + 5), 0.45)
        _text(img, "+y", (cx - 8, cy - R_disc - 6), 0.45)
        _text(img, "-y", (cx - 8, cy + R_disc + 16), 0.45)
    # Polyhedron wireframe, oblique orthographic view.
    cx, cy = pad + R_disc + 2 * (2 * R_disc + 2 * pad), top + pad + R_disc
    view = _unit(np.array([1.0, -1.6, 0.9]))
    Rv = look_at_rotation(view, np.zeros(3), up=(0.0, 0.0, 1.0))
    Q = (P - aspects.center) @ Rv.T
    s = 0.85 * R_disc / max(float(np.max(np.linalg.norm(P - aspects.center, axis=1))), 1e-12)
    uv = np.stack([cx + s * Q[:, 0], cy + s * Q[:, 1]], axis=1)
    n_f, _ = _face_planes(P, PF, P.mean(axis=0))
    front = (n_f @ Rv.T)[:, 2] < 0
    edges = np.concatenate([PF[:, [0, 1]], PF[:, [1, 2]], PF[:, [2, 0]]])
    ef = np.concatenate([front, front, front])
    key = np.sort(edges, axis=1)
    for is_front, colr, th in ((False, (200, 200, 200), 1), (True, (40, 40, 40), 2 if len(PF) <= 200 else 1)):
        e = np.unique(key[ef == is_front], axis=0)
        if len(e):
            lines = np.round(uv[e]).astype(np.int32).reshape(-1, 2, 2)
            cv2.polylines(img, list(lines), False, colr, th, cv2.LINE_AA)
    if len(PF) <= 80:
        cen = uv[PF].mean(axis=1)
        for f in np.nonzero(front)[0]:
            _text(img, str(f), (int(cen[f, 0]), int(cen[f, 1])), 0.4, (150, 40, 0), center=True)
    o = np.array([cx, cy], float)
    for ax, colr, name in ((0, (0, 0, 255), "x"), (1, (0, 160, 0), "y"), (2, (255, 0, 0), "z")):
        e3 = np.zeros(3)
        e3[ax] = 1.0
        tip = o + 0.45 * R_disc * (Rv @ e3)[:2]
        cv2.arrowedLine(img, tuple(np.round(o).astype(int)), tuple(np.round(tip).astype(int)), colr, 2, cv2.LINE_AA, tipLength=0.08)
        _text(img, name, (int(tip[0]) + 4, int(tip[1]) - 4), 0.5, colr)
    _text(img, f"{aspects.polyhedron} ({len(PF)} faces), oblique view", (cx - R_disc, top + 12), 0.55)
    sizes = np.bincount(labels, minlength=n_cls)
    _text(
        img,
        f"{aspects.n_aspects} aspects from {aspects.n_views} viewpoints ({aspects.polyhedron}, theta={aspects.theta:g}, overlap={aspects.overlap:g})"
        f"; viewpoints per aspect {sizes.min()}..{sizes.max()}",
        (pad, 32),
        0.65,
        thick=1,
    )
    _text(img, "each disc point is coloured by the aspect of its nearest viewpoint; numbers mark canonical views", (pad, Himg - 14), 0.45, (80, 80, 80))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path
