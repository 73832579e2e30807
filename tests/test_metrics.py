"""Metrics against scikit-image and hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import gaussian_filter
from skimage.metrics import structural_similarity

from studio.metrics import mask_iou, psnr, ssim, surface_metrics

SK = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0)


def _structured(h: int = 48, w: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """A gradient + checkerboard + disc image and a blurred, noisy, shifted copy."""
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    checker = ((np.arange(h)[:, None] // 6 + np.arange(w)[None] // 6) % 2).astype(float)
    disc = ((x - 0.5) ** 2 + (y - 0.35) ** 2 < 0.04).astype(float)
    a = np.stack([x, 0.5 * checker + 0.3 * y, disc], -1).clip(0, 1)
    rng = np.random.default_rng(1)
    b = gaussian_filter(np.roll(a, 1, axis=1), sigma=(1, 1, 0)) + 0.03 * rng.standard_normal(a.shape)
    return a, b.clip(0, 1)


def test_ssim_matches_skimage():
    rng = np.random.default_rng(0)
    a = rng.random((40, 50, 3))
    b = (a + 0.2 * rng.standard_normal(a.shape)).clip(0, 1)
    cases = [(a, b), _structured(), (a, a)]
    for p, g in cases:
        ref = structural_similarity(p, g, channel_axis=-1, **SK)
        assert ssim(p, g) == pytest.approx(ref, abs=1e-4)
        assert ssim(torch.tensor(p, dtype=torch.float32), torch.tensor(g, dtype=torch.float32)) == pytest.approx(
            ref, abs=1e-4
        )
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    # grayscale
    p, g = _structured()
    assert ssim(p[..., 0], g[..., 0]) == pytest.approx(structural_similarity(p[..., 0], g[..., 0], **SK), abs=1e-4)


def test_ssim_with_mask_averages_the_skimage_map():
    p, g = _structured()
    _, S = structural_similarity(p, g, channel_axis=-1, full=True, **SK)  # [H, W, C]
    S = S.mean(-1)
    H, W = S.shape
    mask = np.zeros((H, W), bool)
    mask[10:30, 20:50] = True  # well inside the 5-px border
    assert ssim(p, g, mask=mask) == pytest.approx(S[mask].mean(), abs=1e-6)
    assert ssim(p, g, mask=np.ones((H, W))) == pytest.approx(ssim(p, g), abs=1e-12)
    assert math.isnan(ssim(p, g, mask=np.zeros((H, W))))


def test_psnr_by_hand():
    rng = np.random.default_rng(0)
    g = rng.random((16, 20, 3)) * 0.8
    assert psnr(g + 0.1, g) == pytest.approx(20.0)  # mse 0.01 -> 10 log10(100)
    p = g.copy()
    mask = np.zeros((16, 20), bool)
    mask[:8] = True
    p[8:] = 0.0  # errors only outside the mask
    assert psnr(p, g, mask=mask) == math.inf
    p[:8, :, 0] += 0.3  # inside the mask, one channel in three: mse = 0.09 / 3 = 0.03
    assert psnr(p, g, mask=mask) == pytest.approx(-10 * math.log10(0.03))
    assert psnr(torch.tensor(g + 0.1), torch.tensor(g)) == pytest.approx(20.0)


def test_mask_iou_by_hand():
    a = np.zeros((10, 10))
    b = np.zeros((10, 10))
    a[0:4, 0:5] = 1.0  # 20 px
    b[2:6, 0:5] = 0.9  # 20 px, overlap rows 2-3: 10 px
    assert mask_iou(a, b) == pytest.approx(10 / 30)
    assert mask_iou(torch.tensor(a), torch.tensor(a)) == 1.0
    assert mask_iou(np.full((2, 3, 3), 0.4), np.zeros((2, 3, 3))) == 1.0  # both empty at 0.5
    # leading dims pooled: two images of the pair above and its swap
    assert mask_iou(np.stack([a, b]), np.stack([b, b])) == pytest.approx((10 + 20) / (30 + 20))


KEYS = {"accuracy", "completeness", "chamfer", "chamfer_rel", "normal_consistency", "fscore_0.5", "fscore_1", "diagonal"}


def test_surface_metrics_self_and_scaled():
    s = trimesh.creation.icosphere(4)
    V, F = s.vertices, s.faces
    m = surface_metrics(V, F, V, F, n_samples=20000)
    assert set(m) == KEYS
    assert m["diagonal"] == pytest.approx(2 * math.sqrt(3), rel=1e-3)
    # identical surfaces: only the sample spacing, 0.5 sqrt(4 pi / 20000) ~ 0.0125
    assert m["chamfer"] < 0.015 and m["chamfer_rel"] < 0.005
    assert m["normal_consistency"] > 0.99 and m["fscore_1"] > 0.99
    big = surface_metrics(torch.tensor(V), torch.tensor(F), 1.1 * V, F, n_samples=20000)
    assert big["chamfer"] == pytest.approx(0.1, abs=0.006)
    assert big["accuracy"] == pytest.approx(0.1, abs=0.006) and big["completeness"] == pytest.approx(0.1, abs=0.006)
    assert big["fscore_1"] == 0.0  # 1% of the 3.8 diagonal is 0.038 < 0.1
    assert big["normal_consistency"] > 0.99
    assert surface_metrics(V, F, V, F, n_samples=5000, seed=3) == surface_metrics(V, F, V, F, n_samples=5000, seed=3)


def test_surface_metrics_directions():
    s = trimesh.creation.icosphere(4)
    top = s.faces[s.vertices[s.faces].mean(1)[:, 2] > 0]  # the upper half only
    m = surface_metrics(s.vertices, top, s.vertices, s.faces, n_samples=20000)
    # every predicted point lies on the gt (accurate), half of the gt is missing (incomplete)
    assert m["accuracy"] < 0.015 and m["completeness"] > 10 * m["accuracy"]
    assert 0.4 < m["fscore_1"] < 0.8  # precision ~1, recall ~0.5 -> F ~ 2/3
