"""Independent pure-numpy z-buffer rasterizer for triangle meshes (OpenCV camera convention).

Used as a reference to check Blender renders (masks, depth, centroids) and to compute silhouettes
without a GPU. Conventions:

* OpenCV camera: x right, y down, z forward; integer pixel coordinates are pixel *centres*, so the
  image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. Pixel ``(row, col) = (v, u)`` is covered by a
  triangle when its centre ``(u, v)`` lies inside the projected triangle.
* Edges are resolved with a half-open (top-left style) tie rule: a pixel centre lying exactly on an
  edge belongs to exactly one of the two triangles sharing that edge (provided they share its
  projected end points bit-for-bit, which they do when they share vertices or vertex coordinates).
  Edge functions are evaluated in a canonical vertex order so the two sides compute exactly negated
  values; a closed mesh therefore has no holes and no double-covered pixels along shared edges.
* Depth is the planar camera z (same units as ``vertices`` / ``t``), interpolated perspective-
  correctly (``1/z`` is affine in the image). Empty pixels have depth 0 and face index -1.
* Triangles with any vertex at ``z <= 1e-6`` (behind or on the camera plane) are dropped; there is
  no near-plane clipping. Triangles are two-sided (no back-face culling) and degenerate (zero
  projected area) triangles are skipped.

Everything is vectorized: faces are processed in batches; each face's candidate pixels (its clipped
bounding box) are enumerated with ``np.repeat``/``arange`` tricks, edge functions and barycentrics
are computed for all candidates at once, and the z-buffer is resolved with ``np.lexsort``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synthgen.geometry import project_points, transform_points

__all__ = ["Raster", "rasterize", "silhouette"]

# Vertices at or behind this camera z drop their triangles.
Z_NEAR = 1e-6
# Candidate pixels processed per batch (memory ~ 150 bytes each at peak).
_BATCH_CANDIDATES = 1 << 20
# Ambient term of the head-light Lambert shading.
_AMBIENT = 0.15

# Edge e joins vertex _EA[e] -> _EB[e] and is opposite vertex e.
_EA = np.array([1, 2, 0])
_EB = np.array([2, 0, 1])


@dataclass
class Raster:
    """Result of :func:`rasterize`.

    Attributes:
        depth: (H, W) float64 planar z of the nearest surface, 0 where empty.
        face_index: (H, W) int64 index into ``faces`` of the visible triangle, -1 where empty.
        rgb: (H, W, 3) uint8 colour image, or None when no colours/shading were requested.

    Example: ``r = rasterize(V, F, K, R, t, 640, 480); mask = r.depth > 0``.
    """

    depth: np.ndarray
    face_index: np.ndarray
    rgb: np.ndarray | None = None

    @property
    def mask(self) -> np.ndarray:
        """Covered pixels, ``depth > 0``.

        Example: ``rasterize(V, F, K, R, t, 640, 480).mask.sum()``.
        """
        return self.depth > 0


class _Setup:
    """Per-face tables shared by the coverage, z-buffer and interpolation passes."""

    def __init__(self, vertices, faces, K, R, t, width: int, height: int):
        self.width, self.height = int(width), int(height)
        V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self.V, self.F = V, F
        uv, z = project_points(V, K, R, t)
        M = len(F)
        if M == 0 or len(V) == 0:
            self.face_ids = np.zeros(0, np.int64)
            self._empty_tables()
            return
        fz = z[F]  # (M, 3)
        ok = np.all(fz > Z_NEAR, axis=1)
        p = uv[F]  # (M, 3, 2)
        ok &= np.all(np.isfinite(p), axis=(1, 2))
        # Orientation from the signed double area E_01(p2).
        area2 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (
            p[:, 2, 0] - p[:, 0, 0]
        )
        ok &= area2 != 0
        # Clipped bounding box of candidate pixel centres (inclusive integer ranges).
        lo = np.ceil(p.min(axis=1))
        hi = np.floor(p.max(axis=1))
        lim = np.array([self.width - 1, self.height - 1], dtype=np.float64)
        with np.errstate(invalid="ignore"):
            lo = np.clip(lo, 0, lim)
            hi = np.clip(hi, -1, lim)
        lo = np.where(np.isfinite(lo), lo, 0).astype(np.int64)
        hi = np.where(np.isfinite(hi), hi, -1).astype(np.int64)
        bw = hi[:, 0] - lo[:, 0] + 1
        bh = hi[:, 1] - lo[:, 1] + 1
        ok &= (bw > 0) & (bh > 0)
        ids = np.nonzero(ok)[0]
        self.face_ids = ids
        p, fz, area2 = p[ids], fz[ids], area2[ids]
        self.x0, self.y0 = lo[ids, 0], lo[ids, 1]
        self.bw, self.bh = bw[ids], bh[ids]
        orient = np.sign(area2)  # (m,)

        pa = p[:, _EA]  # (m, 3, 2) edge start
        pb = p[:, _EB]  # (m, 3, 2) edge end
        # Canonical order: lexicographically smaller end point first, so a shared edge evaluates
        # exactly negated edge functions in its two triangles.
        swap = (pa[..., 0] > pb[..., 0]) | ((pa[..., 0] == pb[..., 0]) & (pa[..., 1] > pb[..., 1]))
        ca = np.where(swap[..., None], pb, pa)
        d = np.where(swap[..., None], pa - pb, pb - pa)
        s = np.where(swap, -1.0, 1.0) * orient[:, None]  # sign turning canonical into inward-positive
        d = d * s[..., None]  # exact: multiplication by +-1
        # Tie rule on the oriented edge direction (half-plane of directions, antisymmetric).
        direction = (pb - pa) * orient[:, None, None]
        self.tie = (direction[..., 1] < 0) | ((direction[..., 1] == 0) & (direction[..., 0] > 0))  # (m, 3)
        # Table columns: for e in 0..2: ax, ay, dx, dy ; then 1/z0, 1/z1, 1/z2.
        tab = np.empty((len(ids), 15), dtype=np.float64)
        tab[:, 0:12:4] = ca[..., 0]
        tab[:, 1:12:4] = ca[..., 1]
        tab[:, 2:12:4] = d[..., 0]
        tab[:, 3:12:4] = d[..., 1]
        tab[:, 12:15] = 1.0 / fz
        self.tabT = np.ascontiguousarray(tab.T)  # (15, m): column gathers are contiguous

    def _empty_tables(self):
        self.x0 = self.y0 = self.bw = self.bh = np.zeros(0, np.int64)
        self.tie = np.zeros((0, 3), bool)
        self.tabT = np.zeros((15, 0))

    def batches(self):
        """Yield index ranges (into the compacted face list) with bounded candidate counts."""
        counts = self.bw * self.bh
        if len(counts) == 0:
            return
        csum = np.cumsum(counts)
        start = 0
        n = len(counts)
        base = 0
        while start < n:
            limit = base + max(_BATCH_CANDIDATES, int(counts[start]))
            stop = int(np.searchsorted(csum, limit, side="right"))
            stop = max(stop, start + 1)
            yield start, stop
            base = int(csum[stop - 1])
            start = stop

    def edge_values(self, local: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Inward edge functions (N, 3) of compacted faces ``local`` at pixel centres ``(px, py)``."""
        T = self.tabT
        E = np.empty((len(local), 3), dtype=np.float64)
        for e in range(3):  # three edges, each vectorized over all candidates
            ax, ay = T[4 * e][local], T[4 * e + 1][local]
            dx, dy = T[4 * e + 2][local], T[4 * e + 3][local]
            E[:, e] = dx * (py - ay) - dy * (px - ax)
        return E

    def inv_z(self, local: np.ndarray) -> np.ndarray:
        """(N, 3) reciprocal vertex depths of compacted faces ``local``."""
        return self.tabT[12:15, local].T

    def candidates(self, start: int, stop: int):
        """Covered pixels of compacted faces ``start:stop``: (local face, px, py, edge values)."""
        counts = self.bw[start:stop] * self.bh[start:stop]
        total = int(counts.sum())
        rep = np.repeat(np.arange(start, stop, dtype=np.int64), counts)
        offs = np.cumsum(counts) - counts
        k = np.arange(total, dtype=np.int64) - np.repeat(offs, counts)
        bw = self.bw[rep]
        px = self.x0[rep] + k % bw
        py = self.y0[rep] + k // bw
        del k, bw
        E = self.edge_values(rep, px.astype(np.float64), py.astype(np.float64))
        inside = np.all((E > 0) | ((E == 0) & self.tie[rep]), axis=1)
        return rep[inside], px[inside], py[inside], E[inside]


