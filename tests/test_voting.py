"""RANSAC keypoint voting on synthetic vector fields (thesis §4.4.1, eq. 4.1)."""

import numpy as np
import pytest

from synthgen.pose.voting import keypoint_vector_field, vote_keypoints

H, W = 140, 150


def disc_mask(cx=75.0, cy=70.0, r=45.0):
    yy, xx = np.mgrid[0:H, 0:W]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def some_keypoints(n=13, seed=0):
    rng = np.random.default_rng(seed)
    kp = rng.uniform([35, 30], [115, 110], (n, 2))
    kp[0] = [75.3, 69.8]  # centre
    kp[1] = [140.0, 20.0]  # outside the object
    kp[2] = [60.0, 50.0]  # exactly on a pixel centre
    return kp


def randomise(field, mask, frac, seed):
    """Replace the vectors of a random ``frac`` of the object pixels by random unit vectors."""
    rng = np.random.default_rng(seed)
    out = field.copy()
    sel = mask & (rng.random(mask.shape) < frac)
    r = rng.normal(size=(int(sel.sum()), field.shape[2], 2))
    out[sel] = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return out, sel


def test_vector_field_is_unit_and_points_at_the_keypoints():
    mask = disc_mask()
    kp = some_keypoints()
    f = keypoint_vector_field(kp, mask)
    assert f.shape == (H, W, len(kp), 2) and f.dtype == np.float32
    assert np.all(f[~mask] == 0)
    n = np.linalg.norm(f, axis=-1)  # (H, W, K)
    assert mask[50, 60] and n[50, 60, 2] == 0  # the pixel sitting on keypoint 2 has no direction
    n[50, 60, 2] = 1.0
    assert np.allclose(n[mask], 1.0, atol=1e-6)
    r, c = 90, 100  # pixel (x, y) = (100, 90)
    d = kp[0] - [c, r]
    assert np.allclose(f[r, c, 0], d / np.linalg.norm(d), atol=1e-6)


def test_perfect_field_gives_exact_keypoints_and_high_confidence():
    mask = disc_mask()
    kp = some_keypoints()
    est, conf, votes = vote_keypoints(mask, keypoint_vector_field(kp, mask))
    assert est.shape == (13, 2) and conf.shape == (13,) and votes.shape == (13,)
    assert np.abs(est - kp).max() < 0.1
    assert np.all(conf > 0.95)
    assert np.all(votes >= mask.sum() - 1)


def test_thirty_percent_random_vectors_stay_within_a_pixel():
    mask = disc_mask()
    kp = some_keypoints(seed=1)
    field, sel = randomise(keypoint_vector_field(kp, mask), mask, 0.3, seed=2)
    assert 0.25 < sel.sum() / mask.sum() < 0.35
    est, conf, votes = vote_keypoints(mask, field, seed=3)
    assert np.linalg.norm(est - kp, axis=1).max() < 1.0
    assert np.all(votes > 0.6 * mask.sum())
    # down-weighting the corrupted pixels makes it exact again
    est_w, _, _ = vote_keypoints(mask, field, weights=np.where(sel, 0.0, 1.0), seed=3)
    assert np.abs(est_w - kp).max() < 0.1


def test_two_competing_keypoints_lower_the_confidence():
    mask = disc_mask()
    a, b = np.array([55.0, 70.0]), np.array([100.0, 62.0])
    field = keypoint_vector_field([a], mask)
    right = np.zeros_like(mask)
    right[:, 75:] = True
    field[right] = keypoint_vector_field([b], mask)[right]
    est, conf, votes = vote_keypoints(mask, field)
    assert conf[0] < 0.7
    assert min(np.linalg.norm(est[0] - a), np.linalg.norm(est[0] - b)) < 0.5
    _, clean_conf, _ = vote_keypoints(mask, keypoint_vector_field([a], mask))
    assert clean_conf[0] > 0.95 > conf[0]


