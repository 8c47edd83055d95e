"""The hull visibility sets as first implemented (grid-marched exact segment tests), kept as a reference.

tests/test_aspects.py checks that :func:`synthgen.labels.aspects.hull_visibility_sets` gives exactly
these visibility sets and the same aspects. Not part of the package; slow (pure numpy ray marching).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix

from synthgen.labels.aspects import _unit, hull_problem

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


def reference_hull_visibility_sets(mesh_vertices, mesh_faces, directions, distance=None, eps=None, center=None, return_hull=False):
    """:func:`synthgen.labels.aspects.hull_visibility_sets` as first implemented (same arguments and result).

    Exact shortcuts (front-facing hull faces, flush vertices, decided faces), then every remaining
    segment marched through a uniform grid and tested exactly (:class:`_SegmentOccluder`).
    """
    p = hull_problem(mesh_vertices, mesh_faces, directions, distance, eps, center)
    V, F, HV, HF, D, c, dist, eps, tol = p.V, p.F, p.HV, p.HF, p.D, p.c, p.dist, p.eps, p.tol
    hv2mv, watertight, n_h, d_h = p.hv2mv, p.watertight, p.n_h, p.d_h
    nH, nF = len(HV), len(HF)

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


