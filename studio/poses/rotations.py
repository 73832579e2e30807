"""Rotations, trajectory alignment and pose errors: the maths of :mod:`studio.poses`.

Pure functions. Torch functions keep the inputs' device and dtype and are differentiable; the
numpy functions are for evaluation and selection (no gradients).

Frames follow :mod:`studio.cameras`: ``R`` is ``R_camera_world``, ``X_camera = R X + t`` and the
camera centre is ``-R^T t``. A recovered trajectory lives in the frame of the model it was fitted
with; the truth lives in the mesh frame of the data. The two differ by an unobservable similarity
(the gauge: any rotation, translation and scale of the world moves every camera with it and leaves
every image unchanged), which :func:`align_trajectory` estimates before errors are measured.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "Similarity",
    "align_trajectory",
    "centers",
    "geodesic_deg",
    "hat",
    "pose_errors",
    "project_to_so3",
    "so3_exp",
    "so3_exp_np",
    "so3_log",
    "so3_log_np",
    "super_fibonacci",
    "umeyama",
]


# --------------------------------------------------------------------------- rotations
def hat(w: Tensor) -> Tensor:
    """[..., 3] -> [..., 3, 3] skew-symmetric matrices, ``hat(w) x = w x x``."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: Tensor) -> Tensor:
    """Axis-angle [..., 3] (radians) -> rotation matrices [..., 3, 3] (Rodrigues).

    Taylor expansions below 1e-4 rad keep the value and the gradient exact at 0.
    """
    th2 = (w * w).sum(-1)[..., None, None]
    small = th2 < 1e-8
    th2c = th2.clamp(min=1e-8)
    th = th2c.sqrt()
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2c)
    K = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def so3_log(R: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> axis-angle [..., 3] (radians).

    Differentiable and exact for angles in [0, pi); the angle comes from ``atan2`` (no ``acos``
    blow-up at 0). Near pi the axis is ill-conditioned: use it for small relative rotations
    (frame-to-frame increments); ``scipy.spatial.transform.Rotation`` handles the rest.
    """
    s = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1)
    sin2 = (s * s).sum(-1)
    sn = sin2.clamp(min=1e-12).sqrt()
    th = torch.atan2(sn, c)
    small = sin2 < 1e-10
    factor = torch.where(small, 1 + sin2 / 6, th / sn)  # th / sin(th) -> 1 + th^2 / 6
    return factor[..., None] * s


def so3_log_np(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> axis-angle [..., 3] (radians, scipy: any angle)."""
    from scipy.spatial.transform import Rotation

    sh = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*sh, 3)


def so3_exp_np(w: np.ndarray) -> np.ndarray:
    """Axis-angle [..., 3] (radians) -> rotation matrices [..., 3, 3] (scipy)."""
    from scipy.spatial.transform import Rotation

    sh = w.shape[:-1]
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(*sh, 3, 3)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation to a 3x3 matrix in the Frobenius norm (SVD, determinant fixed to +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def geodesic_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle (degrees) of ``R1 R2^T`` for [..., 3, 3] stacks (numerically safe at 0 and 180)."""
    R = np.asarray(R1, dtype=np.float64) @ np.swapaxes(np.asarray(R2, dtype=np.float64), -1, -2)
    s = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1)
    return np.degrees(np.arctan2(np.linalg.norm(s, axis=-1), c))


def super_fibonacci(n: int) -> np.ndarray:
    """[n, 3, 3] rotations spread uniformly over SO(3) (super-Fibonacci spirals).

    Alexa, "Super-Fibonacci Spirals: Fast, Low-Discrepancy Sampling of SO(3)", CVPR 2022,
    Algorithm 1: unit quaternions from two incommensurable spirals (phi = sqrt 2, psi the real
    root of psi^4 = psi + 4). Unlike a finite rotation group (the 24 of the cube, the 60 of the
    icosahedron), the set contains no symmetry of an axis-aligned box, so a box model does not
    collapse several starts onto the same pose.
    """
    from scipy.spatial.transform import Rotation

    phi, psi = math.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r = np.sqrt(s / n)
    R = np.sqrt(1.0 - s / n)
    alpha, beta = 2 * np.pi * s / phi, 2 * np.pi * s / psi
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], -1)  # (x, y, z, w)
    return Rotation.from_quat(q).as_matrix()


# --------------------------------------------------------------------------- alignment
@dataclasses.dataclass
class Similarity:
    """``X_true = scale * Q @ X_rec + p``: maps the recovered world frame onto the true one."""

    scale: float
    Q: np.ndarray  # [3, 3]
    p: np.ndarray  # [3]

    def points(self, X: np.ndarray) -> np.ndarray:
        """[..., 3] recovered-frame points -> true frame."""
        return self.scale * np.asarray(X) @ self.Q.T + self.p

    def cameras(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cameras of the recovered frame ([N, 3, 3], [N, 3]) expressed in the true frame.

        ``X_c = R X_rec + t`` with ``X_rec = Q^T (X_true - p) / s``; camera coordinates scaled by
        ``s`` (the image does not change): ``R' = R Q^T``, ``t' = s t - R Q^T p``.
        """
        R2 = np.asarray(R) @ self.Q.T
        t2 = self.scale * np.asarray(t) - np.einsum("nij,j->ni", R2, self.p)
        return R2, t2

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.Q.tolist(), "translation": self.p.tolist()}


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``dst ~ s Q src + p`` (Umeyama 1991, PAMI 13(4)).

    Args:
        src: [N, 3] points, N >= 3 not collinear for a unique rotation.
        dst: [N, 3] corresponding points.
        with_scale: estimate ``s`` (else 1).
    """
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    assert src.shape == dst.shape and src.ndim == 2 and src.shape[1] == 3, (src.shape, dst.shape)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.diag([1.0, 1.0, -1.0 if np.linalg.det(U) * np.linalg.det(Vt) < 0 else 1.0])
    Q = U @ S @ Vt
    var_s = (xs * xs).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    return Similarity(s, Q, mu_d - s * Q @ mu_s)


def centers(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[N, 3] camera centres ``-R^T t``."""
    return -np.einsum("nji,nj->ni", np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64))