def test_layouts_subsampling_determinism_and_degenerate_input():
    mask = disc_mask()
    kp = some_keypoints(n=4)
    f = keypoint_vector_field(kp, mask)
    a = vote_keypoints(mask, f, seed=5, max_pixels=800)
    b = vote_keypoints(mask, f.reshape(H, W, -1), seed=5, max_pixels=800)  # PVNet (H, W, 2K) layout
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert np.abs(a[0] - kp).max() < 0.1 and np.all(a[2] <= 800)
    est, conf, votes = vote_keypoints(np.zeros((H, W), bool), f)
    assert np.all(np.isnan(est)) and np.all(conf == 0) and np.all(votes == 0)
    with pytest.raises(ValueError):
        vote_keypoints(mask, f[:, :, :, :1])
    with pytest.raises(ValueError):
        vote_keypoints(mask, f, inlier_cos=1.5)


def angular_noise_field(kp, mask, deg, rng):
    """GT field with every vector rotated by an independent N(0, deg^2) angle (unbiased angular noise)."""
    f = keypoint_vector_field(kp, mask).astype(np.float64)
    a = np.radians(deg) * rng.standard_normal(f.shape[:3])
    c, s = np.cos(a), np.sin(a)
    return np.stack([c * f[..., 0] - s * f[..., 1], s * f[..., 0] + c * f[..., 1]], -1).astype(np.float32)


def crop_trials(deg, n_trials, max_radius, seed=100, **kwargs):
    """Vote 13 keypoints (up to ``max_radius`` px from the centre) on noisy 64 px crops.

    Returns (radial error (T*13,) px, positive = outwards, Euclidean error (T*13,), confidence (T*13,)).
    """
    S = 64
    yy, xx = np.mgrid[0:S, 0:S]
    mask = (xx - 31.5) ** 2 + (yy - 31.5) ** 2 <= 24 ** 2
    centre = np.array([31.5, 31.5])
    radial, err, conf = [], [], []
    for trial in range(n_trials):
        rng = np.random.default_rng(seed + trial)
        r, th = rng.uniform(0, max_radius, 13), rng.uniform(0, 2 * np.pi, 13)
        kp = centre + np.stack([r * np.cos(th), r * np.sin(th)], 1)
        est, c, _ = vote_keypoints(mask, angular_noise_field(kp, mask, deg, rng), seed=trial, **kwargs)
        u = (kp - centre) / np.linalg.norm(kp - centre, axis=1, keepdims=True)
        radial.append(((est - kp) * u).sum(1))
        err.append(np.linalg.norm(est - kp, axis=1))
        conf.append(c)
    return np.concatenate(radial), np.concatenate(err), np.concatenate(conf)


@pytest.mark.parametrize("max_radius", [22.0, 40.0])  # keypoints inside the object / up to 16 px outside it
def test_refinement_is_unbiased_under_angular_noise(max_radius):
    radial, err, _ = crop_trials(deg=8.0, n_trials=10, max_radius=max_radius)
    # Perpendicular-distance least squares moved them 0.32 px (inside) / 1.18 px (outside) inwards.
    assert abs(radial.mean()) < 0.1
    assert err.mean() < 0.3


def test_default_confidence_keeps_well_located_keypoints_of_a_noisy_field():
    _, err, conf = crop_trials(deg=5.0, n_trials=6, max_radius=22.0)
    assert err.mean() < 0.1
    kept = (conf >= 0.95).reshape(6, 13).sum(axis=1)
    assert kept.min() >= 10  # before: 0 of 13 in every trial
    # The thesis reading (exclusive votes pooled within merge_px) splits the votes of the scattered
    # hypotheses: C ~ 0.8 and the 0.95 rule keeps none of these keypoints.
    _, err_t, conf_t = crop_trials(deg=5.0, n_trials=6, max_radius=22.0, confidence_rule="thesis")
    assert np.allclose(err_t, err) and np.count_nonzero(conf_t >= 0.95) == 0
    with pytest.raises(ValueError):
        vote_keypoints(disc_mask(), keypoint_vector_field([[70.0, 60.0]], disc_mask()), confidence_rule="pvnet")
