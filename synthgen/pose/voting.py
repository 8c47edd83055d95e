"""PVNet-style RANSAC voting for 2D keypoints from a dense unit-vector field (thesis §4.4.1, §4.5.3).

A network predicts, for every object pixel ``p`` and keypoint ``k``, the unit vector ``v_k(p)``
pointing from ``p`` to the keypoint. :func:`vote_keypoints` recovers each keypoint:

1. **Hypotheses.** Pairs of distinct object pixels are drawn at random; the intersection of their
   two rays ``p_i + s v_k(p_i)`` and ``p_j + u v_k(p_j)`` is a hypothesis. Near-parallel pairs
   (``|sin angle| < min_sin``) are skipped (more pairs than needed are drawn so that normally
   ``n_hypotheses`` valid ones remain).
2. **Scoring.** A pixel is an inlier of hypothesis ``h`` when its vector agrees with the direction
   to ``h``: ``cos(v_k(p), h - p) >= inlier_cos``. ``delta(h)`` = number of inliers (sum of
   ``weights`` when given). The best hypothesis wins.
3. **Refinement.** Start from the least-squares intersection of the winner's inlier rays,
   ``argmin_x sum_p w_p |(I - v v^T)(x - p)|^2``, then iterate Gauss-Newton steps of the maximum
   likelihood under angular noise, ``argmin_x sum_p w_p phi_p(x)^2`` with ``phi_p`` the angle between
   ``v(p)`` and ``x - p`` (``refine_iters`` steps in all). The perpendicular-distance least squares
   alone is biased: a ray's perpendicular error grows with its distance ``d`` to the keypoint, and
   its normal equations at the true point are pulled towards the pixels by ``E[sin^2(noise)] sum_p
   d_p v_p`` (0.3-1.2 px inwards on a 64 px crop at 8 degrees of noise, which PnP reads as depth).
   The angular residual's score is zero-mean at the true point. The pixels of the angular steps are
   those within ``max(acos(inlier_cos), 3 sigma)`` of the current point, ``sigma`` a robust (median)
   scale of their angles: cutting at the scoring threshold alone truncates the noise distribution
   when the noise is as wide as the threshold, which biases the estimate again.
4. **Confidence** (thesis eq. 4.1): ``C = delta(p1) / (delta(p1) + delta(p2))`` where ``p1`` is the
   highest-voted and ``p2`` the second-highest-voted keypoint *location*. The thesis does not say
   what makes ``p2`` a location other than ``p1``; ``confidence_rule`` picks the reading:

   * ``"distinct"`` (default): ``p2`` is a location supported by *other pixels*. ``delta(p1)`` is
     the weight of the pixels the refined keypoint explains (within the refinement's
     noise-adaptive cone, step 3); ``delta(p2)`` is the largest weight any hypothesis gets from the
     pixels ``p1`` does not explain. Noise that scatters the hypotheses around ``p1`` does not
     count against it; two keypoints supported by two halves of the object give ``C ~ 0.5``. On
     a 64 px crop with 5 degrees of noise all 13 keypoints keep ``C > 0.99``.
   * ``"thesis"``: exclusive votes pooled by distance. Each pixel casts one vote, for the
     hypothesis its vector agrees with best (if that agreement reaches ``inlier_cos``);
     hypotheses closer than ``merge_px`` to the winner are ``p1`` and pool their votes; ``p2`` is
     the location with the most votes (pooled within ``merge_px``) among the remaining
     hypotheses. ``C = 1`` on a clean field, but angular noise spreads the hypotheses over more
     than ``merge_px`` and splits the votes: at 5 degrees ``C`` is about 0.8 and the thesis
     threshold 0.95 keeps no keypoint although they are located to a few tenths of a pixel.

   Either way two equally supported keypoints give ``C ~ 0.5``; the thesis keeps keypoints with
   ``C >= 0.95``.

Everything is vectorized over pixels and hypotheses: one (hypotheses x pixels) float32 matrix of
signed squared cosines per keypoint, built in cache-sized blocks of hypotheses from pixel
coordinates centred on the object; only keypoints (and hypothesis blocks) are looped over. The
winner's inliers and the refinement are evaluated in float64. Coordinates are OpenCV pixel coordinates ``(x, y) = (column, row)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CONFIDENCE_RULES", "keypoint_vector_field", "vote_keypoints"]

# Readings of the confidence C = delta1 / (delta1 + delta2) (module docstring, step 4); the first is the default.
CONFIDENCE_RULES = ("distinct", "thesis")


def keypoint_vector_field(keypoints_2d, mask) -> np.ndarray:
    """Ground-truth vector field (H, W, K, 2) float32: unit vectors from each mask pixel to each keypoint.

    ``field[row, col, k] = (kp_k - (col, row)) / |kp_k - (col, row)|`` in (x, y) order; zero outside
    ``mask`` and at a pixel centre that coincides with the keypoint. Keypoints may lie outside the
    mask or the image.

    Example: ``field = keypoint_vector_field(kp_2d, mask_visib)  # training target``.
    """
    mask = np.asarray(mask, dtype=bool)
    kp = np.asarray(keypoints_2d, dtype=np.float64).reshape(-1, 2)
    H, W = mask.shape
    field = np.zeros((H, W, len(kp), 2), dtype=np.float32)
    rows, cols = np.nonzero(mask)
    if len(rows) == 0 or len(kp) == 0:
        return field
    p = np.stack([cols, rows], axis=1).astype(np.float64)  # (N, 2)
    d = kp[None, :, :] - p[:, None, :]  # (N, K, 2)
    n = np.linalg.norm(d, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(n > 1e-9, d / n, 0.0)
    field[rows, cols] = u.astype(np.float32)
    return field


# Hypotheses per block when building the agreement matrix (blocks stay cache resident).
_HYP_BLOCK = 16


def _agreement(hyp, pc, v):
    """Signed squared cosines (Hn, N) between pixel vectors and pixel-to-hypothesis directions.

    ``c = cos * |cos|`` (monotone in the cosine, no square root). A pixel sitting exactly on a
    hypothesis has no direction and gets 0. Computed in the dtype of the inputs, in blocks of
    hypotheses.
    """
    out = np.empty((len(hyp), len(pc)), dtype=pc.dtype)
    px, py, vx, vy = pc[:, 0], pc[:, 1], v[:, 0], v[:, 1]
    tiny = pc.dtype.type(1e-30)
    for s in range(0, len(hyp), _HYP_BLOCK):
        h = hyp[s:s + _HYP_BLOCK]
        dx = h[:, 0:1] - px
        dy = h[:, 1:2] - py
        dot = dx * vx
        dot += dy * vy
        dx *= dx
        dy *= dy
        dx += dy
        dx += tiny
        np.multiply(dot, np.abs(dot), out=dot)
        np.divide(dot, dx, out=out[s:s + _HYP_BLOCK])
    return out


def _ray_intersection(pc, v, w, fallback):
    """Weighted least-squares point closest to the rays ``pc + s v`` (v unit), or ``fallback``."""
    ww = w.sum()
    if ww <= 0:
        return fallback
    vw = v * w[:, None]
    A = ww * np.eye(2) - vw.T @ v
    vp = np.einsum("ij,ij->i", v, pc)
    b = (w[:, None] * pc).sum(axis=0) - vw.T @ vp
    det = np.linalg.det(A)
    if not np.isfinite(det) or det <= 1e-12 * max(np.trace(A) ** 2, 1e-300):
        return fallback  # all rays (nearly) parallel
    return np.linalg.solve(A, b)


def _angles(pc, v, x):
    """Signed angles (N,) from each pixel's unit vector ``v`` to the direction ``x - pc``, and ``x - pc``."""
    u = x[None, :] - pc
    return np.arctan2(v[:, 0] * u[:, 1] - v[:, 1] * u[:, 0], np.einsum("ij,ij->i", v, u)), u


