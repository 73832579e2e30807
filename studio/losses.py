"""The NDS objective: mask, shading, Laplacian and normal-consistency terms.

Pure functions returning scalar tensors on the inputs' device and dtype. The definitions and
default weights are those of Neural Deferred Shading (Worchel et al. 2022) and its public
implementation (``nds/losses/``); the weighted sum and the weight schedule (Laplacian and normal
weights x4 after each remeshing) are the session's business (``studio.reconstruct``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)

__all__ = [
    "LossWeights",
    "mask_loss",
    "shading_loss",
    "sample_pixels",
    "laplacian_loss",
    "normal_consistency_loss",
    "edge_length_loss",
]


@dataclass
class LossWeights:
    """Initial weights of the NDS objective terms (NDS paper, Sec. 4)."""

    mask: float = 2.0
    """Weight of the mask (silhouette) MSE over the whole image."""
    shading: float = 1.0
    """Weight of the L1 shading term on pixels inside both masks."""
    laplacian: float = 40.0
    """Weight of the uniform Laplacian smoothness term (x4 after each remeshing)."""
    normal: float = 0.1
    """Weight of the normal-consistency term (x4 after each remeshing)."""
    edge: float = 0.0
    """Weight of the edge-length term (mean squared edge length, normalized units; not in NDS,
    0 there; LEO's sphere baseline used it, as PyTorch3D's mesh-fitting recipe does)."""
    shading_fraction: float = 0.75
    """Fraction of the valid pixels (inside both masks) shaded per iteration, drawn at random."""
    shading_pixels: int = 0
    """Most pixels shaded per iteration (a random subset of the ``shading_fraction`` ones; 0: no
    cap, as in NDS). The shading MLP's cost is proportional to it: at 400x300 NDS's 75 % is ~30k
    points an iteration."""


def mask_loss(
    pred_mask: Tensor,  # [B, H, W] rendered (antialiased) coverage in [0, 1]
    gt_mask: Tensor,  # [B, H, W] true mask, float in [0, 1] or bool
) -> Tensor:
    """Mean squared error between rendered and true masks over every pixel of every view."""
    assert pred_mask.dim() == 3, pred_mask.shape
    assert gt_mask.shape == pred_mask.shape, (gt_mask.shape, pred_mask.shape)
    return F.mse_loss(pred_mask, gt_mask.to(pred_mask.dtype))


def shading_loss(
    pred_rgb: Tensor,  # [P, 3] shaded colours of the selected pixels
    gt_rgb: Tensor,  # [P, 3] true colours of the same pixels
    norm: Literal["l1", "l2"] = "l1",
) -> Tensor:
    """Mean absolute error over the selected pixels and channels (NDS uses ``nn.L1Loss``), or
    with ``norm="l2"`` the mean squared error (the shader polish's default: PSNR is an L2 score).

    The caller selects the pixels: inside both the rendered and the true mask, then a random
    subset (:func:`sample_pixels`).
    """
    P = pred_rgb.shape[0]
    assert pred_rgb.shape == (P, 3), pred_rgb.shape
    assert gt_rgb.shape == (P, 3), gt_rgb.shape
    if norm == "l1":
        return F.l1_loss(pred_rgb, gt_rgb.to(pred_rgb.dtype))
    if norm == "l2":
        return F.mse_loss(pred_rgb, gt_rgb.to(pred_rgb.dtype))
    raise ValueError(f"shading loss norm {norm!r}: expected 'l1' or 'l2'")


def sample_pixels(
    valid: Tensor,  # [B, H, W] bool, e.g. rendered_mask & gt_mask
    fraction: float,
    generator: torch.Generator | None = None,
) -> Tensor:  # [K] int64 indices into valid.reshape(-1), sorted
    """Pick a random ``fraction`` of the valid pixels without replacement.

    ``K = floor(fraction * N)`` of the ``N`` valid pixels (as NDS ``RandomSamples``), but at least
    one when ``N > 0`` so the shading mean is never over an empty set; ``fraction == 1`` returns
    every valid pixel. Index with ``image.reshape(-1, C)[idx]`` or
    ``gbuffer.reshape(B * H * W, C)[idx]``. The indices are sorted so the gathers walk memory in
    order. ``generator`` may live on the CPU while ``valid`` is on another device.
    """
    assert valid.dim() == 3, valid.shape
    if valid.dtype != torch.bool:
        raise TypeError(f"valid must be a bool tensor, got {valid.dtype}")
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    idx = valid.reshape(-1).nonzero().squeeze(1)
    n = idx.numel()
    if fraction == 1.0 or n == 0:
        return idx
    k = max(1, int(fraction * n))
    gen_device = generator.device if generator is not None else idx.device
    perm = torch.randperm(n, generator=generator, device=gen_device)[:k].to(idx.device)
    return idx[perm].sort().values


def laplacian_loss(
    V: Tensor,  # [N, 3] vertex positions
    edges: Tensor,  # [E, 2] int64 unique undirected edges (each vertex pair once)
) -> Tensor:
    """Uniform Laplacian term ``mean_i ||(L V)_i||^2`` with ``L = D^-1 A - I``.

    ``(L V)_i`` is the mean of vertex i's neighbours minus ``v_i``. The neighbour sums and the
    degrees are accumulated from the edge list with ``index_add_`` in both directions, which is
    the sparse product ``A V`` without building a sparse matrix (faster on the CPU than
    ``torch.sparse.mm`` and rebuilt for free when remeshing changes the topology). ``edges``
    must list each undirected edge once: a duplicated edge counts twice in both the sum and the
    degree, weighting that neighbour double. A vertex of degree 0 gets ``(L V)_i = -v_i``, as in
    NDS / PyTorch3D's ``laplacian`` (whose ``1/deg`` is 0 there).
    """
    N = V.shape[0]
    assert V.shape == (N, 3), V.shape
    assert edges.dim() == 2 and edges.shape[1] == 2, edges.shape
    e0, e1 = edges[:, 0], edges[:, 1]
    nbr_sum = torch.zeros_like(V).index_add_(0, e0, V.index_select(0, e1)).index_add_(0, e1, V.index_select(0, e0))
    ones = torch.ones(e0.shape[0], device=V.device, dtype=V.dtype)
    deg = torch.zeros(N, device=V.device, dtype=V.dtype).index_add_(0, e0, ones).index_add_(0, e1, ones)
    inv_deg = torch.where(deg > 0, 1.0 / deg.clamp(min=1.0), torch.zeros_like(deg))
    lv = nbr_sum * inv_deg[:, None] - V  # [N, 3] differential coordinates
    return lv.square().sum(dim=1).mean()


def normal_consistency_loss(
    face_normals: Tensor,  # [F, 3] face normals (need not be unit length)
    face_pairs: Tensor,  # [P, 2] int64 pairs of faces sharing an edge
) -> Tensor:
    """``mean (1 - cos(n_a, n_b))^2`` over pairs of faces sharing an edge.

    The cosine is taken of the normalized normals (``F.normalize``, eps 1e-12), so raw cross
    products may be passed; a degenerate face (zero normal) has cosine 0 with every neighbour.
    """
    assert face_normals.dim() == 2 and face_normals.shape[1] == 3, face_normals.shape
    assert face_pairs.dim() == 2 and face_pairs.shape[1] == 2, face_pairs.shape
    n = F.normalize(face_normals, dim=1)
    cos = (n.index_select(0, face_pairs[:, 0]) * n.index_select(0, face_pairs[:, 1])).sum(dim=1)
    return (1.0 - cos).square().mean()


def edge_length_loss(
    V: Tensor,  # [V, 3] vertices
    edges: Tensor,  # [E, 2] int64 unique undirected edges
) -> Tensor:
    """Mean squared edge length (PyTorch3D's ``mesh_edge_loss`` with target length 0): keeps
    the vertices of a deforming mesh spread evenly instead of bunching up."""
    assert V.dim() == 2 and V.shape[1] == 3, V.shape
    assert edges.dim() == 2 and edges.shape[1] == 2, edges.shape
    d = V.index_select(0, edges[:, 0]) - V.index_select(0, edges[:, 1])
    return d.square().sum(dim=1).mean()
