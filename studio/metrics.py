"""Evaluation metrics: silhouette IoU, PSNR, SSIM, and surface distances between meshes.

Image metrics take numpy arrays or torch tensors (images in [0, 1]) and return Python floats;
:func:`error_map` colours the per-pixel error that ``evaluate``'s ``heldout.png`` and the
studio's photo / rendering / error view both show.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)

__all__ = ["error_map", "mask_iou", "psnr", "sample_surface", "ssim", "surface_metrics"]


def _np(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu()
        x = x.float() if x.dtype in (torch.bfloat16, torch.float16) else x
        x = x.numpy()
    return np.asarray(x, dtype=dtype)


def mask_iou(pred, gt) -> float:
    """Intersection over union (Jaccard) of two masks [..., H, W], each thresholded at 0.5.

    All leading dimensions are pooled into one IoU. Two empty masks give 1.
    """
    p, g = _np(pred) > 0.5, _np(gt) > 0.5
    assert p.shape == g.shape, (p.shape, g.shape)
    union = np.logical_or(p, g).sum()
    return 1.0 if union == 0 else float(np.logical_and(p, g).sum() / union)


def psnr(pred, gt, mask=None) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1] ([H, W] or [H, W, C]).

    Args:
        mask: optional [H, W]; the mean squared error is taken over the pixels where mask > 0.5
            (all channels). Identical images give inf.
    """
    p, g = _np(pred), _np(gt)
    assert p.shape == g.shape, (p.shape, g.shape)
    se = (p - g) ** 2
    if mask is not None:
        m = _np(mask) > 0.5
        assert m.shape == p.shape[:2], (m.shape, p.shape)
        se = se[m]
        if se.size == 0:
            return float("nan")
    mse = float(se.mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


ERROR_GAIN = 3.0
"""Mean absolute error (over channels) times this is the ramp position of :func:`error_map`:
yellow from an error of 1/3 on."""


def error_map(pred, gt, mask=None, gain: float = ERROR_GAIN) -> np.ndarray:
    """The per-pixel error of two images as a colour image: black -> red -> yellow.

    ``e = clip(gain * mean_c |pred - gt|, 0, 1)`` is coloured ``(clip(2e), clip(2e - 1/2),
    0.3 clip(2e - 1))``: red rises over ``e`` in [0, 1/2], green over [1/4, 3/4], a little
    blue over [1/2, 1], so black where the images agree, orange at ``e = 1/2`` and yellow at
    ``e = 1``. The brightness grows with the error from black, so small errors stay dark
    without a threshold.

    Args:
        pred, gt: [H, W, C] images in [0, 1] (numpy or torch, the same shape).
        mask: optional [H, W]; black where ``mask <= 0.5`` (``evaluate`` scores inside the true
            mask and shows the error there).
        gain: the error shown as full colour is ``1 / gain``.

    Returns:
        [H, W, 3] floats in [0, 1], the inputs' float dtype (float32 for float32 images).
    """
    p, g = _np(pred, None), _np(gt, None)
    assert p.ndim == 3 and p.shape == g.shape, (p.shape, g.shape)
    e = np.clip(np.abs(p - g).mean(-1) * gain, 0, 1)
    if mask is not None:
        m = _np(mask, None) > 0.5
        assert m.shape == e.shape, (m.shape, e.shape)
        e = e * m
    return np.stack([np.clip(2 * e, 0, 1), np.clip(2 * e - 0.5, 0, 1), np.clip(2 * e - 1, 0, 1) * 0.3], -1)


def _gaussian_window(sigma: float = 1.5, radius: int = 5) -> np.ndarray:
    """Normalized 1-D Gaussian taps, as scipy.ndimage.gaussian_filter (truncate = 3.5 -> 11 taps)."""
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def ssim_map(pred, gt, sigma: float = 1.5, radius: int = 5) -> np.ndarray:
    """SSIM map [H - 2r, W - 2r] (Wang et al. 2004), averaged over channels.

    Gaussian window (sigma 1.5, 11x11), K1 = 0.01, K2 = 0.03, data range 1, population
    covariances: the same numbers as skimage's ``structural_similarity(gaussian_weights=True,
    sigma=1.5, use_sample_covariance=False, data_range=1)``. Only pixels whose whole window
    lies inside the image are returned (skimage also crops them from its mean).
    """
    p, g = _np(pred), _np(gt)
    assert p.shape == g.shape, (p.shape, g.shape)
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    H, W, C = p.shape
    if min(H, W) < 2 * radius + 1:
        raise ValueError(f"SSIM needs images of at least {2 * radius + 1} px, got {H}x{W}")
    w = torch.as_tensor(_gaussian_window(sigma, radius))
    # [C, 1, H, W]: each channel an image in a batch; separable valid convolution.
    x = torch.as_tensor(p).permute(2, 0, 1)[:, None]
    y = torch.as_tensor(g).permute(2, 0, 1)[:, None]

    def blur(z: Tensor) -> Tensor:
        z = torch.nn.functional.conv2d(z, w.view(1, 1, -1, 1))
        return torch.nn.functional.conv2d(z, w.view(1, 1, 1, -1))

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s[:, 0].mean(0).numpy()


def ssim(pred, gt, mask=None) -> float:
    """Mean structural similarity of two images in [0, 1] ([H, W, 3] or [H, W]).

    Args:
        mask: optional [H, W]; the SSIM map is averaged over pixels where mask > 0.5 (among
            those more than 5 px from the border, see :func:`ssim_map`), so an all-ones mask
            gives the unmasked value. NaN when no pixel qualifies.
    """
    s = ssim_map(pred, gt)
    if mask is None:
        return float(s.mean())
    m = _np(mask) > 0.5
    assert m.shape == _np(pred).shape[:2], (m.shape,)
    r = 5
    m = m[r:-r, r:-r]
    return float(s[m].mean()) if m.any() else float("nan")


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform (area-weighted) random points on a triangle mesh.

    Returns:
        points [n, 3] and the unit normals [n, 3] of the faces they lie on.
    """
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    a2 = np.linalg.norm(cr, axis=1)
    if not a2.sum() > 0:
        raise ValueError("mesh has zero area")
    face = rng.choice(len(F), size=n, p=a2 / a2.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1  # fold the unit square onto the triangle
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    v0, v1, v2 = V[F[face, 0]], V[F[face, 1]], V[F[face, 2]]
    pts = v0 + u[:, None] * (v1 - v0) + v[:, None] * (v2 - v0)
    nrm = cr[face] / np.maximum(a2[face], 1e-300)[:, None]
    return pts, nrm


def surface_metrics(
    V_pred,
    F_pred,
    V_gt,
    F_gt,
    n_samples: int = 100_000,
    thresholds_rel: tuple[float, ...] = (0.005, 0.01),
    seed: int = 0,
) -> dict[str, float]:
    """Distances between two surfaces from ``n_samples`` uniform random points on each.

    Point-to-point nearest neighbours (scipy cKDTree), so even identical meshes score about
    half the sample spacing, ``0.5 * sqrt(area / n_samples)``, not 0.

    Returns:
        accuracy: mean distance pred -> gt. completeness: mean distance gt -> pred.
        chamfer: their mean. chamfer_rel: chamfer / diagonal.
        normal_consistency: mean |cos| between the face normals of nearest-neighbour pairs,
            averaged over both directions (1 = parallel).
        fscore_<t>: F-score (harmonic mean of precision and recall) at distance t% of the
            diagonal, one key per threshold (``fscore_0.5``, ``fscore_1`` by default).
        diagonal: length of the gt bounding-box diagonal.
    """
    from scipy.spatial import cKDTree

    Vp, Vg = _np(V_pred), _np(V_gt)
    Fp, Fg = _np(F_pred, np.int64), _np(F_gt, np.int64)
    rng = np.random.default_rng(seed)  # one stream: pred and gt get different samples
    pp, np_ = sample_surface(Vp, Fp, n_samples, rng)
    pg, ng = sample_surface(Vg, Fg, n_samples, rng)
    d_pg, i_pg = cKDTree(pg).query(pp)  # pred -> gt
    d_gp, i_gp = cKDTree(pp).query(pg)  # gt -> pred
    diag = float(np.linalg.norm(Vg.max(0) - Vg.min(0)))
    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    nc = 0.5 * (
        np.abs(np.einsum("ij,ij->i", np_, ng[i_pg])).mean() + np.abs(np.einsum("ij,ij->i", ng, np_[i_gp])).mean()
    )
    out = {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "chamfer_rel": 0.5 * (acc + comp) / diag,
        "normal_consistency": float(nc),
    }
    for t in thresholds_rel:
        tau = t * diag
        precision, recall = float((d_pg < tau).mean()), float((d_gp < tau).mean())
        f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
        out[f"fscore_{100 * t:g}"] = f
    out["diagonal"] = diag
    return out