def _refine_inliers(phi, min_angle):
    """Pixels used by the angular refinement: ``|phi| <= max(min_angle, 3 sigma)``.

    ``sigma = 1.4826 * median |phi|`` over the pixels within 45 degrees (a robust scale of the
    angular noise). A cut at the scoring threshold alone would truncate the noise distribution when
    the noise is about as wide as the threshold, and a truncated sample biases the estimate.
    """
    a = np.abs(phi)
    near = a[a < np.pi / 4]
    sigma = 1.4826 * float(np.median(near)) if len(near) else 0.0
    return a <= max(float(min_angle), min(3.0 * sigma, np.pi / 4))


def _angular_step(pc, v, w, x):
    """One Gauss-Newton step of ``min_x sum_p w_p phi_p(x)^2`` (``phi_p`` = angle from ``v_p`` to ``x - p``).

    The maximum-likelihood estimate under Gaussian angular noise: the residual of pixel ``p`` is the
    signed angle between its vector and the direction to ``x``, its gradient ``(-u_y, u_x) / |u|^2``
    with ``u = x - p`` (distances clamped at 1 px). The score is zero-mean at the true point, so the
    estimate is unbiased to first order, unlike the perpendicular-distance least squares whose
    normal equations are pulled towards the pixels by ``E[sin^2] * sum_p d_p v_p``. Returns the new
    point, or ``x`` when the normal matrix is singular.
    """
    phi, u = _angles(pc, v, x)
    J = np.stack([-u[:, 1], u[:, 0]], axis=1) / np.maximum(np.einsum("ij,ij->i", u, u), 1.0)[:, None]
    Jw = J * w[:, None]
    A = Jw.T @ J
    det = np.linalg.det(A)
    if not np.isfinite(det) or det <= 1e-12 * max(np.trace(A) ** 2, 1e-300):
        return x
    return x - np.linalg.solve(A, Jw.T @ phi)


