"""Differentiable texture lookups: bilinear, mip-mapped, trilinear between levels.

Conventions (the atlas, the bake and the exporters share them):

- A texture is ``[H, W, C]``, row 0 the top row of the image (as PNG stores it).
- ``uv`` in [0, 1]^2: ``u`` runs along the columns, ``v`` down the rows, and the centre of
  texel (row i, col j) is ``((j + 0.5) / W, (i + 0.5) / H)``: glTF's convention (origin at the
  top-left corner of the image). OBJ's (and trimesh's) ``v`` points up: ``v_obj = 1 - v``.
- Outside [0, 1] lookups clamp to the edge texels; a texture atlas never wraps.

The mip pyramid is built by 2x2 box filtering, so each level is a differentiable function of
level 0 and the gradient of a minified lookup lands on the base texels it averages. The level of
detail is ``log2`` of the pixel footprint's size in texels (:func:`texture_lod`: the OpenGL
specification's isotropic rule, or sharper across grazing surfaces), and lookups blend the two
nearest levels linearly (trilinear filtering). The derivatives come from
:func:`uv_screen_jacobian` (analytic, per fragment; no neighbouring pixels needed, so packed
fragments work as they are).

Gradients flow to the texture, to ``uv`` (through the bilinear weights) and to ``lod``
(through the blend between levels); ``torch.autograd.gradcheck`` in float64 checks all three
(tests/test_texture.py). Plain torch: ``index_select`` gathers whose backward is one
``index_add``, so the same code runs on CPU and CUDA.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "gather_taps", "mip_pyramid", "mip_table", "mip_taps", "sample_bilinear", "sample_mip", "texture_lod",
    "uv_screen_jacobian",
]


def mip_pyramid(texture: Tensor, max_levels: int | None = None) -> list[Tensor]:
    """Mip levels of a texture by 2x2 box filtering, level 0 first.

    Args:
        texture: [H, W, C].
        max_levels: at most this many levels (None: down to the first odd side, 1x1 for a
            power-of-two square).

    Returns:
        [L] tensors, level l of shape [H / 2^l, W / 2^l, C]; differentiable w.r.t. ``texture``.
    """
    assert texture.dim() == 3, f"texture must be [H, W, C], got {tuple(texture.shape)}"
    levels = [texture]
    x = texture.permute(2, 0, 1)[None]  # [1, C, H, W]
    while (max_levels is None or len(levels) < max_levels) and x.shape[-1] % 2 == 0 and x.shape[-2] % 2 == 0 \
            and min(x.shape[-2:]) > 1:
        x = F.avg_pool2d(x, 2)
        levels.append(x[0].permute(1, 2, 0))
    return levels


def _bilinear_taps(uv: Tensor, h: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Flat texel indices [P, 4] (row-major within a level of size h x w, [P] each) and
    bilinear weights [P, 4] of the four texels around ``uv`` [P, 2], clamped to the edge."""
    x = uv[:, 0] * w - 0.5
    y = uv[:, 1] * h - 0.5
    x0f, y0f = torch.floor(x.detach()), torch.floor(y.detach())
    fx, fy = x - x0f, y - y0f
    x0, y0 = x0f.long(), y0f.long()
    wi, hi = w.long(), h.long()
    xa, xb = x0.clamp(0, None), (x0 + 1)
    xa = torch.minimum(xa, wi - 1)
    xb = torch.minimum(xb.clamp(0, None), wi - 1)
    ya = torch.minimum(y0.clamp(0, None), hi - 1)
    yb = torch.minimum((y0 + 1).clamp(0, None), hi - 1)
    idx = torch.stack([ya * wi + xa, ya * wi + xb, yb * wi + xa, yb * wi + xb], -1)
    wts = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return idx, wts


