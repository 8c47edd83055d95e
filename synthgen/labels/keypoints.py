"""3D keypoint sets of an object model and their 2D labels (Dede 2022, thesis §4.4.1 and §5.3.3). Pure numpy.

Sets (all model frame, millimetres):

* ``thesis``: per aspect (see :mod:`synthgen.labels.aspects`), 13 points ``[centre, 6 ray, 6 SIFT]`` chosen in
  the aspect's canonical view (§4.4.1): the centre of the model's bounding box, the silhouette points
  hit by 2D rays cast from the projected centre every ``alpha`` = 60 degrees, and SIFT features of the
  rendered view picked one by one by farthest-point selection from the points chosen so far.
* ``fps8``: PVNet-style farthest point sampling of the surface, 8 points + centre (9).
* ``random18``: 18 random model vertices + centre (19), as in §5.3.3.
* ``bbox8``: the 8 bounding-box corners (off-surface, BB8 / YOLO-6D style).

The centre is always the 3D centre of the axis-aligned bounding box (the thesis' "center of the
bounding box of the object"); it is generally *not* on the surface. Canonical views are rendered
with :func:`synthgen.raster.rasterize` (pure numpy) using per-vertex colours and head-light shading.
There is no UV texturing here: ``vertex_colors=None`` renders shaded grey (SIFT then follows shading
only), and ``synthgen aspects`` turns a texture into per-vertex colours sampled at the vertex uv,
which keeps texture detail only at vertex density.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from synthgen.geometry import project_points

#: Angle between the thesis set's silhouette rays (§4.4.1): 360 / 60 = 6 ray points per aspect.
RAY_ALPHA_DEG = 60

__all__ = [
    "bbox_center",
    "bbox_corners",
    "canonical_view",
    "SurfaceIndex",
    "closest_surface_points",
    "compute_keypoints",
    "farthest_point_keypoints",
    "keypoint_labels",
    "load_keypoints",
    "KEYPOINT_ORDERS",
    "RAY_ALPHA_DEG",
    "SILHOUETTE_POINTS",
    "matched_keypoint_order",
    "ordered_keypoints",
    "random_vertex_keypoints",
    "ray_silhouette_keypoints",
    "save_keypoints",
    "sift_keypoints",
    "thesis_keypoints",
]


def bbox_center(vertices) -> np.ndarray:
    """Centre (3,) of the axis-aligned bounding box of ``vertices``.

    Example: ``c = bbox_center(mesh.vertices)``.
    """
    V = np.asarray(vertices, float).reshape(-1, 3)
    return 0.5 * (V.min(axis=0) + V.max(axis=0))


def bbox_corners(vertices) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned bounding box; corner ``i`` takes the max of x if ``i & 1``, y if ``i & 2``, z if ``i & 4``.

    Example: ``bbox_corners(mesh.vertices)[7]  # (x_max, y_max, z_max)``.
    """
    V = np.asarray(vertices, float).reshape(-1, 3)
    lo, hi = V.min(axis=0), V.max(axis=0)
    i = np.arange(8)
    bits = np.stack([(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1], axis=1).astype(bool)
    return np.where(bits, hi, lo)


class SurfaceIndex:
    """Exact closest-point queries on a triangle mesh (KD-trees built once; no rtree needed).

    Candidate faces for a query are those whose bounding sphere comes within the distance to the
    nearest vertex (an upper bound on the surface distance); the exact point-triangle distances of the
    candidates are evaluated with ``trimesh.triangles.closest_point``.

    Example: ``idx = SurfaceIndex(V, F); q, d, f = idx.query(points)``.
    """

    def __init__(self, vertices, faces):
        self.V = np.asarray(vertices, float).reshape(-1, 3)
        self.F = np.asarray(faces, np.int64).reshape(-1, 3)
        self.T = self.V[self.F]
        self.C = self.T.mean(axis=1)
        self.rf = np.max(np.linalg.norm(self.T - self.C[:, None], axis=2), axis=1)
        self.vtree = cKDTree(self.V[np.unique(self.F)])
        self.ctree = cKDTree(self.C)

    def query(self, points, chunk: int = 2_000_000):
        """``(closest (P, 3), distance (P,), face (P,))`` for (P, 3) points.

        Example: ``SurfaceIndex(V, F).query([[0, 0, 100.0]])[1]``.
        """
        import trimesh

        P = np.asarray(points, float).reshape(-1, 3)
        if len(P) == 0:
            return np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64)
        dv, _ = self.vtree.query(P)
        lists = self.ctree.query_ball_point(P, dv + self.rf.max() + 1e-9)
        pid = np.repeat(np.arange(len(P)), [len(x) for x in lists])
        fid = np.concatenate([np.asarray(x, np.int64) for x in lists]) if len(pid) else np.zeros(0, np.int64)
        ok = np.linalg.norm(P[pid] - self.C[fid], axis=1) <= dv[pid] + self.rf[fid] + 1e-9
        pid, fid = pid[ok], fid[ok]
        best_d = np.full(len(P), np.inf)
        best_q = np.zeros((len(P), 3))
        best_f = np.full(len(P), -1, np.int64)
        for s in range(0, len(pid), chunk):
            p, f = pid[s : s + chunk], fid[s : s + chunk]
            q = trimesh.triangles.closest_point(self.T[f], P[p])
            d = np.linalg.norm(q - P[p], axis=1)
            order = np.lexsort((f, d, p))  # per point: smallest distance, then smallest face id
            p_o = p[order]
            first = np.ones(len(order), bool)
            first[1:] = p_o[1:] != p_o[:-1]
            w = order[first]
            better = d[w] < best_d[p[w]]
            w = w[better]
            best_d[p[w]], best_q[p[w]], best_f[p[w]] = d[w], q[w], f[w]
        return best_q, best_d, best_f


