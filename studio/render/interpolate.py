"""Vertex attributes to pixels with the rasterizer's differentiable barycentrics."""

from __future__ import annotations

from torch import Tensor

from studio.render.rasterize import Fragments


def interpolate_packed(attr: Tensor, frags: Fragments, tri: Tensor) -> Tensor:
    """Interpolate vertex attributes at the covered pixels only.

    Args:
        attr: [V, C] shared by all views, or [B, V, C] per view.
        frags: from ``rasterize``.
        tri: [F, 3] the faces given to ``rasterize``.

    Returns:
        [P, C] one row per covered pixel (order of ``frags.pix``). Differentiable with
        respect to ``attr`` and, through the barycentrics, to the clip-space positions.
    """
    tri = tri.long()
    corner = tri.index_select(0, frags.pix_face)  # [P, 3]
    C = attr.shape[-1]
    if attr.dim() == 3:
        assert attr.shape[0] == frags.batch, attr.shape
        corner = corner + (frags.pix_batch * attr.shape[1])[:, None]
    # index_select (not advanced indexing): its backward is a fast index_add on CPU
    vals = attr.reshape(-1, C).index_select(0, corner.reshape(-1)).reshape(-1, 3, C)
    return (frags.pix_bary.to(vals.dtype)[..., None] * vals).sum(1)


def interpolate(attr: Tensor, frags: Fragments, tri: Tensor, background: float = 0.0) -> Tensor:
    """Interpolate vertex attributes to a dense image.

    Args:
        attr: [V, C] or [B, V, C].
        frags: from ``rasterize``.
        tri: [F, 3].
        background: value of uncovered pixels.

    Returns:
        [B, H, W, C] image.
    """
    return frags.scatter(interpolate_packed(attr, frags, tri), background)