def sample_bilinear(texture: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup of one texture level.

    Args:
        texture: [H, W, C].
        uv: [P, 2] (see the module doc for the convention).

    Returns:
        [P, C], differentiable w.r.t. ``texture`` and ``uv``. The same numbers as
        ``grid_sample(align_corners=False, padding_mode="border")`` with ``grid = 2 uv - 1``.
    """
    assert texture.dim() == 3 and uv.dim() == 2 and uv.shape[1] == 2, (texture.shape, uv.shape)
    H, W, C = texture.shape
    uv = uv.to(texture.dtype)
    idx, wts = _bilinear_taps(uv, torch.full_like(uv[:, 0], H), torch.full_like(uv[:, 0], W))
    return gather_taps(texture.reshape(-1, C), idx, wts)


def mip_table(pyramid: list[Tensor]) -> Tensor:
    """[sum_l H_l W_l, C]: every level flattened row-major, level 0 first (what :func:`mip_taps` indexes)."""
    C = pyramid[0].shape[-1]
    return torch.cat([lv.reshape(-1, C) for lv in pyramid]) if len(pyramid) > 1 else pyramid[0].reshape(-1, C)


def mip_taps(shapes: list[tuple[int, int]], uv: Tensor, lod: Tensor | None) -> tuple[Tensor, Tensor]:
    """Texel indices into :func:`mip_table` and weights of trilinear lookups.

    Args:
        shapes: (H_l, W_l) of each pyramid level, level 0 first.
        uv: [P, 2].
        lod: [P] level of detail (clamped to the pyramid; fractions blend the two nearest
            levels), or None: level 0.

    Returns:
        idx [P, K] int64 and weights [P, K] (summing to 1; differentiable w.r.t. ``uv`` and
        ``lod``): K = 8 (two levels of 2 x 2), or K = 4 where no lookup is minified (all
        ``lod <= 0``, or None) or the pyramid has one level.
    """
    assert uv.dim() == 2 and uv.shape[1] == 2, uv.shape
    L = len(shapes)
    if lod is None or L == 1 or not bool((lod > 0).any()):
        H, W = shapes[0]
        return _bilinear_taps(uv, torch.full_like(uv[:, 0], H), torch.full_like(uv[:, 0], W))
    assert lod.shape == uv.shape[:1], (lod.shape, uv.shape)
    lod = lod.to(uv.dtype).clamp(0, L - 1)
    l0 = torch.floor(lod.detach()).long().clamp(max=L - 2)  # [P]; level L - 1 is l0 = L - 2, t = 1
    t = lod - l0.to(lod.dtype)
    sizes = torch.tensor([h * w for h, w in shapes], device=uv.device)
    offsets = torch.cumsum(sizes, 0) - sizes
    hs = torch.tensor([h for h, _ in shapes], device=uv.device, dtype=uv.dtype)
    ws = torch.tensor([w for _, w in shapes], device=uv.device, dtype=uv.dtype)
    idx, wts = [], []
    for dl in (0, 1):
        lv = l0 + dl
        i, wt = _bilinear_taps(uv, hs.index_select(0, lv), ws.index_select(0, lv))
        idx.append(i + offsets.index_select(0, lv)[:, None])
        wts.append(wt * ((1 - t) if dl == 0 else t)[:, None])
    return torch.cat(idx, 1), torch.cat(wts, 1)


class _GatherTaps(torch.autograd.Function):
    """``out[p] = sum_k w[p, k] table[idx[p, k]]``; backward: one scatter-add into the table."""

    @staticmethod
    def forward(ctx, table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
        P, K = idx.shape
        vals = table.index_select(0, idx.reshape(-1)).reshape(P, K, -1)
        ctx.save_for_backward(idx, w, vals if ctx.needs_input_grad[2] else None)
        ctx.rows = table.shape[0]
        return torch.bmm(w.to(vals.dtype)[:, None], vals)[:, 0]

    @staticmethod
    def backward(ctx, g: Tensor):
        idx, w, vals = ctx.saved_tensors
        g_table = g_w = None
        if ctx.needs_input_grad[0]:
            C = g.shape[1]
            contrib = (w.to(g.dtype)[:, :, None] * g[:, None, :]).reshape(-1, C)
            # scatter_add with the index expanded over channels: 1.6x faster than index_add_
            # on CPU (40k fragments x 8 taps x 3, one thread), and int64 (int32 indices: 4x slower)
            flat = idx.reshape(-1, 1).long().expand(-1, C)
            g_table = g.new_zeros(ctx.rows, C).scatter_add_(0, flat, contrib)
        if ctx.needs_input_grad[2]:
            g_w = torch.bmm(vals, g[:, :, None])[..., 0].to(w.dtype)
        return g_table, None, g_w


def gather_taps(table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """Weighted gather ``[T, C], [P, K], [P, K] -> [P, C]``, differentiable w.r.t. ``table`` and ``w``.

    With taps from :func:`mip_taps` on :func:`mip_table`, a trilinear lookup; the taps of a
    fixed set of fragments can be computed once and reused while only the texture changes.
    """
    assert table.dim() == 2 and idx.shape == w.shape and idx.dim() == 2, (table.shape, idx.shape, w.shape)
    return _GatherTaps.apply(table, idx, w)


def sample_mip(pyramid: list[Tensor], uv: Tensor, lod: Tensor | None = None) -> Tensor:
    """Trilinear (mip-mapped) lookup.

    Args:
        pyramid: from :func:`mip_pyramid`, level l of shape [H / 2^l, W / 2^l, C].
        uv: [P, 2].
        lod: [P] level of detail (0: level 0, 1: level 1, fractions blend the two nearest
            levels; clamped to the pyramid). None: level 0 bilinear.

    Returns:
        [P, C], differentiable w.r.t. every level (hence level 0 of the pyramid), ``uv`` and ``lod``.
    """
    shapes = [(lv.shape[0], lv.shape[1]) for lv in pyramid]
    idx, w = mip_taps(shapes, uv.to(pyramid[0].dtype), lod)
    return gather_taps(mip_table(pyramid), idx, w)


def texture_lod(duv: Tensor, size: tuple[int, int], max_anisotropy: float = 1.0) -> Tensor:
    """Level of detail of a lookup from its UV screen derivatives.

    The pixel's footprint in the texture is the ellipse with semi-axes the singular values
    ``s_max >= s_min`` of ``J = d(texel) / d(pixel)``. ``lod = log2(max(s_max / A, s_min))``
    with ``A = max_anisotropy``: A = 1 is the isotropic choice of the OpenGL specification
    (4.6, 8.14.1, with the ellipse's axes for its column lengths), which blurs surfaces seen at
    grazing angles over their long axis; larger A keeps them sharper across it (a single probe:
    aliasing along the long axis grows with A, as hardware anisotropic filtering without its
    extra probes).

    Args:
        duv: [P, 2, 2] ``d(u, v) / d(x, y)`` per pixel step, rows (u, v), columns (x, y).
        size: (H, W) of level 0 of the texture looked up.
        max_anisotropy: A >= 1.

    Returns:
        [P] level of detail in levels of that texture (negative: magnified; :func:`sample_mip`
        clamps).
    """
    assert duv.dim() == 3 and duv.shape[1:] == (2, 2), duv.shape
    assert max_anisotropy >= 1, max_anisotropy
    H, W = size
    J = duv * duv.new_tensor([W, H])[None, :, None]
    fro = J.square().sum((1, 2))
    det = (J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]).abs()
    root = (fro.square() - 4 * det.square()).clamp(min=0).sqrt()
    s_max2 = 0.5 * (fro + root)
    s_min2 = (det.square() / s_max2.clamp(min=1e-30))
    rho2 = torch.maximum(s_max2 / (max_anisotropy * max_anisotropy), s_min2)
    return 0.5 * torch.log2(rho2.clamp(min=1e-30))


def uv_screen_jacobian(
    points: Tensor,
    normals: Tensor,
    face_uv_grad: Tensor,
    center: Tensor,
    R_camera_world: Tensor,
    K: Tensor,
) -> Tensor:
    """Analytic UV screen derivatives of surface points seen by one pinhole camera.

    A pixel step moves the viewing ray, which meets the fragment's (flat) triangle at a point
    that moves by ``dX/dx = z (r_x - r (n . r_x) / (n . r))`` with ``r = (X - C) / z`` the ray
    at unit depth and ``r_x = R^T K^-1 e_x`` its change per pixel; the triangle's affine
    UV map turns that into ``d(uv)/dx = G dX/dx``.

    Args:
        points: [P, 3] world positions of the fragments.
        normals: [P, 3] unit normals of their triangles (the plane the ray slides on).
        face_uv_grad: [P, 2, 3] ``G = d(u, v) / dX`` of each fragment's triangle (:func:`face_uv_gradients`
            in ``studio.texture.atlas``).
        center: [3] camera centre, world.
        R_camera_world: [3, 3].
        K: [3, 3] intrinsics (pixels).

    Returns:
        [P, 2, 2] ``d(u, v) / d(x, y)``; grazing fragments (``n . r`` near 0) get large values,
        hence the coarsest level.
    """
    assert points.dim() == 2 and points.shape[1] == 3, points.shape
    assert normals.shape == points.shape and face_uv_grad.shape == (points.shape[0], 2, 3), (
        normals.shape, face_uv_grad.shape)
    Kinv = torch.linalg.inv(K.to(points.dtype))
    R = R_camera_world.to(points.dtype)
    r_xy = R.T @ Kinv[:, :2]  # [3, 2] world change of the unit-depth ray per pixel in x and y
    d = points - center.to(points.dtype)
    z = d @ R[2]  # [P] depth along the optical axis
    r = d / z[:, None]
    nr = (normals * r).sum(-1)
    nr = torch.where(nr.abs() < 1e-6, torch.full_like(nr, 1e-6), nr)
    n_rxy = normals @ r_xy  # [P, 2]
    dX = z[:, None, None] * (r_xy[None] - r[:, :, None] * (n_rxy / nr[:, None])[:, None, :])  # [P, 3, 2]
    return face_uv_grad @ dX