def closest_surface_points(vertices, faces, points):
    """Closest points on a triangle mesh: ``(closest (P, 3), distance (P,), face (P,))``. Exact, no rtree.

    One-shot wrapper of :class:`SurfaceIndex` (build that once for repeated queries).

    Example: ``q, d, f = closest_surface_points(V, F, keypoints)``.
    """
    return SurfaceIndex(vertices, faces).query(points)


def canonical_view(vertices, direction, R_m2c, center=None, size: int = 512, fill: float = 0.8, distance_factor: float = 2.5):
    """Camera for an aspect's canonical view: ``(R, t, K, width, height)`` framing the whole object.

    The camera sits on ``center + s * direction`` (``center`` = model origin by default) at
    ``s = distance_factor`` times the object's radius about the centre, with rotation ``R_m2c``; the
    focal length makes the bounding sphere span ``fill`` of the square ``size`` image.

    Example: ``R, t, K, W, H = canonical_view(V, a.canonical_direction, a.R_m2c)``.
    """
    V = np.asarray(vertices, float).reshape(-1, 3)
    c = np.zeros(3) if center is None else np.asarray(center, float).reshape(3)
    r = float(np.max(np.linalg.norm(V - c, axis=1)))
    r = r if r > 0 else 1.0
    dist = distance_factor * r
    cam = c + dist * np.asarray(direction, float).reshape(3) / np.linalg.norm(direction)
    R = np.asarray(R_m2c, float).reshape(3, 3)
    t = -R @ cam
    f = fill * (size / 2.0) / np.tan(np.arcsin(min(r / dist, 0.999)))
    K = np.array([[f, 0.0, (size - 1) / 2.0], [0.0, f, (size - 1) / 2.0], [0.0, 0.0, 1.0]])
    return R, t, K, int(size), int(size)


def _render(vertices, faces, K, R, t, width, height, vertex_colors=None, shade=False):
    from synthgen.raster import rasterize

    return rasterize(vertices, faces, K, R, t, width, height, vertex_colors=vertex_colors, shade=shade)


def _back_project(raster, uv_int: np.ndarray, K, R, t) -> np.ndarray:
    """Model-frame 3D points (N, 3) of integer pixels ``uv_int`` (N, 2) from the rasterised planar depth."""
    u, v = uv_int[:, 0], uv_int[:, 1]
    z = raster.depth[v, u]
    Kinv = np.linalg.inv(np.asarray(K, float).reshape(3, 3))
    rays = np.stack([u, v, np.ones_like(u)], axis=1).astype(float) @ Kinv.T
    cam = rays * z[:, None]
    R = np.asarray(R, float).reshape(3, 3)
    return (cam - np.asarray(t, float).reshape(1, 3)) @ R