def _inv_depth(E: np.ndarray, iz: np.ndarray):
    """Screen barycentrics (N, 3) and perspective-correct 1/z (N,) from inward edge functions."""
    w = E / E.sum(axis=1, keepdims=True)
    invz = np.einsum("ij,ij->i", w, iz)
    return w, invz


def rasterize(
    vertices,
    faces,
    K,
    R,
    t,
    width: int,
    height: int,
    vertex_colors=None,
    shade: bool = False,
) -> Raster:
    """Z-buffer rasterize a triangle mesh seen with pose ``(R, t)`` (model to camera) and intrinsics ``K``.

    Args:
        vertices: (N, 3) model vertices (e.g. mm).
        faces: (M, 3) vertex indices.
        K: 3x3 (or 9-list) OpenCV intrinsics.
        R, t: model-to-camera rotation (3x3 or 9-list) and translation (same units as vertices).
        width, height: image size in pixels.
        vertex_colors: optional (N, 3) or (N, 4) per-vertex colours; integer dtypes are 0..255,
            float dtypes 0..1. Interpolated perspective-correctly with the barycentrics.
        shade: multiply colours by Lambert shading from a head light at the camera centre,
            ``ambient + (1 - ambient) * |cos|`` (ambient 0.15, two-sided, flat face normals).
            With ``shade=True`` and no colours the mesh is shaded white.

    Returns:
        :class:`Raster` with ``depth`` (0 empty), ``face_index`` (-1 empty) and ``rgb`` (None unless
        ``vertex_colors`` is given or ``shade`` is True).

    Example: ``r = rasterize(mesh.vertices, mesh.faces, K, R_m2c, t_m2c, 640, 480)``.
    """
    W, H = int(width), int(height)
    S = _Setup(vertices, faces, K, R, t, W, H)
    zbuf = np.full(H * W, np.inf)
    fbuf = np.full(H * W, -1, dtype=np.int64)
    for start, stop in S.batches():
        loc, px, py, E = S.candidates(start, stop)
        if len(loc) == 0:
            continue
        _, invz = _inv_depth(E, S.inv_z(loc))
        depth = 1.0 / invz
        pix = py * W + px
        # Nearest per pixel; the sort is stable so equal depths keep the lowest face index.
        order = np.lexsort((depth, pix))
        ps = pix[order]
        first = np.ones(len(ps), dtype=bool)
        first[1:] = ps[1:] != ps[:-1]
        win = order[first]
        wp = pix[win]
        better = depth[win] < zbuf[wp]
        wp, win = wp[better], win[better]
        zbuf[wp] = depth[win]
        fbuf[wp] = S.face_ids[loc[win]]
    covered = fbuf >= 0
    zbuf[~covered] = 0.0
    rgb = None
    if vertex_colors is not None or shade:
        rgb = _colorize(S, fbuf, covered, W, H, vertex_colors, shade, R, t)
    return Raster(depth=zbuf.reshape(H, W), face_index=fbuf.reshape(H, W), rgb=rgb)


