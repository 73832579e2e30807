"""Differentiable silhouettes and what every fit of them shares.

The renderer (:class:`SilhouetteRenderer`), the Dice and Tversky losses between rendered and
true silhouettes, mask resampling and moments, and the pose steps in pixel units (one step size
fits every view and resolution) with their step-size schedule, used by the coarse search
(:mod:`studio.poses.search`) and the joint refinement (:mod:`studio.poses.refine`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as Fnn
from torch import Tensor

from studio.cameras import Cameras
from studio.poses.rotations import so3_exp
from studio.render import antialias, face_neighbors, rasterize

__all__ = [
    "SilhouetteRenderer",
    "cosine_decay",
    "dice_loss",
    "mask_stats",
    "pixel_scales",
    "place_model",
    "resize_masks",
    "step_pose",
    "tversky_loss",
]


class SilhouetteRenderer:
    """Antialiased silhouettes of one mesh, differentiable w.r.t. the cameras (and the vertices).

    The face adjacency is built once. Back faces are culled only for closed meshes (exact
    there; an open mesh, such as a single-sided solar panel, needs both sides).

    Args:
        V: [V, 3] vertices in the model frame.
        F: [F, 3] faces.
    """

    def __init__(self, V: Tensor, F: Tensor) -> None:
        self.V = V.detach().float()
        self.F = F.long()
        self.neighbors = face_neighbors(self.F)
        self.closed = bool((self.neighbors >= 0).all())
        self.radius = float(self.V.norm(dim=-1).max())

    def __call__(self, R: Tensor, t: Tensor, K: Tensor, size: tuple[int, int], V: Tensor | None = None) -> Tensor:
        """Silhouettes [B, h, w] for cameras R [B, 3, 3], t [B, 3], K [B, 3, 3] (pixels at ``size``)."""
        V = self.V if V is None else V
        h, w = size
        z = t.detach()[:, 2]
        r = float(V.detach().norm(dim=-1).max()) * 1.2
        near = torch.maximum(z - r, 1e-3 * z.abs() + 1e-6)
        far = z + r
        cams = Cameras(K, R, t, w, h)
        pos = cams.project_clip(V, near, far)
        frags = rasterize(pos, self.F, (h, w), cull_backfaces=self.closed)
        return antialias(frags.mask.to(V.dtype)[..., None], frags, pos, self.F, self.neighbors)[..., 0]


# ------------------------------------------------------------------------------ losses
def dice_loss(
    pred: Tensor,  # [B, H, W] rendered (antialiased) coverage in [0, 1]
    target: Tensor,  # [B, H, W] true mask in [0, 1]
    eps: float = 1.0,
) -> Tensor:
    """[B] Dice loss per view: ``1 - (2 sum(p g) + eps) / (sum(p) + sum(g) + eps)``.

    ``eps`` (in pixels) keeps two empty masks at loss 0 and the gradient finite (Milletari et al.
    2016, V-Net, eq. 1 with the usual smoothing term).
    """
    assert pred.dim() == 3 and pred.shape == target.shape, (pred.shape, target.shape)
    g = target.to(pred.dtype)
    inter = (pred * g).flatten(1).sum(1)
    total = pred.flatten(1).sum(1) + g.flatten(1).sum(1)
    return 1 - (2 * inter + eps) / (total + eps)


def tversky_loss(
    pred: Tensor,  # [B, H, W] rendered coverage in [0, 1]
    target: Tensor,  # [B, H, W] true mask in [0, 1]
    fp_weight: float = 0.5,
    eps: float = 1.0,
) -> Tensor:
    """[B] Tversky loss ``1 - (TP + eps) / (TP + a FP + (1 - a) FN + eps)`` (Salehi et al. 2017).

    ``a = fp_weight``; at 0.5 it equals the Dice loss (with ``eps`` halved). Below 0.5, pixels the
    model covers outside the mask cost less than mask pixels it misses.
    """
    assert pred.dim() == 3 and pred.shape == target.shape, (pred.shape, target.shape)
    g = target.to(pred.dtype)
    tp = (pred * g).flatten(1).sum(1)
    fp = (pred * (1 - g)).flatten(1).sum(1)
    fn = ((1 - pred) * g).flatten(1).sum(1)
    return 1 - (tp + eps) / (tp + fp_weight * fp + (1 - fp_weight) * fn + eps)


# ------------------------------------------------------------------------------ masks
def resize_masks(masks: Tensor, K: Tensor, height: int) -> tuple[Tensor, Tensor, tuple[int, int]]:
    """Area-downsampled masks [N, h, w] (soft) and the matching intrinsics [N, 3, 3]."""
    N, H, W = masks.shape
    if height >= H:
        return masks, K, (H, W)
    h, w = height, max(1, int(round(W * height / H)))
    m = Fnn.interpolate(masks[:, None], size=(h, w), mode="area")[:, 0]
    Ks = Cameras(K, torch.eye(3).expand(N, 3, 3), torch.zeros(N, 3), W, H).scaled(w, h).K
    return m, Ks, (h, w)


def mask_stats(masks: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Silhouette centroid in normalized image coordinates [N, 2] and area in pixels [N]."""
    N, H, W = masks.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=masks.dtype), torch.arange(W, dtype=masks.dtype), indexing="ij")
    area = masks.flatten(1).sum(1).clamp(min=1e-6)
    uc = (masks * u).flatten(1).sum(1) / area
    vc = (masks * v).flatten(1).sum(1) / area
    x = (uc - K[:, 0, 2]) / K[:, 0, 0]
    y = (vc - K[:, 1, 2]) / K[:, 1, 1]
    return torch.stack([x, y], -1), area


