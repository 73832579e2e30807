"""The NDS objective: mask, shading, Laplacian and normal-consistency terms.

Pure functions returning scalar tensors on the inputs' device and dtype. The definitions and
default weights are those of Neural Deferred Shading (Worchel et al. 2022) and its public
implementation (``nds/losses/``); the weighted sum and the weight schedule (Laplacian and normal
weights x4 after each remeshing) are the session's business (``studio.nds.session``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch
import torch.nn.functional as F
from torch import Tensor

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)

if TYPE_CHECKING:
    from studio.geometry.mesh import MeshTopology

__all__ = [
    "LossWeights",
    "mask_loss",
    "shading_loss",
    "sample_subset",
    "laplacian_loss",
    "normal_consistency_loss",
    "edge_length_loss",
]


@dataclass(frozen=True)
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
    subset (:func:`sample_subset`).
    """
    P = pred_rgb.shape[0]
    assert pred_rgb.shape == (P, 3), pred_rgb.shape
    assert gt_rgb.shape == (P, 3), gt_rgb.shape
    if norm == "l1":
        return F.l1_loss(pred_rgb, gt_rgb.to(pred_rgb.dtype))
    if norm == "l2":
        return F.mse_loss(pred_rgb, gt_rgb.to(pred_rgb.dtype))
    raise ValueError(f"shading loss norm {norm!r}: expected 'l1' or 'l2'")


def sample_subset(
    n: int,
    fraction: float,
    max_count: int = 0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Tensor:  # [K] int64 indices into range(n), sorted
    """Pick a random ``fraction`` of ``n`` candidates (the covered pixels inside the true mask)
    without replacement, at most ``max_count`` of them (0: no cap).

    ``K = max(1, floor(fraction * n))`` (as NDS ``RandomSamples``; never an empty shading mean
    when ``n > 0``), every candidate when ``fraction == 1`` or ``K >= n`` (then the generator is
    not used). The indices are sorted so that gathers walk memory in order. ``generator`` may
    live on the CPU while ``device`` is another.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"shading fraction must be in (0, 1], got {fraction}")
    k = max(1, int(fraction * n)) if fraction < 1 else n
    if max_count > 0:
        k = min(k, int(max_count))
    if k >= n:
        return torch.arange(n, device=device)
    return torch.randperm(n, generator=generator)[:k].to(device).sort().values


def laplacian_loss(
    V: Tensor,  # [N, 3] vertex positions
    topology: MeshTopology,  # of the mesh's faces, N vertices
) -> Tensor:
    """Uniform Laplacian term ``mean_i ||(L V)_i||^2`` with ``L = D^-1 A - I``
    (:meth:`MeshTopology.laplacian`): ``(L V)_i`` is the mean of vertex i's neighbours minus
    ``v_i``; a vertex of degree 0 gets ``(L V)_i = -v_i``, as in NDS / PyTorch3D."""
    return topology.laplacian(V).square().sum(-1).mean()


def normal_consistency_loss(
    face_normals: Tensor,  # [F, 3] face normals (need not be unit length)
    face_pairs: Tensor | MeshTopology,  # [P, 2] int64 pairs of faces sharing an edge, or the topology's
) -> Tensor:
    """``mean (1 - cos(n_a, n_b))^2`` over pairs of faces sharing an edge.

    The cosine is taken of the normalized normals (``F.normalize``, eps 1e-12), so raw cross
    products may be passed; a degenerate face (zero normal) has cosine 0 with every neighbour.
    Given the :class:`MeshTopology`, its ``face_pairs`` through its CSR gathers (a faster backward).
    """
    assert face_normals.dim() == 2 and face_normals.shape[1] == 3, face_normals.shape
    n = F.normalize(face_normals, dim=1)
    if isinstance(face_pairs, Tensor):
        assert face_pairs.dim() == 2 and face_pairs.shape[1] == 2, face_pairs.shape
        cos = (n.index_select(0, face_pairs[:, 0]) * n.index_select(0, face_pairs[:, 1])).sum(dim=1)
    else:
        assert face_pairs.num_faces == face_normals.shape[0], (face_pairs, face_normals.shape)
        ga, gb = face_pairs.pair_faces
        cos = (ga(n) * gb(n)).sum(dim=1)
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