def align_trajectory(
    R_rec: np.ndarray,
    t_rec: np.ndarray,
    R_true: np.ndarray,
    t_true: np.ndarray,
    method: str = "rotations",
) -> Similarity:
    """The similarity that best maps a recovered trajectory onto the true one.

    ``method="rotations"`` (default): the rotation is the chordal L2 mean of the per-view
    estimates ``Q_i = R_true_i^T R_rec_i`` (Hartley et al., "Rotation Averaging", IJCV 2013,
    Sec. 5.3), then scale and offset by least squares on the camera centres with that rotation.
    Every view's orientation contributes, so the rotation stays well determined when the
    centres are nearly collinear (a short observer arc). ``method="centres"``: plain Umeyama on
    the camera centres.

    Args:
        R_rec, t_rec: [N, 3, 3], [N, 3] recovered cameras (any world frame).
        R_true, t_true: [N, 3, 3], [N, 3] true cameras.
    """
    R_rec, R_true = np.asarray(R_rec, dtype=np.float64), np.asarray(R_true, dtype=np.float64)
    c_rec, c_true = centers(R_rec, t_rec), centers(R_true, t_true)
    if method == "centres":
        return umeyama(c_rec, c_true)
    if method != "rotations":
        raise ValueError(f"unknown alignment method {method!r}; choose rotations or centres")
    Q = project_to_so3(np.einsum("nji,njk->ik", R_true, R_rec))
    a = (c_rec - c_rec.mean(0)) @ Q.T
    b = c_true - c_true.mean(0)
    denom = float((a * a).sum())
    s = float((a * b).sum() / denom) if denom > 0 else 1.0
    return Similarity(s, Q, c_true.mean(0) - s * Q @ c_rec.mean(0))


def pose_errors(
    R_rec: np.ndarray,
    t_rec: np.ndarray,
    R_true: np.ndarray,
    t_true: np.ndarray,
    sim: Similarity,
    object_center: np.ndarray | None = None,
) -> dict:
    """Rotation and translation errors of an aligned trajectory.

    Rotation: the relative rotation ``R_aligned R_true^T`` per view, as its geodesic angle and
    as Euler angles (x-y-z, extrinsic, degrees; the LEO study's "mean absolute error over all
    three axes"). Translation: distance between aligned and true camera centres in percent of
    the mean true camera distance to ``object_center`` (default: the world origin).

    Returns:
        JSON-ready dict with means and per-view lists.
    """
    from scipy.spatial.transform import Rotation

    R_al, t_al = sim.cameras(R_rec, t_rec)
    R_err = R_al @ np.swapaxes(np.asarray(R_true, dtype=np.float64), -1, -2)
    geo = geodesic_deg(R_al, R_true)
    euler = np.abs(Rotation.from_matrix(R_err).as_euler("xyz", degrees=True))
    c_al, c_true = centers(R_al, t_al), centers(R_true, t_true)
    oc = np.zeros(3) if object_center is None else np.asarray(object_center, dtype=np.float64)
    dist = float(np.linalg.norm(c_true - oc, axis=1).mean())
    terr = np.linalg.norm(c_al - c_true, axis=1) / dist * 100
    return {
        "rotation_error_deg": {
            "mean_geodesic": float(geo.mean()),
            "median_geodesic": float(np.median(geo)),
            "max_geodesic": float(geo.max()),
            "mean_abs_euler_xyz": [float(x) for x in euler.mean(0)],
        },
        "translation_error_pct": {"mean": float(terr.mean()), "median": float(np.median(terr)), "max": float(terr.max())},
        "mean_camera_distance": dist,
        "per_view_rotation_deg": [float(x) for x in geo],
        "per_view_translation_pct": [float(x) for x in terr],
    }