# ------------------------------------------------------------------ pose steps in pixels
def pixel_scales(K: Tensor, t: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per view: model radius in pixels rho, and pixel-unit factors for x-y and depth moves.

    Parameters are in pixels of silhouette motion, so one step size fits every view and every
    resolution: a rotation by 1 / rho rad, a lateral move by z / f and a depth change of
    z / rho each move the silhouette's rim by about one pixel.
    """
    f = K[:, 1, 1]
    z = t[:, 2].clamp(min=1e-6)
    rho = f * radius / z
    return rho, z / f, z / rho


def step_pose(R0: Tensor, t0: Tensor, u: Tensor, v: Tensor, rho: Tensor, s_xy: Tensor, s_z: Tensor) -> tuple[Tensor, Tensor]:
    """Cameras [B, 3, 3], [B, 3] after the pixel-unit steps ``u`` (rotation), ``v`` (x, y, depth)
    from ``R0``, ``t0`` (factors from :func:`pixel_scales`)."""
    R = so3_exp(u / rho[:, None]) @ R0
    t = t0 + torch.stack([v[:, 0] * s_xy, v[:, 1] * s_xy, v[:, 2] * s_z], -1)
    return R, t


def cosine_decay(step: int, total: int, lr: float) -> float:
    """Step size of step ``step`` of ``total``: ``lr`` at the start, decaying (half a cosine) to a tenth."""
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / max(total, 1))))


def place_model(renderer: SilhouetteRenderer, R: Tensor, K: Tensor, target_xy: Tensor, target_area: Tensor, size) -> Tensor:
    """Translations [B, 3] that put each rotated model's silhouette on the target centroid and area."""
    f = K[:, 1, 1]
    rho_t = (target_area / math.pi).sqrt()
    z = f * renderer.radius / rho_t.clamp(min=1.0)
    with torch.no_grad():
        for _ in range(2):  # area ~ 1 / z^2; the second pass corrects the centroid at the new depth
            t = z[:, None] * torch.cat([target_xy, torch.ones_like(z)[:, None]], -1)
            sil = renderer(R, t, K, size)
            xy, area = mask_stats(sil, K)
            ok = sil.flatten(1).sum(1) > 0.5
            z = torch.where(ok, z * (area / target_area).sqrt(), z)
            off = xy - t[:, :2] / t[:, 2:3]  # the silhouette centroid relative to the projected origin
            target_xy = torch.where(ok[:, None], target_xy - off, target_xy)
        return z[:, None] * torch.cat([target_xy, torch.ones_like(z)[:, None]], -1)