def _exclusive_votes(agree, w, thr2, hyp, best, x, merge_px):
    """``(delta1, delta2)`` of the ``"thesis"`` rule: exclusive votes pooled within ``merge_px``."""
    n = agree.shape[1]
    top = np.argmax(agree, axis=0)  # each pixel's best-agreeing hypothesis
    voter = agree[top, np.arange(n)] >= thr2
    vote = np.bincount(top[voter], weights=w[voter], minlength=len(hyp))
    d_best = np.linalg.norm(hyp - hyp[best], axis=1)
    same = (d_best < merge_px) | (np.linalg.norm(hyp - x, axis=1) < merge_px)
    delta1 = float(vote[same].sum())
    rest = np.nonzero(~same)[0]
    delta2 = 0.0
    if len(rest):
        hr = hyp[rest]
        near = np.linalg.norm(hr[:, None, :] - hr[None, :, :], axis=2) < merge_px
        delta2 = float((near.astype(np.float64) @ vote[rest]).max())
    return delta1, delta2


def _distinct_votes(inl, w, unweighted, phi, min_angle):
    """``(delta1, delta2)`` of the ``"distinct"`` rule.

    ``delta1``: weight of the pixels the keypoint explains (``phi`` within the refinement's
    noise-adaptive cone); ``delta2``: the most that any hypothesis gets from the other pixels.
    """
    explained = _refine_inliers(phi, min_angle)
    own = inl & ~explained[None, :]
    d2 = own.sum(axis=1).astype(np.float64) if unweighted else own @ w
    return float(explained.astype(np.float64) @ w), float(d2.max()) if len(d2) else 0.0


