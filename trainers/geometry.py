"""Geometry every trainer shares: rotation conversions, quaternion frames, pinhole projection, one PnP call,
crop coordinates (SITE translation, normalised keypoints), a pose as 7 network outputs (:class:`PoseCoding`) and a
coarse pose from a crop alone.

Quaternions are ``(w, x, y, z)``, scalar first. :func:`solve_pose` is the one PnP call of the trainers
(:func:`synthgen.pose.pnp.solve_pnp` with the :class:`trainers.config.PnPSection` settings), returning
``None`` for a failed or non-finite pose instead of raising.

Example:
    >>> R = quaternion_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]))   # identity
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from synthgen.pose.pnp import PNP_METHODS, solve_pnp

__all__ = ["quaternion_to_matrix", "matrix_to_quaternion", "quaternion_multiply", "ray_quaternion",
           "allocentric_to_egocentric", "egocentric_to_allocentric", "project_points_torch", "solve_pose",
           "PNP_METHODS", "poses_from_keypoints", "site_encode", "site_decode", "PoseCoding", "coarse_pose", "pixels_to_normalized",
           "normalized_to_pixels"]


def quaternion_to_matrix(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) ``(w, x, y, z)``, scalar first; differentiable.

    Example:
        >>> quaternion_to_matrix(torch.tensor([0.0, 0.0, 0.0, 1.0]))   # 180 deg about z
        tensor([[-1.,  0.,  0.],
                [ 0., -1.,  0.],
                [ 0.,  0.,  1.]])
    """
    q = q / torch.sqrt((q * q).sum(-1, keepdim=True).clamp_min(eps))
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )
    return torch.stack(rows, -1).reshape(q.shape[:-1] + (3, 3))


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    """Closest proper rotation (Frobenius) of each (..., 3, 3) matrix, via SVD."""
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def matrix_to_quaternion(R) -> np.ndarray:
    """Unit quaternions (..., 4) ``(w, x, y, z)`` with ``w >= 0`` from rotation matrices (..., 3, 3); numpy.

    Example:
        >>> matrix_to_quaternion(np.diag([-1.0, -1.0, 1.0]))   # 180 deg about z
        array([0., 0., 0., 1.])
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quaternion: expected (..., 3, 3), got {R.shape}")
    shape = R.shape[:-2]
    R = _nearest_rotation(R.reshape(-1, 3, 3))
    m00, m01, m02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    m10, m11, m12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    m20, m21, m22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    # 4 * (component)^2 for w, x, y, z.
    sq = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], 1)
    best = np.argmax(sq, axis=1)
    s = 2.0 * np.sqrt(np.maximum(sq[np.arange(len(R)), best], 1e-300))  # 4 * |largest component|
    cand = np.stack([
        np.stack([s / 4, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s], 1),
        np.stack([(m21 - m12) / s, s / 4, (m01 + m10) / s, (m02 + m20) / s], 1),
        np.stack([(m02 - m20) / s, (m01 + m10) / s, s / 4, (m12 + m21) / s], 1),
        np.stack([(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, s / 4], 1),
    ], 1)
    q = cand[np.arange(len(R)), best]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # Canonical sign: first component with |.| > tiny is positive (w >= 0 in the usual case).
    lead = np.argmax(np.abs(q) > 1e-12, axis=1)
    sign = np.where(q[np.arange(len(q)), lead] < 0, -1.0, 1.0)
    q *= sign[:, None]
    return q.reshape(shape + (4,))


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` of quaternions (..., 4) ``(w, x, y, z)`` (broadcast): the rotation ``R(a) @ R(b)``.

    Example:
        >>> quaternion_multiply(torch.tensor([0.0, 1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0, 0.0]))   # i j = k
        tensor([0., 0., 0., 1.])
    """
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def ray_quaternion(t: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit quaternion (..., 4) of the shortest rotation taking the optical axis ``(0, 0, 1)`` onto the ray to ``t`` (..., 3).

    Example:
        >>> ray_quaternion(torch.tensor([0.0, 0.0, 700.0]))   # on the axis: the identity
        tensor([1., 0., 0., 0.])
    """
    d = t / torch.linalg.norm(t, dim=-1, keepdim=True).clamp_min(eps)
    q = torch.stack([1.0 + d[..., 2], 0.0 - d[..., 1], d[..., 0], torch.zeros_like(d[..., 0])], -1)
    return q / torch.linalg.norm(q, dim=-1, keepdim=True).clamp_min(eps)


def allocentric_to_egocentric(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Egocentric (camera-frame) quaternion ``q_ray(t) ⊗ q`` from the allocentric ``q`` (..., 4) of an object at ``t`` (..., 3).

    Example: ``R = quaternion_to_matrix(allocentric_to_egocentric(q_allo, t))``.
    """
    return quaternion_multiply(ray_quaternion(t), q)


def egocentric_to_allocentric(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Allocentric quaternion ``conj(q_ray(t)) ⊗ q`` of the egocentric ``q`` (..., 4) at ``t`` (..., 3); inverts
    :func:`allocentric_to_egocentric`.

    Example: ``q_allo = egocentric_to_allocentric(q_gt, t_gt)``.
    """
    conj = ray_quaternion(t) * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=t.dtype, device=t.device)
    return quaternion_multiply(conj, q)


def project_points_torch(points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                         min_depth: float = 1e-6) -> torch.Tensor:
    """Pinhole projection (B, N, 2) of model points (B, N, 3) with K (B, 3, 3), R (B, 3, 3), t (B, 3) (mm)."""
    cam = points @ R.transpose(1, 2) + t[:, None, :]
    z = cam[..., 2:3].clamp(min=min_depth)
    hom = (cam[..., :2] / z)
    return hom @ K[:, :2, :2].transpose(1, 2) + K[:, None, :2, 2]


def solve_pose(points_3d, points_2d, K, pnp, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(R, t, inliers)`` of :func:`synthgen.pose.pnp.solve_pnp` with the ``pnp`` section's method, RANSAC,
    threshold and iterations (:class:`trainers.config.PnPSection`, or a config node); ``None`` when the solver
    fails (a degenerate configuration is a miss, not a crash) or gives a non-finite pose or one behind the camera.

    Example: ``found = solve_pose(kp3d, kp2d, K_crop, cfg.pnp, seed=3); R, t, inl = found or (None, None, None)``.
    """
    try:
        R, t, inliers = solve_pnp(points_3d, points_2d, K, method=str(pnp.method), ransac=bool(pnp.ransac),
                                  reprojection_error=float(pnp.reprojection_error), iterations=int(pnp.iterations),
                                  seed=int(seed))
    except Exception:  # noqa: BLE001 - ValueError, cv2.error, ...: a miss
        return None
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0):
        return None
    return R, t, inliers


def poses_from_keypoints(kp_px, kp3d, K, pnp, seed: int = 0) -> list:
    """``(R, t)`` or None per sample of :func:`solve_pose` with the ``pnp`` section, from (B, N, 2) crop-pixel
    keypoints, (B, N, 3) model keypoints (mm) and (B, 3, 3) crop intrinsics (tensors or arrays).

    Example: ``poses = poses_from_keypoints(normalized_to_pixels(pred, 128, 128), batch["keypoints_3d"], batch["K"], cfg.pnp)``.
    """
    kp_px, kp3d, K = (np.asarray(torch.as_tensor(x).detach().cpu(), np.float64) for x in (kp_px, kp3d, K))
    found = [solve_pose(kp3d[b], kp_px[b], K[b], pnp, seed) for b in range(len(kp_px))]
    return [None if f is None else f[:2] for f in found]


def site_encode(t: torch.Tensor, K: torch.Tensor, zoom: torch.Tensor, size: int) -> torch.Tensor:
    """Scale-invariant translation (SITE, CDPN / GDR-Net) (..., 3) of ``t`` (..., 3) mm in a square crop.

    Example:
        >>> K = torch.tensor([[500.0, 0.0, 63.5], [0.0, 500.0, 63.5], [0.0, 0.0, 1.0]])
        >>> site_encode(torch.tensor([0.0, 0.0, 800.0]), K, torch.tensor(0.5), 128)   # centred, zoom 0.5
        tensor([   0.,    0., 1600.])
    """
    uvw = (K @ t[..., None])[..., 0]
    uv = uvw[..., :2] / uvw[..., 2:3]
    return torch.cat([(uv + 0.5) / size - 0.5, (t[..., 2] / zoom)[..., None]], -1)


def site_decode(d: torch.Tensor, K: torch.Tensor, zoom: torch.Tensor, size: int) -> torch.Tensor:
    """Camera-frame translation (..., 3) mm from SITE ``d`` (..., 3) (:func:`site_encode`'s inverse; differentiable).

    Example: ``t = site_decode(out[:, :3] * t_scale, K_crop, A[:, 0, 0], 128)``.
    """
    tz = d[..., 2] * zoom
    uv1 = torch.cat([(d[..., :2] + 0.5) * size - 0.5, torch.ones_like(d[..., :1])], -1)
    ray = (torch.linalg.inv(K) @ uv1[..., None])[..., 0]
    return ray / ray[..., 2:3] * tz[..., None]


@dataclass(frozen=True)
class PoseCoding:
    """What the network's 7 outputs mean: ``translation`` ``camera`` (``t / t_scale``, the thesis) or ``site``
    (:func:`trainers.geometry.site_encode` with ``dz / t_scale``, crops), quaternion egocentric or ``allocentric``
    (relative to the ray to ``t``).

    Example: ``q, t = PoseCoding("site", True).decode(out, batch["K"], batch["A"][:, 0, 0], 128)``.
    """

    translation: str = "camera"
    allocentric: bool = False
    t_scale: float = 1000.0

    @classmethod
    def of_config(cls, crop: str, rotation: str = "auto", t_scale: float = 1000.0) -> "PoseCoding":
        """The coding of a direct_pose config: SITE translation for ``crop=bbox`` (camera-frame for ``full``),
        allocentric rotation for ``rotation=allocentric`` or ``auto`` with bbox crops.

        Example: ``PoseCoding.of_config("bbox")  # PoseCoding(translation='site', allocentric=True, t_scale=1000.0)``.
        """
        allo = rotation == "allocentric" or (rotation == "auto" and crop == "bbox")
        return cls("site" if crop == "bbox" else "camera", allo, float(t_scale))

    @classmethod
    def of_setup(cls, setup: dict) -> "PoseCoding":
        """The coding a checkpoint's setup stored (checkpoints from before SITE: camera-frame, egocentric).

        Example: ``PoseCoding.of_setup({"t_scale": 1000.0})  # PoseCoding('camera', False, 1000.0)``.
        """
        return cls(str(setup.get("translation", "camera")), setup.get("rotation", "egocentric") == "allocentric",
                   float(setup["t_scale"]))

    def targets(self, t: torch.Tensor, q: torch.Tensor, K, zoom, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(t target, q target) of GT ``t`` (B, [S,] 3) mm and unit ``q`` (B, [S,] 4) (extra dims broadcast).

        Example: ``t_tg, q_tg = coding.targets(batch["t"], q_gt, batch["K"], zoom, 128)``.
        """
        t_tg = self.translation_targets(t, K, zoom, size)
        if not self.allocentric:
            return t_tg, q
        q = egocentric_to_allocentric(q, t)
        return t_tg, torch.where(q[..., :1] < 0, -q, q)

    def translation_targets(self, t: torch.Tensor, K, zoom, size: int) -> torch.Tensor:
        """The translation outputs' target (B, [S,] 3) of GT ``t`` (B, [S,] 3) mm (``K``, ``zoom``: ``site`` only).

        Example: ``t_tg = PoseCoding("site").translation_targets(batch["t"], batch["K"], batch["A"][:, 0, 0], 96)``.
        """
        if self.translation != "site":
            return t / self.t_scale
        extra = t.dim() - 2
        Kb, zb = K.reshape(K.shape[:1] + (1,) * extra + (3, 3)), zoom.reshape(zoom.shape[:1] + (1,) * extra)
        return site_encode(t, Kb, zb, size) / self._units(t)

    @property
    def rotation(self) -> str:
        """``"allocentric"`` or ``"egocentric"``, as configs, checkpoints and summaries spell it."""
        return "allocentric" if self.allocentric else "egocentric"

    def _units(self, like: torch.Tensor) -> torch.Tensor:
        """Per-component unit of the translation outputs: ``t_scale`` (mm), SITE ``(1, 1, t_scale)`` (dz only in mm)."""
        s = [1.0, 1.0, self.t_scale] if self.translation == "site" else [self.t_scale] * 3
        return torch.tensor(s, dtype=like.dtype, device=like.device)

    def decode(self, out: torch.Tensor, K, zoom, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(egocentric raw quaternion (B, 4), t (B, 3) mm) from network outputs (B, 7).

        Example: ``q, t = coding.decode(net(x), K, zoom, 128); R = quaternion_to_matrix(q)``.
        """
        t = out[:, :3] * self._units(out)
        if self.translation == "site":
            t = site_decode(t, K, zoom, size)
        q = out[:, 3:]
        return (allocentric_to_egocentric(q, t) if self.allocentric else q), t


def coarse_pose(K, image_size, bbox_pad: float, diameter: float, R=None):
    """A coarse pose from the crop alone: rotation ``R`` (e.g. the aspect's canonical one; identity when None),
    the object centre on the crop centre at the depth where ``diameter`` spans the bbox (``side / bbox_pad``).

    Example: ``R, t = coarse_pose(K_crop, (128, 128), 1.3, 102.1, aspect_R)``.
    """
    K = np.asarray(K, np.float64).reshape(3, 3)
    H, W = (int(image_size), int(image_size)) if np.isscalar(image_size) else (int(image_size[0]), int(image_size[1]))
    extent_px = max(W, H) / float(bbox_pad)
    z = 0.5 * (K[0, 0] + K[1, 1]) * float(diameter) / max(extent_px, 1e-6)
    ray = np.linalg.solve(K, np.array([(W - 1) / 2.0, (H - 1) / 2.0, 1.0]))
    t = ray / ray[2] * z
    R = np.eye(3) if R is None else np.asarray(R, np.float64).reshape(3, 3)
    return R, t


def pixels_to_normalized(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Crop pixels (..., 2) → normalised coordinates centred at 0: ``((u + 0.5) / W - 0.5, (v + 0.5) / H - 0.5)``.

    Example: ``pixels_to_normalized(torch.tensor([[63.5, -0.5]]), 128, 128)  # [[0.0, -0.5]]``.
    """
    scale = uv.new_tensor([float(width), float(height)])
    return (uv + 0.5) / scale - 0.5


def normalized_to_pixels(xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Inverse of :func:`pixels_to_normalized`. Example: ``normalized_to_pixels(torch.zeros(1, 2), 64, 64)  # 31.5``."""
    scale = xy.new_tensor([float(width), float(height)])
    return (xy + 0.5) * scale - 0.5