def _colorize(S: _Setup, fbuf, covered, W, H, vertex_colors, shade, R, t) -> np.ndarray:
    """Interpolated (and optionally shaded) colours of the visible surface, (H, W, 3) uint8."""
    out = np.zeros((H * W, 3), dtype=np.float64)
    pix = np.nonzero(covered)[0]
    if len(pix):
        face = fbuf[pix]
        # Map original face ids back to compacted rows.
        local = np.searchsorted(S.face_ids, face)
        px = (pix % W).astype(np.float64)
        py = (pix // W).astype(np.float64)
        iz = S.inv_z(local)
        w, invz = _inv_depth(S.edge_values(local, px, py), iz)
        tri = S.F[face]  # (n, 3)
        if vertex_colors is not None:
            C = np.asarray(vertex_colors)
            C = C.reshape(len(S.V), -1)[:, :3]
            C = C.astype(np.float64) if np.issubdtype(C.dtype, np.floating) else C.astype(np.float64) / 255.0
            pw = w * iz  # perspective-correct weights
            pw /= invz[:, None]
            col = np.einsum("ij,ijk->ik", pw, C[tri])
        else:
            col = np.ones((len(pix), 3))
        if shade:
            cam = transform_points(S.V, R, t)
            c = cam[tri]  # (n, 3, 3)
            n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
            n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
            # Viewing ray through the pixel centre: the surface point is on the ray, so the
            # direction is the barycentric camera-space point.
            pw = w * iz / invz[:, None]
            P = np.einsum("ij,ijk->ik", pw, c)
            P /= np.linalg.norm(P, axis=1, keepdims=True) + 1e-300
            cos = np.abs(np.einsum("ij,ij->i", n, P))
            col = col * (_AMBIENT + (1.0 - _AMBIENT) * cos)[:, None]
        out[pix] = col
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8).reshape(H, W, 3)