def vote_keypoints(
    mask,
    vector_field,
    n_hypotheses: int = 128,
    inlier_cos: float = 0.99,
    seed: int = 0,
    max_pixels: int | None = None,
    merge_px: float = 2.0,
    weights=None,
    refine_iters: int = 8,
    min_sin: float = 1e-2,
    confidence_rule: str = "distinct",
):
    """RANSAC voting of K keypoints from a dense unit-vector field (see the module docstring).

    Args:
        mask: (H, W) bool object pixels (e.g. the predicted segmentation).
        vector_field: (H, W, K, 2) vectors from each pixel towards keypoint k, (x, y) order; need not
            be exactly unit length (they are normalised; zero vectors are ignored). A PVNet-style
            (H, W, 2K) array ``(x0, y0, x1, y1, ...)`` is accepted too.
        n_hypotheses: hypotheses per keypoint.
        inlier_cos: a pixel supports a hypothesis when the cosine between its vector and the direction
            to the hypothesis is at least this (0.99 ~ 8.1 degrees).
        seed: seed of the pair sampling (results are deterministic for a seed).
        max_pixels: use at most this many randomly chosen object pixels (None: all).
        merge_px: hypotheses closer than this (px) are the same point for the ``"thesis"`` confidence.
        weights: optional (H, W) non-negative per-pixel weights (e.g. segmentation probabilities)
            used for inlier counts and the least-squares refinement (default 1).
        refine_iters: refinement steps: one least-squares ray intersection, then ``refine_iters - 1``
            angular maximum-likelihood (Gauss-Newton) steps, each on re-selected pixels; 0: the
            winning hypothesis as it is.
        min_sin: pairs whose rays make an angle with ``|sin| < min_sin`` are skipped.
        confidence_rule: ``"distinct"`` (default) or ``"thesis"``: how ``delta(p2)`` of eq. 4.1 is
            counted (see the module docstring, step 4; :data:`CONFIDENCE_RULES`).

    Returns:
        ``(keypoints (K, 2) float64 (x, y) px, confidence (K,) in [0, 1], votes (K,))`` where
        ``votes`` is the inlier count (weight sum) of the final keypoint. A keypoint with fewer than
        2 usable pixels or no valid hypothesis gets NaN coordinates, confidence 0 and 0 votes.

    Example: ``kp, conf, votes = vote_keypoints(mask, field); good = conf >= 0.95``.
    """
    mask = np.asarray(mask, dtype=bool)
    field = np.asarray(vector_field)
    H, W = mask.shape
    if field.ndim == 3 and field.shape[2] % 2 == 0:
        field = field.reshape(H, W, -1, 2)
    if field.ndim != 4 or field.shape[:2] != (H, W) or field.shape[3] != 2:
        raise ValueError(f"vote_keypoints: vector_field must be (H, W, K, 2) matching mask {mask.shape}, got {field.shape}")
    if confidence_rule not in CONFIDENCE_RULES:
        raise ValueError(f"vote_keypoints: confidence_rule must be one of {CONFIDENCE_RULES}, got {confidence_rule!r}")
    if not 0.0 < float(inlier_cos) < 1.0:
        raise ValueError(f"vote_keypoints: inlier_cos must be in (0, 1), got {inlier_cos}")
    thr2 = float(inlier_cos) ** 2
    min_angle = float(np.arccos(float(inlier_cos)))
    n_kp = field.shape[2]
    rng = np.random.default_rng(seed)
    keypoints = np.full((n_kp, 2), np.nan)
    confidence = np.zeros(n_kp)
    votes = np.zeros(n_kp)

    rows, cols = np.nonzero(mask)
    if max_pixels is not None and len(rows) > int(max_pixels):
        pick = np.sort(rng.choice(len(rows), int(max_pixels), replace=False))
        rows, cols = rows[pick], cols[pick]
    if len(rows) < 2 or n_kp == 0:
        return keypoints, confidence, votes
    p = np.stack([cols, rows], axis=1).astype(np.float64)
    origin = p.mean(axis=0)
    pc_all = p - origin  # centred coordinates keep the quadratic forms well conditioned
    vec_all = field[rows, cols].astype(np.float64)  # (N, K, 2)
    nrm = np.linalg.norm(vec_all, axis=2)
    w_all = np.ones(len(rows)) if weights is None else np.asarray(weights, dtype=np.float64)[rows, cols]
    n_hyp = max(1, int(n_hypotheses))
    n_draw = 4 * n_hyp

    for k in range(n_kp):
        ok_pix = (nrm[:, k] > 1e-12) & np.isfinite(nrm[:, k]) & (w_all > 0)
        idx = np.nonzero(ok_pix)[0]
        if len(idx) < 2:
            continue
        pc = pc_all[idx]
        v = vec_all[idx, k] / nrm[idx, k, None]
        w = w_all[idx]
        pc32, v32 = pc.astype(np.float32), v.astype(np.float32)

        # 1. Hypotheses from random pairs of distinct pixels.
        n = len(idx)
        i = rng.integers(0, n, n_draw)
        j = (i + rng.integers(1, n, n_draw)) % n
        va, vb = v[i], v[j]
        det = va[:, 0] * vb[:, 1] - va[:, 1] * vb[:, 0]
        ba = pc[j] - pc[i]
        valid = np.abs(det) >= min_sin
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (ba[:, 0] * vb[:, 1] - ba[:, 1] * vb[:, 0]) / det
            hyp = pc[i] + s[:, None] * va
        valid &= np.all(np.isfinite(hyp), axis=1)
        order = np.argsort(~valid, kind="stable")[:n_hyp]
        order = order[valid[order]]
        if len(order) == 0:
            continue
        hyp = hyp[order]

        # 2. Scoring.
        agree = _agreement(hyp.astype(np.float32), pc32, v32)  # (Hn, N) signed cos^2
        inl = agree >= thr2
        score = np.count_nonzero(inl, axis=1).astype(np.float64) if weights is None else inl @ w
        best = int(np.argmax(score))

        # 3. Refinement: least-squares ray intersection of the inliers, then maximum likelihood under
        #    angular noise (Gauss-Newton on the angles) over a noise-adaptive inlier cone.
        x = hyp[best]
        x_inl = _agreement(x[None], pc, v)[0] >= thr2
        if x_inl.sum() >= 2 and int(refine_iters) > 0:
            x_new = _ray_intersection(pc[x_inl], v[x_inl], w[x_inl], x)
            new_inl = _agreement(x_new[None], pc, v)[0] >= thr2
            if (new_inl.astype(np.float64) @ w) >= 0.5 * (x_inl.astype(np.float64) @ w):
                x, x_inl = x_new, new_inl
        for _ in range(max(0, int(refine_iters) - 1)):
            sel = _refine_inliers(_angles(pc, v, x)[0], min_angle)
            if sel.sum() < 2:
                break
            x_new = _angular_step(pc[sel], v[sel], w[sel], x)
            new_inl = _agreement(x_new[None], pc, v)[0] >= thr2
            if (new_inl.astype(np.float64) @ w) < 0.5 * (x_inl.astype(np.float64) @ w):
                break  # the refinement ran away (degenerate geometry): keep the previous point
            step = float(np.linalg.norm(x_new - x))
            x, x_inl = x_new, new_inl
            if step < 1e-4:
                break
        keypoints[k] = x + origin
        votes[k] = float(x_inl.astype(np.float64) @ w)

        # 4. Confidence C = delta1 / (delta1 + delta2) (eq. 4.1), with the chosen reading of delta.
        if confidence_rule == "distinct":
            delta1, delta2 = _distinct_votes(inl, w, weights is None, _angles(pc, v, x)[0], min_angle)
        else:
            delta1, delta2 = _exclusive_votes(agree, w, thr2, hyp, best, x, merge_px)
        total = delta1 + delta2
        confidence[k] = delta1 / total if total > 0 else 0.0
    return keypoints, confidence, votes