def ray_silhouette_keypoints(vertices, faces, R, t, K, width: int, height: int, alpha_deg: float = 60, center=None, raster=None, surface=None) -> np.ndarray:
    """§4.4.1 ray keypoints: where 2D rays from the projected centre leave the object's silhouette.

    Rays start at the projection of ``center`` (default: bounding-box centre) at angles
    ``0, alpha, 2 alpha, ...`` (degrees, measured from the image +u axis counter-clockwise on screen,
    i.e. towards -v). Each is marched in quarter-pixel steps to the image border and the *outermost*
    silhouette pixel on it is taken (if a ray misses the silhouette, e.g. from the hole of a ring, the
    silhouette pixel nearest to the ray ahead of the centre is used). The pixel is back-projected with
    the rasterised depth and snapped to the closest mesh surface point.

    ``raster`` (a :func:`synthgen.raster.rasterize` result of this view) and ``surface`` (a
    :class:`SurfaceIndex` of the mesh) may be passed in to reuse them.

    Returns ``(round(360 / alpha), 3)`` model-frame points (mm).

    Example: ``pts = ray_silhouette_keypoints(V, F, R, t, K, 512, 512, alpha_deg=60)``.
    """
    V = np.asarray(vertices, float).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    W, H = int(width), int(height)
    ras = _render(V, F, K, R, t, W, H) if raster is None else raster
    mask = ras.depth > 0
    if not mask.any():
        raise ValueError("the object is not visible in this view")
    c3 = bbox_center(V) if center is None else np.asarray(center, float).reshape(3)
    c2 = project_points(c3[None], K, R, t)[0][0]
    n = int(round(360.0 / float(alpha_deg)))
    ang = np.deg2rad(np.arange(n) * float(alpha_deg))
    dirs = np.stack([np.cos(ang), -np.sin(ang)], axis=1)
    steps = np.arange(0.0, np.hypot(W, H) + 2.0, 0.25)
    pts = c2[None, None] + steps[None, :, None] * dirs[:, None]  # (n, S, 2)
    pix = np.rint(pts).astype(np.int64)
    inimg = (pix[..., 0] >= 0) & (pix[..., 0] < W) & (pix[..., 1] >= 0) & (pix[..., 1] < H)
    hitm = np.zeros(inimg.shape, bool)
    hitm[inimg] = mask[pix[..., 1][inimg], pix[..., 0][inimg]]
    has = hitm.any(axis=1)
    last = hitm.shape[1] - 1 - np.argmax(hitm[:, ::-1], axis=1)
    chosen = pix[np.arange(n), last]
    if not has.all():
        mv, mu = np.nonzero(mask)
        M = np.stack([mu, mv], axis=1)
        rel = M - c2
        for i in np.nonzero(~has)[0]:
            along = rel @ dirs[i]
            perp = np.abs(rel[:, 0] * dirs[i, 1] - rel[:, 1] * dirs[i, 0])
            score = np.where(along > 0, perp, np.inf)
            if not np.isfinite(score).any():
                score = perp
            j = np.lexsort((-along, score))[0]
            chosen[i] = M[j]
    X = _back_project(ras, chosen, K, R, t)
    return (SurfaceIndex(V, F) if surface is None else surface).query(X)[0]