def silhouette(vertices, faces, K, R, t, width: int, height: int) -> np.ndarray:
    """Boolean (H, W) mask of pixels whose centre lies inside any projected triangle.

    Uses the same coverage test as :func:`rasterize` (same tie rule, same dropped triangles) but
    skips depth resolution, so it equals ``rasterize(...).depth > 0`` exactly, edges included.

    Example: ``mask = silhouette(mesh.vertices, mesh.faces, K, R_m2c, t_m2c, 640, 480)``.
    """
    W, H = int(width), int(height)
    S = _Setup(vertices, faces, K, R, t, W, H)
    mask = np.zeros(H * W, dtype=bool)
    for start, stop in S.batches():
        _, px, py, _ = S.candidates(start, stop)
        mask[py * W + px] = True
    return mask.reshape(H, W)


def clip_near(vertices_cam: np.ndarray, faces: np.ndarray, z_near: float):
    """Clip a camera-frame mesh to ``z >= z_near`` (new vertices where edges cross; winding kept).

    :func:`rasterize` drops any triangle that reaches behind the camera; a wall or shelf panel next to
    the camera would then vanish from a visibility check. Clip first to keep its visible part.

    Example: ``V, F = clip_near(V_cam, faces, 1.0); rasterize(V, F, K, np.eye(3), np.zeros(3), W, H)``.
    """
    V = np.asarray(vertices_cam, np.float64)
    F = np.asarray(faces, np.int64)
    inside = V[:, 2] >= z_near
    n_in = inside[F].sum(axis=1)
    out_V, out_F = [V], [F[n_in == 3]]
    for count in (1, 2):
        sel = F[n_in == count]
        if not len(sel):
            continue
        # Rotate each triangle (cyclically, keeping its winding) so the odd vertex comes first.
        odd = inside[sel] if count == 1 else ~inside[sel]
        first = np.argmax(odd, axis=1)
        idx = (first[:, None] + np.arange(3)[None, :]) % 3
        a, b, c = np.take_along_axis(sel, idx, axis=1).T
        p_ab = _crossing(V[a], V[b], z_near)
        p_ac = _crossing(V[a], V[c], z_near)
        base = sum(len(v) for v in out_V)
        m = len(sel)
        out_V += [p_ab, p_ac]
        i_ab, i_ac = base + np.arange(m), base + m + np.arange(m)
        if count == 1:  # a inside: the small triangle (a, ab, ac)
            out_F.append(np.stack([a, i_ab, i_ac], axis=1))
        else:  # a outside: the quad (ab, b, c, ac) as two triangles
            out_F += [np.stack([i_ab, b, c], axis=1), np.stack([i_ab, c, i_ac], axis=1)]
    return np.concatenate(out_V), np.concatenate(out_F)


def _crossing(p: np.ndarray, q: np.ndarray, z: float) -> np.ndarray:
    """Points where segments p->q cross the plane at depth ``z``."""
    s = (z - p[:, 2]) / (q[:, 2] - p[:, 2])
    return p + s[:, None] * (q - p)
