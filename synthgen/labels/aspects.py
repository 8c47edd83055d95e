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
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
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
    "hull_visibility_sets",
    "neighbor_edges",
    "save_aspect_figure",
    "view_directions",
    "visibility_sets",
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


RES_FACTOR = 4.0


class _SegmentOccluder:
    """Any-hit segment queries against a triangle mesh, pure numpy (uniform grid + cell marching).

    trimesh's ray engines need rtree or embree, which synthgen does not depend on, hence this.
    Triangles are binned into a uniform grid by their bounding boxes inflated by half a cell; a
    segment is sampled every cell length, so every triangle it touches is listed in the cell of one of
    its samples (exact candidate set, no misses). Segments are marched from their start in windows
    of ``WINDOW`` samples and dropped as soon as a hit is found. For a watertight mesh, empty cells
    are labelled inside/outside (connected components + majority parity of three rays), and up to
    32 big balls of inside cells are kept: a segment through such a ball, or with a sample in an
    empty inside cell (farther than ``eps`` from its end), is blocked without triangle tests.
    """

    WINDOW = 8  # fine samples per marching step

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, watertight: bool, res=None):
        V = np.asarray(vertices, np.float64)
        F = np.asarray(faces, np.int64)
        self.A = V[F[:, 0]]
        self.E1 = V[F[:, 1]] - self.A
        self.E2 = V[F[:, 2]] - self.A
        self.Tcols = np.ascontiguousarray(np.concatenate([self.A, self.E1, self.E2], axis=1).T)  # (9, F)
        lo, hi = V.min(axis=0), V.max(axis=0)
        ext = float(np.max(hi - lo))
        if res is None:
            res = int(np.clip(np.ceil(RES_FACTOR * len(F) ** (1.0 / 3.0)), 8, 256))
        self.h = ext / res * (1 + 1e-9) + 1e-12
        self.lo = lo - 1.01 * self.h  # one padding layer of empty cells all around
        self.shape = (np.ceil((hi - self.lo) / self.h).astype(np.int64) + 2)
        self.n_cells = int(np.prod(self.shape))
        self.bbox_lo, self.bbox_hi = self.lo, self.lo + self.shape * self.h
        # Bin triangles by inflated AABB. Triangles whose box spans many cells (long slivers, big CAD
        # faces) keep only the cells that reach the slab around their plane, so memory stays bounded.
        T = V[F]
        tlo = np.floor((T.min(axis=1) - 0.5 * self.h - self.lo) / self.h).astype(np.int64)
        thi = np.floor((T.max(axis=1) + 0.5 * self.h - self.lo) / self.h).astype(np.int64)
        tlo = np.clip(tlo, 0, self.shape - 1)
        thi = np.clip(thi, 0, self.shape - 1)
        ext3 = thi - tlo + 1
        cnt = np.prod(ext3, axis=1)
        nrm = np.cross(self.E1, self.E2)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        slab = (0.5 + 0.5 * 3.0**0.5) * self.h  # inflation + half cell diagonal
        cells, tris = [], []
        big = cnt > 64
        groups = [np.nonzero(~big)[0]]
        if big.any():
            bi = np.nonzero(big)[0]
            cs = np.cumsum(cnt[bi])
            groups += np.split(bi, np.searchsorted(cs, np.arange(4_000_000, int(cs[-1]), 4_000_000)))
        for g in groups:
            if len(g) == 0:
                continue
            c = cnt[g]
            tri = np.repeat(g, c)
            k = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            ex = ext3[tri]
            ix = tlo[tri, 0] + k % ex[:, 0]
            iy = tlo[tri, 1] + (k // ex[:, 0]) % ex[:, 1]
            iz = tlo[tri, 2] + k // (ex[:, 0] * ex[:, 1])
            if g is not groups[0]:
                ctr = self.lo + (np.stack([ix, iy, iz], axis=1) + 0.5) * self.h
                near = np.abs(np.einsum("ij,ij->i", ctr - self.A[tri], nrm[tri])) <= slab
                tri, ix, iy, iz = tri[near], ix[near], iy[near], iz[near]
            cells.append(self._cell_id(ix, iy, iz))
            tris.append(tri)
        cell = np.concatenate(cells)
        tri = np.concatenate(tris)
        order = np.argsort(cell, kind="stable")
        self.cell_tris = tri[order]
        counts = np.bincount(cell, minlength=self.n_cells)
        self.cell_start = np.concatenate([[0], np.cumsum(counts)])
        self.cell_count = counts
        self.inside = np.zeros(self.n_cells, dtype=bool)
        self.ball_c = np.zeros((0, 3))
        self.ball_r = np.zeros(0)
        if watertight:
            self._label_inside(counts == 0)
            self._inside_balls()

    def _cell_id(self, ix, iy, iz):
        return (iz * self.shape[1] + iy) * self.shape[0] + ix

    def _label_inside(self, empty: np.ndarray):
        from scipy import ndimage

        grid = empty.reshape(self.shape[::-1])  # (z, y, x)
        lab, n = ndimage.label(grid)
        if n <= 1:
            return
        border = np.unique(
            np.concatenate(
                [lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(), lab[:, -1].ravel(), lab[:, :, 0].ravel(), lab[:, :, -1].ravel()]
            )
        )
        flat = lab.ravel()
        cand = np.setdiff1d(np.arange(1, n + 1), border)
        if len(cand) == 0:
            return
        # Only sizeable enclosed components are worth labelling (at most 64, largest first); each is
        # tested by the majority parity of three rays from one of its cell centres (robust to a ray
        # grazing an edge). Unlabelled components stay "not inside", which is always safe.
        sizes = np.bincount(flat, minlength=n + 1)
        cand = cand[sizes[cand] >= 8]
        cand = cand[np.argsort(-sizes[cand], kind="stable")][:64]
        if len(cand) == 0:
            return
        first = np.full(n + 1, -1, dtype=np.int64)
        idx = np.nonzero(flat)[0]
        first[flat[idx[::-1]]] = idx[::-1]
        reps = first[cand]
        ix = reps % self.shape[0]
        iy = (reps // self.shape[0]) % self.shape[1]
        iz = reps // (self.shape[0] * self.shape[1])
        pts = self.lo + (np.stack([ix, iy, iz], axis=1) + 0.5) * self.h
        far = 4.0 * float(np.max(self.shape)) * self.h
        rays = _unit(np.array([[1.0, 2.0**0.5 * 1e-3, 3.0**0.5 * 1e-3], [-3.0**0.5 * 1e-3, 1.0, 5.0**0.5 * 1e-3], [7.0**0.5 * 1e-3, -2.0**0.5 * 1e-3, 1.0]]))
        votes = np.zeros(len(cand), dtype=np.int64)
        nT = len(self.A)
        step = max(1, 4_000_000 // max(nT, 1))
        for ray in rays:
            for s in range(0, len(pts), step):
                p = pts[s : s + step]
                P = np.repeat(p, nT, axis=0)
                hit, _ = self._mt(P, np.broadcast_to(ray * far, P.shape), np.tile(np.arange(nT), len(p)), tol=0.0)
                c = np.bincount(np.repeat(np.arange(len(p)), nT)[hit], minlength=len(p))
                votes[s : s + step] += c % 2
        inside = votes >= 2
        self.inside = np.isin(flat, cand[inside])

    def _inside_balls(self, k: int = 32, min_ratio: float = 0.25):
        """Up to ``k`` large balls made only of inside cells (greedy on the distance transform)."""
        from scipy import ndimage

        if not self.inside.any():
            return
        grid = self.inside.reshape(self.shape[::-1])
        edt = ndimage.distance_transform_edt(grid)
        rad = ((edt - 0.5 * 3.0**0.5) * self.h).ravel()  # ball about a cell centre missing every non-inside cell
        r_max = float(rad.max())
        cand = np.nonzero(rad >= max(min_ratio * r_max, 2.0 * self.h))[0]
        if len(cand) == 0:
            return
        if len(cand) > 200_000:  # thin out: the greedy cover does not need every cell
            cand = cand[np.argsort(-rad[cand], kind="stable")[:200_000]]
        ix = cand % self.shape[0]
        iy = (cand // self.shape[0]) % self.shape[1]
        iz = cand // (self.shape[0] * self.shape[1])
        P = self.lo + (np.stack([ix, iy, iz], axis=1) + 0.5) * self.h
        r = rad[cand]
        alive = np.ones(len(cand), dtype=bool)
        cs, rs = [], []
        for _ in range(k):
            if not alive.any():
                break
            i = int(np.argmax(np.where(alive, r, -1.0)))
            cs.append(P[i])
            rs.append(r[i])
            # Drop candidates whose centre lies in the chosen ball.
            d2 = np.einsum("ij,ij->i", P - P[i], P - P[i])
            alive &= d2 > r[i] * r[i]
        self.ball_c = np.array(cs)
        self.ball_r = np.array(rs)

    def _mt(self, O, D, tri, tol=1e-9, seg=None):
        """Moller-Trumbore for pairs (segment ``seg[i]`` or row i of O/D, triangle ``tri[i]``).

        Returns ``(hit, t)``: hit when ``0 <= t <= 1`` and the barycentrics are within ``tol`` of the
        triangle (a small positive tol makes rays through shared edges count, i.e. blocking is conservative).
        """
        Tc = self.Tcols[:, tri]  # (9, P): A, E1, E2
        if seg is None:
            Oc, Dc = O.T, D.T
        else:
            Oc, Dc = O.T[:, seg], D.T[:, seg]
        ax, ay, az, e1x, e1y, e1z, e2x, e2y, e2z = Tc
        dx, dy, dz = Dc
        px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
        det = e1x * px + e1y * py + e1z * pz
        ok = np.abs(det) > 1e-30
        inv = 1.0 / np.where(ok, det, 1.0)
        sx, sy, sz = Oc[0] - ax, Oc[1] - ay, Oc[2] - az
        u = (sx * px + sy * py + sz * pz) * inv
        qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
        v = (dx * qx + dy * qy + dz * qz) * inv
        t = (e2x * qx + e2y * qy + e2z * qz) * inv
        hit = ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t >= 0) & (t <= 1)
        return hit, t

    def blocked(self, starts: np.ndarray, ends: np.ndarray, eps: float, chunk: int = 100_000) -> np.ndarray:
        """Whether each segment ``start -> end`` hits a triangle farther than ``eps`` from ``end``."""
        out = np.zeros(len(starts), dtype=bool)
        for s in range(0, len(starts), chunk):
            out[s : s + chunk] = self._blocked(starts[s : s + chunk], ends[s : s + chunk], eps)
        return out

    def _sample(self, O: np.ndarray, Dc: np.ndarray, Lc: np.ndarray, step: float):
        """Samples every ``step`` from ``O`` to ``O + Dc`` (both ends included): (segment, fraction, cell)."""
        ns = np.ceil(Lc / step).astype(np.int64) + 1
        seg = np.repeat(np.arange(len(O)), ns)
        k = np.arange(int(ns.sum())) - np.repeat(np.cumsum(ns) - ns, ns)
        frac = k / np.maximum(ns - 1, 1)[seg]
        a = (O - self.lo) / self.h
        b = Dc / self.h
        cell = np.zeros(len(seg), dtype=np.int64)
        for ax in (2, 1, 0):
            i = np.floor(a[seg, ax] + frac * b[seg, ax]).astype(np.int64)
            np.clip(i, 0, self.shape[ax] - 1, out=i)
            cell = cell * self.shape[ax] + i
        return seg, frac, cell

    def _blocked(self, S0: np.ndarray, S1: np.ndarray, eps: float) -> np.ndarray:
        n = len(S0)
        D = S1 - S0
        L = np.linalg.norm(D, axis=1)
        # Clip to the grid box (slab test); outside it there is nothing to hit.
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / D
            t0 = (self.bbox_lo - S0) * inv
            t1 = (self.bbox_hi - S0) * inv
        tmin = np.nanmax(np.where(np.isnan(t0), -np.inf, np.minimum(t0, t1)), axis=1)
        tmin = np.clip(np.where(np.isfinite(tmin), tmin, 0.0), 0.0, 1.0)
        O = S0 + tmin[:, None] * D
        Dc = S1 - O
        Lc = np.linalg.norm(Dc, axis=1)
        out = np.zeros(n, dtype=bool)
        # Balls of inside cells, biggest first: a segment through one is blocked (most back rays).
        todo = np.arange(n)
        for bc, br in zip(self.ball_c, self.ball_r):
            if len(todo) == 0:
                return out
            o, d = O[todo], Dc[todo]
            dd = np.einsum("ij,ij->i", d, d)
            s_ = np.clip(np.einsum("ij,ij->i", bc - o, d) / np.maximum(dd, 1e-300), 0.0, 1.0)
            q = o + s_[:, None] * d
            hitb = (np.einsum("ij,ij->i", q - bc, q - bc) < br * br) & ((1.0 - s_) * Lc[todo] > eps)
            out[todo[hitb]] = True
            todo = todo[~hitb]
        if self.inside.any() and len(todo):
            # Coarse pass: any sample in an empty inside cell blocks (valid at any sampling step).
            seg, frac, cell = self._sample(O[todo], Dc[todo], Lc[todo], 4.0 * self.h)
            seg = todo[seg]
            far_from_end = (1.0 - frac) * Lc[seg] > eps
            out[seg[self.inside[cell] & far_from_end]] = True
        # Fine march from the start in windows of WINDOW samples (one per cell length): test the
        # triangles listed in the window's cells, drop decided segments, go on with the rest. Blocked
        # segments are mostly decided at their first surface crossing, so few windows are needed.
        todo = np.nonzero(~out)[0]
        ns_all = np.ceil(Lc / self.h).astype(np.int64) + 1
        k0 = 0
        while len(todo):
            ns = ns_all[todo]
            cnt = np.clip(ns - k0, 0, self.WINDOW)
            live = cnt > 0
            todo, ns, cnt = todo[live], ns[live], cnt[live]
            if len(todo) == 0:
                break
            seg = np.repeat(todo, cnt)
            k = k0 + np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            frac = k / np.maximum(np.repeat(ns, cnt) - 1, 1)
            cell = np.zeros(len(seg), dtype=np.int64)
            for ax in (2, 1, 0):
                i = np.floor((O[seg, ax] - self.lo[ax] + frac * Dc[seg, ax]) / self.h).astype(np.int64)
                np.clip(i, 0, self.shape[ax] - 1, out=i)
                cell = cell * self.shape[ax] + i
            out[seg[self.inside[cell] & ((1.0 - frac) * Lc[seg] > eps)]] = True
            keep = ~out[seg] & (self.cell_count[cell] > 0)
            keep[1:] &= ~((seg[1:] == seg[:-1]) & (cell[1:] == cell[:-1]))
            ps, pc = seg[keep], cell[keep]
            if len(ps):
                c = self.cell_count[pc]
                s2 = np.repeat(ps, c)
                kk = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
                tri = self.cell_tris[np.repeat(self.cell_start[pc], c) + kk]
                key = np.unique(s2 * len(self.A) + tri)  # a cell can recur across windows / neighbours share triangles
                s2, tri = key // len(self.A), key % len(self.A)
                hit, t = self._mt(S0, D, tri, seg=s2)
                hit &= (1.0 - t) * L[s2] > eps
                out[s2[hit]] = True
            todo = todo[~out[todo]]
            k0 += self.WINDOW
        return out


def _csr_incidence(rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int) -> csr_matrix:
    return coo_matrix((np.ones(len(rows), np.int32), (rows, cols)), shape=(n_rows, n_cols)).tocsr()


def hull_visibility_sets(mesh_vertices, mesh_faces, directions, distance=None, eps=None, center=None, return_hull=False):
    """Thesis §4.8.1 visibility sets on the convex hull: a hull face is visible when >= 2 of its vertices are reachable.

    The delegate polyhedron is the convex hull of the mesh (trimesh/qhull). From viewpoint ``d`` (camera
    at ``center + distance * d``, ``center`` defaulting to the model origin, default distance
    ``DEFAULT_DISTANCE_FACTOR`` times the hull radius about the centre) a hull vertex is *reachable*
    when the segment from the camera centre to it hits no mesh triangle farther than ``eps`` (default
    1e-4 times the hull radius) from the vertex; a hull face is visible when at least two of its three
    vertices are reachable. As the thesis notes this is crude: besides the front-facing hull faces it also marks the ring of back faces that share a
    silhouette edge (their two silhouette vertices are reachable), and faces seen through concavities.

    The rays are not cast one by one (trimesh's ray engines need rtree/embree, which synthgen does not
    depend on); exact shortcuts decide most (view, vertex) pairs first:

    * a vertex of a front-facing hull face is reachable (the segment stays outside the hull, which
      contains the mesh);
    * for a watertight mesh, a vertex whose incident mesh faces all lie on the hull boundary and that
      has no front-facing hull face is blocked (the segment reaches it from inside the solid);
    * faces already decided by two reachable or two blocked vertices need no more tests.

    The remaining segments are tested exactly against the mesh with :class:`_SegmentOccluder`. The
    shortcuts assume a watertight mesh has no self-intersections; grazing rays that re-enter the
    solid within ``eps`` of a flush vertex count as blocked. Cost grows with the number of hull
    vertices that are not flush with the mesh (rough scans, concavities): on one CPU core about 16 s
    for a 100k-face torus and about 60 s for an 82k-face noisy sphere, with 5000 viewpoints.

    Returns a bool array (n_views, n_hull_faces), or ``(visibility, hull_vertices, hull_faces)`` when
    ``return_hull`` is true.

    Example: ``vis, HV, HF = hull_visibility_sets(mesh.vertices, mesh.faces, view_directions(2562), return_hull=True)``.
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(mesh_vertices, np.float64), np.asarray(mesh_faces, np.int64), process=True)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    hull = mesh.convex_hull
    HV, HF = np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64)
    D = _unit(np.asarray(directions, np.float64).reshape(-1, 3))
    c = np.zeros(3) if center is None else np.asarray(center, np.float64).reshape(3)
    radius = float(np.max(np.linalg.norm(HV - c, axis=1)))
    dist = _default_distance(HV, c) if distance is None else float(distance)
    eps = 1e-4 * radius if eps is None else float(eps)
    tol = 1e-7 * radius
    nH, nF = len(HV), len(HF)

    # Hull vertex -> mesh vertex (qhull picks input points; merged mesh has unique positions).
    dmin, hv2mv = cKDTree(V).query(HV)
    watertight = bool(mesh.is_watertight) and bool(np.all(dmin <= tol))
    n_h, d_h = _face_planes(HV, HF, _poly_center(HV))  # orient by an interior point

    # Flush hull vertices: all incident mesh faces lie in a plane of an incident hull face.
    flush = np.zeros(nH, dtype=bool)
    if watertight:
        vf = _csr_incidence(F.ravel(), np.repeat(np.arange(len(F)), 3), len(V), len(F))  # mesh vertex -> faces
        hvf = _csr_incidence(HF.ravel(), np.repeat(np.arange(nF), 3), nH, nF)  # hull vertex -> hull faces
        sub = vf[hv2mv]  # (nH, mesh faces)
        pv, pg = sub.nonzero()  # pairs (hull vertex, incident mesh face)
        hc = np.diff(hvf.indptr)
        rep = np.repeat(np.arange(len(pv)), hc[pv])
        k = np.arange(len(rep)) - np.repeat(np.cumsum(hc[pv]) - hc[pv], hc[pv])
        ph = hvf.indices[hvf.indptr[pv[rep]] + k]
        g = F[pg[rep]]
        on = np.ones(len(rep), dtype=bool)
        for j in range(3):
            on &= np.abs(np.einsum("ij,ij->i", V[g[:, j]], n_h[ph]) - d_h[ph]) <= 1e3 * tol
        pair_on = np.zeros(len(pv), dtype=bool)
        pair_on[rep[on]] = True
        not_flush = np.zeros(nH, dtype=bool)
        not_flush[pv[~pair_on]] = True
        flush = ~not_flush & (np.bincount(pv, minlength=nH) > 0)

    # Hull vertex -> incident hull faces (CSR), to turn per-face flags into per-vertex "any" flags.
    vf_order = np.argsort(HF.ravel(), kind="stable")
    vf_faces = vf_order // 3
    vf_ptr = np.searchsorted(HF.ravel()[vf_order], np.arange(nH + 1))
    has_face = np.diff(vf_ptr) > 0

    # Per-chunk flags are laid out (faces or vertices, views) so reductions run over contiguous rows.
    def any_incident(M: np.ndarray) -> np.ndarray:
        bits = np.packbits(M, axis=1)  # 8 views per byte: reduceat on bytes is much faster than on bools
        r = np.bitwise_or.reduceat(bits[vf_faces], np.minimum(vf_ptr[:-1], len(vf_faces) - 1), axis=0)
        return np.unpackbits(r, axis=1, count=M.shape[1]).view(bool) & has_face[:, None]

    def count(M: np.ndarray) -> np.ndarray:
        Mi = M.view(np.uint8)
        return Mi[HF[:, 0]] + Mi[HF[:, 1]] + Mi[HF[:, 2]]

    occ = None
    out = np.zeros((len(D), nF), dtype=bool)
    chunk = max(1, 4_000_000 // max(nF, nH))
    for s in range(0, len(D), chunk):
        cams = c + dist * D[s : s + chunk]
        reach = any_incident((n_h @ cams.T) > d_h[:, None])  # (nH, n): vertices of front-facing hull faces
        blocked = ~reach & flush[:, None]
        undecided_f = (count(reach) < 2) & (count(blocked) < 2)
        if undecided_f.any():
            hi, vi = np.nonzero(any_incident(undecided_f) & ~reach & ~blocked)
            if len(vi):
                if occ is None:
                    occ = _SegmentOccluder(V, F, watertight)
                hit = occ.blocked(cams[vi], HV[hi], eps)
                reach[hi[~hit], vi[~hit]] = True
        out[s : s + chunk] = (count(reach) >= 2).T
    if return_hull:
        return out, HV, HF
    return out


# --------------------------------------------------------------------------------------------------
# Merging visibility sets into aspects.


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


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)


class _Groups:
    """Merge state: sizes, majority sets (bit-packed), member counts per face and adjacency of view groups."""

    def __init__(self, vis_rows: np.ndarray, row_of: np.ndarray, sizes: np.ndarray):
        self.rows = vis_rows  # (U, F) bool unique visibility rows
        self.packed_rows = np.packbits(vis_rows, axis=1)
        self.row_sizes = vis_rows.sum(axis=1)
        self.row_of = row_of  # group -> row (initial groups)
        self.size = sizes.astype(np.int64).copy()
        self.counts: dict[int, np.ndarray] = {}
        self.maj: dict[int, tuple] = {}  # merged group -> (packed majority set, its size)
        self.version = np.zeros(len(sizes), dtype=np.int64)
        self.alive = np.ones(len(sizes), dtype=bool)
        self.nb: list[set] = [set() for _ in range(len(sizes))]
        self.parent = np.arange(len(sizes))
        self._dtype = np.uint16 if sizes.sum() < 65535 else np.uint32

    def get_counts(self, g: int) -> np.ndarray:
        if g in self.counts:
            return self.counts[g]
        return self.rows[self.row_of[g]].astype(self._dtype) * self._dtype(self.size[g])

    def majority(self, g: int):
        """(packed majority set, its size): faces visible from at least half of the members."""
        if g not in self.counts:
            r = self.row_of[g]
            return self.packed_rows[r], int(self.row_sizes[r])
        if g not in self.maj:
            m = 2 * self.counts[g].astype(np.int64) >= self.size[g]
            self.maj[g] = (np.packbits(m), int(m.sum()))
        return self.maj[g]

    def score(self, a: int, b: int, overlap: float):
        (A, na), (B, nb) = self.majority(a), self.majority(b)
        m = min(na, nb)
        if m == 0:
            return 0.0, False
        inter = int(_POPCOUNT[np.bitwise_and(A, B)].sum())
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
    vis = np.asarray(visibility, dtype=bool)
    D = _unit(np.asarray(directions, np.float64).reshape(-1, 3))
    n = len(vis)
    if n_aspects < 1:
        raise ValueError("n_aspects must be >= 1")
    edges = neighbor_edges(D, k)
    _, first_of_row, row_id = np.unique(np.packbits(vis, axis=1), axis=0, return_index=True, return_inverse=True)
    row_id = row_id.ravel()
    rows = vis[first_of_row]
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
    G = _Groups(rows, row_of, sizes)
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
    vis = np.asarray(visibility, bool)
    D = _unit(np.asarray(directions, float))
    labels = np.asarray(labels, dtype=np.int64)
    center = np.asarray(center, float).reshape(3)
    out = []
    for a in range(int(labels.max()) + 1 if len(labels) else 0):
        members = np.nonzero(labels == a)[0]
        ci = _canonical_index(D, members)
        d = D[ci]
        R = look_at_rotation(center + d, center, up=(0.0, 0.0, 1.0))
        maj = np.nonzero(2 * vis[members].sum(axis=0) >= len(members))[0]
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
        vis, P, PF = hull_visibility_sets(V, faces, D, distance=distance, center=c, return_hull=True)
        dist = _default_distance(P, c) if distance is None else float(distance)
    else:
        raise ValueError(f"unknown polyhedron {polyhedron!r} (icosahedron or hull)")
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