def _farthest_from(cands: np.ndarray, chosen: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` candidates picked greedily, each farthest (3D) from all points chosen so far."""
    n = min(int(n), len(cands))
    picked = []
    if len(chosen):
        dmin = np.min(np.linalg.norm(cands[:, None] - chosen[None], axis=2), axis=1)
    else:
        dmin = None
    for _ in range(n):
        i = 0 if dmin is None else int(np.argmax(dmin))
        picked.append(i)
        d = np.linalg.norm(cands - cands[i], axis=1)
        dmin = d if dmin is None else np.minimum(dmin, d)
    return np.array(picked, np.int64)


def sift_keypoints(vertices, faces, vertex_colors, R, t, K, width: int, height: int, n: int = 6, exclude=None, raster=None, surface=None) -> np.ndarray:
    """§4.4.1 SIFT keypoints: SIFT features of the rendered view, picked by farthest-point selection.

    The view is rendered with per-vertex colours (``vertex_colors`` (N, 3), or None for shaded grey)
    and Lambert head-light shading; OpenCV SIFT runs on its grey image inside the (1-px eroded)
    object mask, sorted by response. Candidate pixels are back-projected with the depth and snapped to
    the surface; then ``n`` are picked one by one as the candidate farthest (3D) from those already
    chosen, starting from ``exclude`` (the centre and ray keypoints in the thesis; if empty, the
    strongest feature starts). When SIFT yields fewer than ``n`` candidates (texture-less, flat shaded
    views), object pixels on a 4-px grid are added as candidates. ``raster`` (with ``rgb``) and
    ``surface`` (:class:`SurfaceIndex`) may be passed in to reuse them.

    Returns (n, 3) model-frame points (mm).

    Example: ``pts = sift_keypoints(V, F, None, R, t, K, 512, 512, n=6, exclude=ray_pts)``.
    """
    import cv2

    V = np.asarray(vertices, float).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    W, H = int(width), int(height)
    ras = _render(V, F, K, R, t, W, H, vertex_colors, True) if raster is None or raster.rgb is None else raster
    mask = ras.depth > 0
    if not mask.any():
        raise ValueError("the object is not visible in this view")
    gray = cv2.cvtColor(np.ascontiguousarray(ras.rgb), cv2.COLOR_RGB2GRAY)
    m8 = cv2.erode(mask.astype(np.uint8) * 255, np.ones((3, 3), np.uint8))
    if not m8.any():
        m8 = mask.astype(np.uint8) * 255
    kps = cv2.SIFT_create().detect(gray, m8)
    kps = sorted(kps, key=lambda k: (-k.response, k.pt[1], k.pt[0]))
    uv = np.array([k.pt for k in kps], float).reshape(-1, 2)
    uv = np.rint(uv).astype(np.int64)
    if len(uv):
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        uv = uv[ok]
        uv = uv[mask[uv[:, 1], uv[:, 0]]]
        _, first = np.unique(uv, axis=0, return_index=True)
        uv = uv[np.sort(first)]
    if len(uv) < n:
        gv, gu = np.nonzero(mask[::4, ::4])
        uv = np.concatenate([uv, np.stack([gu * 4, gv * 4], axis=1)]) if len(gu) else uv
    cands = (SurfaceIndex(V, F) if surface is None else surface).query(_back_project(ras, uv, K, R, t))[0]
    ex = np.zeros((0, 3)) if exclude is None else np.asarray(exclude, float).reshape(-1, 3)
    return cands[_farthest_from(cands, ex, n)]


def thesis_keypoints(vertices, faces, vertex_colors, aspects, n_ray_alpha: float = RAY_ALPHA_DEG, n_sift: int = 6, image_size: int = 512) -> dict:
    """§4.4.1 keypoints of every aspect: ``{aspect_id: (1 + 360/alpha + n_sift, 3)}`` = [centre, rays, SIFT].

    Each aspect's canonical view (:func:`canonical_view` from its canonical direction and rotation) is
    rendered once; the centre is the 3D bounding-box centre (kept off-surface, as in the thesis), the
    ray points come from :func:`ray_silhouette_keypoints` with ``alpha = n_ray_alpha`` degrees and the
    SIFT points from :func:`sift_keypoints` excluding centre and ray points.

    Example: ``kp = thesis_keypoints(V, F, None, compute_aspects(V, F))[0]  # (13, 3)``.
    """
    V = np.asarray(vertices, float).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    centre = bbox_center(V)
    surf = SurfaceIndex(V, F)
    out = {}
    for a in aspects.aspects:
        R, t, K, W, H = canonical_view(V, a.canonical_direction, a.R_m2c, center=aspects.center, size=image_size)
        ras = _render(V, F, K, R, t, W, H, vertex_colors, True)
        rays = ray_silhouette_keypoints(V, F, R, t, K, W, H, alpha_deg=n_ray_alpha, center=centre, raster=ras, surface=surf)
        start = np.concatenate([centre[None], rays])
        sift = sift_keypoints(V, F, vertex_colors, R, t, K, W, H, n=n_sift, exclude=start, raster=ras, surface=surf)
        out[int(a.id)] = np.concatenate([start, sift])
    return out


def farthest_point_keypoints(vertices, faces, n: int = 8, seed: int = 0, n_samples: int = 10000) -> np.ndarray:
    """PVNet-style keypoints: farthest point sampling on the surface starting from the centre, centre appended: (n + 1, 3).

    ``n_samples`` points are spread evenly on the surface (``trimesh.sample.sample_surface_even`` with
    ``seed``; the vertices if that fails); the first keypoint is the sample farthest from the
    bounding-box centre, each next one the sample farthest from all chosen so far (centre included).

    Example: ``fps9 = farthest_point_keypoints(V, F, n=8)``.
    """
    import trimesh

    V = np.asarray(vertices, float).reshape(-1, 3)
    centre = bbox_center(V)
    try:
        pts = np.asarray(trimesh.sample.sample_surface_even(trimesh.Trimesh(V, faces, process=False), n_samples, seed=seed)[0])
    except Exception:
        pts = np.zeros((0, 3))
    if len(pts) < n:
        pts = V
    idx = _farthest_from(pts, centre[None], n)
    return np.concatenate([pts[idx], centre[None]])


def random_vertex_keypoints(vertices, n: int = 18, seed: int = 0) -> np.ndarray:
    """§5.3.3 keypoints: ``n`` distinct random model vertices (``numpy.random.default_rng(seed)``) + centre: (n + 1, 3).

    Example: ``kp19 = random_vertex_keypoints(V, n=18)``.
    """
    V = np.asarray(vertices, float).reshape(-1, 3)
    U = np.unique(V, axis=0)
    idx = np.random.default_rng(seed).choice(len(U), size=min(int(n), len(U)), replace=False)
    return np.concatenate([U[idx], bbox_center(V)[None]])


def compute_keypoints(vertices, faces, vertex_colors=None, aspects=None, n_ray_alpha: float = RAY_ALPHA_DEG, n_sift: int = 6,
                      seed: int = 0, image_size: int = 512) -> dict:
    """All named keypoint sets: ``{"thesis": {aspect_id: (13, 3)}, "fps8": (9, 3), "random18": (19, 3), "bbox8": (8, 3)}``.

    ``thesis`` is only present when ``aspects`` is given. Model frame, mm.

    Example: ``save_keypoints("keypoints.json", compute_keypoints(V, F, None, asp))``.
    """
    out = {}
    if aspects is not None:
        out["thesis"] = thesis_keypoints(vertices, faces, vertex_colors, aspects, n_ray_alpha, n_sift, image_size)
    out["fps8"] = farthest_point_keypoints(vertices, faces, 8, seed)
    out["random18"] = random_vertex_keypoints(vertices, 18, seed)
    out["bbox8"] = bbox_corners(vertices)
    return out


_DESCRIPTION = {
    "thesis": "per aspect id: [bbox centre, silhouette ray points every 60 deg from the +u axis counter-clockwise, SIFT points by farthest-point selection]",
    "fps8": "8 surface points by farthest point sampling from the bbox centre, then the bbox centre",
    "random18": "18 random model vertices, then the bbox centre",
    "bbox8": "bounding-box corners; corner i has max x if i&1, max y if i&2, max z if i&4",
}


def save_keypoints(path, data: dict) -> Path:
    """Write keypoint sets as JSON: ``{"format", "version", "units": "mm", "description", "sets": {...}}``.

    Arrays become nested lists; the ``thesis`` set is keyed by aspect id (as a string in JSON).

    Example: ``save_keypoints("out/keypoints.json", compute_keypoints(V, F))``.
    """
    sets = {}
    for name, val in data.items():
        if isinstance(val, dict):
            sets[name] = {str(int(k)): np.asarray(v, float).tolist() for k, v in val.items()}
        else:
            sets[name] = np.asarray(val, float).tolist()
    doc = {
        "format": "synthgen-keypoints",
        "version": 1,
        "units": "mm",
        "frame": "model",
        "description": {k: v for k, v in _DESCRIPTION.items() if k in sets},
        "sets": sets,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def load_keypoints(path) -> dict:
    """Read :func:`save_keypoints` output back: ``{name: (N, 3) array}`` and ``{"thesis": {int id: array}}``.

    Example: ``kp = load_keypoints("keypoints.json"); kp["thesis"][0].shape  # (13, 3)``.
    """
    doc = json.loads(Path(path).read_text())
    sets = doc.get("sets", doc)
    out = {}
    for name, val in sets.items():
        if isinstance(val, dict):
            out[name] = {int(k): np.asarray(v, float).reshape(-1, 3) for k, v in val.items()}
        else:
            out[name] = np.asarray(val, float).reshape(-1, 3)
    return out


#: Channels of the per-aspect ``thesis`` sets: all as stored, all matched across aspects, or only the centre and
#: the silhouette-ray points (stored order, no SIFT points).
KEYPOINT_ORDERS = ("stored", "matched", "silhouette")

#: The thesis set's centre and silhouette-ray points: the first ``1 + 360 / alpha`` of each aspect.
SILHOUETTE_POINTS = 1 + round(360 / RAY_ALPHA_DEG)


def matched_keypoint_order(keypoint_sets, fixed: int = 1, iterations: int = 3, seed: int = 0) -> list[np.ndarray]:
    """Permutations that give equally long keypoint sets (one per aspect) one channel order: channel k of every
    set is the point assigned to reference point k (Hungarian, by 3D distance). The references start as the
    k-means centres of all sets' points and become the mean of their assigned points, ``iterations`` times. The
    first ``fixed`` points (the thesis' centre) keep their place.

    A network that predicts one vector field per channel then has a target that moves little where the aspect
    changes; in the stored order channel k of neighbouring aspects can be any two points of the object.

    Example: ``perms = matched_keypoint_order([kp[a] for a in range(n_aspects)]); kp[0][perms[0]]``.
    """
    sets = [np.asarray(k, np.float64).reshape(-1, 3) for k in keypoint_sets]
    n = {len(k) for k in sets}
    if len(n) != 1:
        raise ValueError(f"matched_keypoint_order: sets of different sizes {sorted(n)}")
    n = n.pop()
    free = n - int(fixed)
    if free <= 1 or len(sets) < 2:
        return [np.arange(n) for _ in sets]
    points = np.concatenate([k[fixed:] for k in sets])
    reference, _ = kmeans2(points, free, seed=seed, minit="++")
    for _ in range(max(1, int(iterations))):
        perms = []
        for k in sets:
            rows, cols = linear_sum_assignment(np.linalg.norm(k[fixed:, None] - reference[None], axis=2))
            free_perm = np.empty(free, np.int64)
            free_perm[cols] = rows
            perms.append(np.concatenate([np.arange(fixed), fixed + free_perm]))
        reference = np.mean([k[p][fixed:] for k, p in zip(sets, perms)], axis=0)
    return perms


def ordered_keypoints(keypoints: dict, order: str = "stored") -> tuple[dict, dict[int, np.ndarray]]:
    """``keypoints`` (as :func:`load_keypoints` returns) with its per-aspect ``thesis`` sets in ``order`` (one of
    :data:`KEYPOINT_ORDERS`), and each aspect's permutation (new channel k is stored point ``perm[k]``; empty for
    ``stored`` or without thesis sets; ``silhouette`` keeps the first :data:`SILHOUETTE_POINTS`). Other sets are
    returned as they are.

    Example: ``kp, perms = ordered_keypoints(load_keypoints(path), "matched"); kp["thesis"][3]``.
    """
    if order not in KEYPOINT_ORDERS:
        raise ValueError(f"keypoint order must be one of {KEYPOINT_ORDERS}, got {order!r}")
    thesis = keypoints.get("thesis")
    if order == "stored" or not isinstance(thesis, dict) or not thesis:
        return keypoints, {}
    aspects = sorted(thesis)
    if order == "silhouette":
        short = [a for a in aspects if len(thesis[a]) <= SILHOUETTE_POINTS]
        if short:
            raise ValueError(f"keypoint order 'silhouette' needs thesis sets of centre, {SILHOUETTE_POINTS - 1} ray and "
                             f"some SIFT points; aspect(s) {short[:5]} have {len(thesis[short[0]])} points")
        perms = {a: np.arange(SILHOUETTE_POINTS) for a in aspects}
    else:
        perms = dict(zip(aspects, matched_keypoint_order([thesis[a] for a in aspects])))
    return {**keypoints, "thesis": {a: np.asarray(thesis[a])[perms[a]] for a in aspects}}, perms


def keypoint_labels(keypoints_3d, K, R, t, mask_visib):
    """2D labels of keypoints in one image: ``(uv (N, 2) float, visible (N,) bool)``.

    ``uv`` are OpenCV pixel coordinates (pixel centres at integers) of the projections with pose
    ``(R, t)`` (model to camera); a keypoint is visible when it is in front of the camera and its
    rounded pixel lies inside the image and on a true pixel of ``mask_visib`` (H, W), e.g. the BOP
    ``mask_visib`` of the object.

    Example: ``uv, vis = keypoint_labels(kp["fps8"], K, R_m2c, t_m2c, mask_visib > 0)``.
    """
    X = np.asarray(keypoints_3d, float).reshape(-1, 3)
    M = np.asarray(mask_visib).astype(bool)
    H, W = M.shape[:2]
    uv, z = project_points(X, K, R, t)
    ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
    pix = np.zeros((len(X), 2), np.int64)
    pix[ok] = np.rint(uv[ok]).astype(np.int64)
    ok &= (pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)
    vis = np.zeros(len(X), bool)
    vis[ok] = M[pix[ok, 1], pix[ok, 0]]
    return uv, vis
