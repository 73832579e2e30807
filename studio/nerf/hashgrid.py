"""Multi-resolution hash encoding (Instant-NGP, Mueller et al. 2022, Sec. 3), in pure PyTorch.

``L`` grids of increasing resolution ``N_l = floor(N_min * b^l)`` cover the unit cube; each
grid vertex owns ``F`` trainable features in a table of ``T`` entries per level. Coarse levels
whose ``(N_l + 1)^3`` vertices fit into ``T`` are indexed densely (collision-free); finer ones
by the paper's spatial hash ``(x * 1) xor (y * 2654435761) xor (z * 805459861) mod T``. A point
is encoded by trilinear interpolation of its cell's 8 corner features on every level, the
levels concatenated: ``[P, 3] -> [P, L * F]``.

Why the layout (measured on the 2-core AVX2 EPYC, torch 2.13): PyTorch's gathers are fast
for 1-D tensors of 4- or 8-byte elements and slow for rows: ``index_select`` of [M, 4] float32
rows cost 11-26 ns an element against 1-3 ns for a 1-D vector. The table is stored as
``[L * T, F]`` float32, and with F = 2 (Instant-NGP's choice) each entry's two features are
fetched as one float64 through a reinterpreting view: one cache access per corner, 2.3x faster
than two gathers from separate feature planes on the satellite's samples. The per-corner
tensors are laid out ``[L, 8, P]`` with the points innermost: broadcasting over size-2 inner
dimensions (corner bits last) made the index arithmetic 2-3x slower. Dense levels use
power-of-two strides ``(1, 2^a, 2^2a)``, so that dense and hashed levels share one formula (xor
of the three axis terms, which equals their sum when the bit fields do not overlap) and one
pass over all levels. Hash products are computed in int32, whose wrap-around keeps the low
bits of the int64 product: the same index modulo any ``T <= 2^31`` (the tests compare with an
int64 reference).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["GridLayout", "HashGrid", "grid_layout", "hash_encode", "hash_encode_head_gradient", "hash_encode_jacobian",
           "hash_encode_reference"]

PRIMES = (1, 2654435761, 805459861)
"""Instant-NGP's hash multipliers per axis (the first is 1 for cache coherence along x)."""


def _int32(v: int) -> int:
    """``v`` as the int32 with the same low 32 bits (two's complement)."""
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= 1 << 31 else v


@dataclass(frozen=True)
class GridLayout:
    """The static shape of a hash grid (no parameters).

    Attributes:
        resolutions: ``L`` cells per axis of each level's grid over the unit cube.
        log2_table_size: ``log2 T``, entries per level.
        features: ``F``, features per entry.
        dense: per level, whether it is indexed densely (no collisions) rather than hashed.
    """

    resolutions: tuple[int, ...]
    log2_table_size: int
    features: int
    dense: tuple[bool, ...]

    @property
    def levels(self) -> int:
        return len(self.resolutions)

    @property
    def table_size(self) -> int:
        return 1 << self.log2_table_size

    @property
    def out_features(self) -> int:
        return self.levels * self.features

    def multipliers(self) -> list[tuple[int, int, int]]:
        """Per level, the int32 multipliers of (x, y, z) whose xor is the entry index."""
        out = []
        for r, dense in zip(self.resolutions, self.dense):
            if dense:
                a = max(1, math.ceil(math.log2(r + 1)))
                out.append((1, 1 << a, 1 << (2 * a)))
            else:
                out.append(tuple(_int32(p) for p in PRIMES))
        return out


def grid_layout(levels: int, features: int, log2_table_size: int, base_resolution: int, finest_resolution: int) -> GridLayout:
    """Instant-NGP's geometric level progression ``N_l = floor(N_min b^l)``, ``b`` chosen so that
    the last level has ``finest_resolution`` cells (Eq. 3 of the paper)."""
    if levels < 1 or features < 1 or not 4 <= log2_table_size <= 30:
        raise ValueError(f"bad hash grid: {levels} levels, {features} features, 2^{log2_table_size} entries")
    if finest_resolution < base_resolution or base_resolution < 2:
        raise ValueError(f"finest resolution {finest_resolution} must be >= base resolution {base_resolution} >= 2")
    b = math.exp(math.log(finest_resolution / base_resolution) / max(levels - 1, 1))
    res = tuple(int(math.floor(base_resolution * b**level + 1e-6)) for level in range(levels))
    dense = tuple(3 * max(1, math.ceil(math.log2(r + 1))) <= log2_table_size for r in res)
    return GridLayout(res, int(log2_table_size), int(features), dense)


@functools.lru_cache(maxsize=64)
def _constants(layout: GridLayout, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """The layout's per-level tensors, made once per device and dtype: resolutions [L] (``dtype``),
    int32 hash multipliers [L, 3, 1] and level offsets [L, 1, 1]. Building them on every call
    was a third of the encoding's time in the marching's small batches (~200 us a call)."""
    res = torch.tensor(layout.resolutions, dtype=dtype, device=device)
    mult = torch.tensor(layout.multipliers(), dtype=torch.int32, device=device)[:, :, None]
    offset = (torch.arange(layout.levels, dtype=torch.int32, device=device) * layout.table_size)[:, None, None]
    return res, mult, offset


def _corners(x: Tensor, layout: GridLayout, weights: bool = True) -> tuple[Tensor, Tensor | None, Tensor]:
    """Entry indices and trilinear weights of every point's 8 cell corners on every level.

    Args:
        x: [P, 3] points in the unit cube (clamped into it).
        weights: False: ``w`` is None (the nested interpolations of :func:`_trilinear`
            need only ``frac``).

    Returns:
        idx: [L, 8, P] int32 index into the flat ``L * T`` table (level offset included).
        w: [L, 8, P] trilinear weights (sum 1 over the corners).
        frac: [L, 3, P] position inside the cell, for the position gradient.
        Corner ``c`` has bits (z, y, x) = (c >> 2, c >> 1, c) & 1.
    """
    P = x.shape[0]
    L = layout.levels
    T = layout.table_size
    res, mult, level_offset = _constants(layout, x.device, x.dtype)
    xt = x.detach().clamp(0.0, 1.0 - 1e-6).t()  # [3, P]
    pos = xt[None] * res[:, None, None]  # [L, 3, P]
    cell = pos.floor()
    frac = pos - cell
    h0 = cell.to(torch.int32) * mult  # int32 wrap-around = low bits of the int64 product
    h1 = h0 + mult
    hh = torch.stack([h0, h1], 2) & (T - 1)  # [L, 3, 2, P]
    hx = hh[:, 0] | level_offset  # [L, 2, P]; the offset's bits lie above every index bit
    hxy = hh[:, 1, :, None] ^ hx[:, None]  # [L, 2(y), 2(x), P]
    idx = (hh[:, 2, :, None, None] ^ hxy[:, None]).reshape(L, 8, P)
    if not weights:
        return idx, None, frac
    wt = torch.stack([1 - frac, frac], 2)  # [L, 3, 2, P]
    wxy = wt[:, 1, :, None] * wt[:, 0, None]  # [L, 2, 2, P]
    w = (wt[:, 2, :, None, None] * wxy[:, None]).reshape(L, 8, P)
    return idx, w, frac


def _pairs(table: Tensor) -> Tensor | None:
    """A [M] complex64 view of a contiguous [M, 2] float32 table (each entry's two features as
    one element), else None."""
    if table.dim() == 2 and table.shape[1] == 2 and table.dtype == torch.float32 and table.is_contiguous():
        return torch.view_as_complex(table)
    return None


def _gather(table: Tensor, flat: Tensor) -> Tensor:
    """[n, F] rows ``table[flat]`` of a [M, F] table: for float32 pairs one float64 gather (see
    the module docstring), else a row gather."""
    if _pairs(table) is not None:
        return table.view(torch.float64).reshape(-1).index_select(0, flat).view(torch.float32).reshape(-1, 2)
    if table.shape[1] == 1:
        return table.reshape(-1).index_select(0, flat)[:, None]
    return table.index_select(0, flat)


def _scatter_grad(grad_table: Tensor, idx: Tensor, w: Tensor, go: Tensor) -> None:
    """grad_table [L*T, F] += the table gradient of ``go`` [L, P, F], in place: one 1-D
    ``scatter_add_`` (of complex64 pairs for F = 2: 1.6x faster than of floats; ``index_add_``
    of rows was slower still)."""
    pairs = _pairs(grad_table)
    if pairs is not None:
        src = w * torch.view_as_complex(go.contiguous())[:, None]  # [L, 8, P]
        pairs.scatter_add_(0, idx.reshape(-1).long(), src.reshape(-1))
        return
    F = grad_table.shape[1]
    index = idx.long()[..., None] * F + torch.arange(F, device=idx.device)  # [L, 8, P, F]
    grad_table.view(-1).scatter_add_(0, index.reshape(-1), (w[..., None] * go[:, None]).reshape(-1))


CHUNK = 4096
"""Points per block of the encoding's forward and backward: every [L, 8, P] temporary then
stays in the cache (4096 points: 2 MB at 16 levels). Whole batches of 150k samples made each
elementwise op stream 70 MB through memory, 3-4x slower per point."""


def _encode_blocks(x: Tensor, table: Tensor, layout: GridLayout) -> Tensor:
    """[P, 3] -> [P, L * F] without autograd, in blocks of :data:`CHUNK` points."""
    if x.shape[0] <= CHUNK:
        return _block_encode(x, table, layout)[0]
    out = x.new_empty(x.shape[0], layout.out_features, dtype=table.dtype)
    for s in range(0, x.shape[0], CHUNK):
        out[s : s + CHUNK] = _block_encode(x[s : s + CHUNK], table, layout)[0]
    return out


class _HashEncode(torch.autograd.Function):
    """The encoding, in blocks of :data:`CHUNK` points; the backward recomputes each block's
    corners (cheaper than reading saved [L, 8, P] indices and weights back from memory). With
    ``sink`` (a :class:`HashGrid`), the table's gradient is added in place into
    ``sink.table.grad`` instead of being returned: a fresh 8.4M-entry gradient per step (the
    default table) cost 20 ms of page faults alone."""

    @staticmethod
    def forward(ctx, x: Tensor, table: Tensor, layout: GridLayout, sink, given: Tensor | None = None) -> Tensor:
        out = _encode_blocks(x, table, layout) if given is None else given.clone()
        ctx.layout, ctx.sink = layout, sink
        ctx.save_for_backward(x, table)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        x, table = ctx.saved_tensors
        layout: GridLayout = ctx.layout
        F, L, P = layout.features, layout.levels, x.shape[0]
        grad_x = grad_table = None
        if ctx.sink is not None:
            param = ctx.sink.table
            if param.grad is None:
                param.grad = torch.zeros_like(param)
            grad_table = param.grad
        elif ctx.needs_input_grad[1]:
            grad_table = torch.zeros_like(table)
        if ctx.needs_input_grad[0]:
            grad_x = torch.empty_like(x)
            res = _constants(layout, x.device, table.dtype)[0]
        for s in range(0, P, CHUNK):
            idx, w, frac = _corners(x[s : s + CHUNK], layout)
            go = grad_out[s : s + CHUNK].reshape(-1, L, F).transpose(0, 1)  # [L, P, F]
            if grad_table is not None:
                _scatter_grad(grad_table, idx, w, go)
            if grad_x is not None:
                grad_x[s : s + CHUNK] = _position_grad(table, idx, frac, go, res).to(x.dtype)
        return grad_x, None if ctx.sink is not None else grad_table, None, None, None


def _trilinear(g: Tensor, frac: Tensor, res: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """Trilinear interpolation (and its position derivative) as nested linear interpolations.

    Args:
        g: [L, 2(z), 2(y), 2(x), p, ...] corner values (corner bits as in :func:`_corners`).
        frac: [L, 3, p] position inside the cell.
        res: [L] cells per axis, for the derivative; None: no derivative.

    Returns:
        enc [L, p, ...] and jac [3, L, p, ...] (``d enc / d x_k``, unit-cube coordinates) or None.
        Interpolating along x, then y, then z, the difference each step takes is the
        derivative along its axis: 7 interpolations, 3 more for the derivatives, and no [L, 8, p]
        corner weights (1.25x quicker than the weighted sum of 8 corners for the encoding,
        and 2x for it with its Jacobian, than the products of weights and weight derivatives).
    """
    tail = (None,) * (g.dim() - 5)
    fx, fy, fz = (frac[:, k][(slice(None), slice(None), *tail)] for k in range(3))  # [L, p, 1...]
    dx = g[:, :, :, 1] - g[:, :, :, 0]  # [L, z, y, p, ...]
    gx = g[:, :, :, 0] + fx[:, None, None] * dx
    dy = gx[:, :, 1] - gx[:, :, 0]  # [L, z, p, ...]
    gxy = gx[:, :, 0] + fy[:, None] * dy
    dz = gxy[:, 1] - gxy[:, 0]  # [L, p, ...]
    enc = gxy[:, 0] + fz * dz
    if res is None:
        return enc, None
    dxy = dx[:, :, 0] + fy[:, None] * (dx[:, :, 1] - dx[:, :, 0])  # [L, z, p, ...]
    jx = dxy[:, 0] + fz * (dxy[:, 1] - dxy[:, 0])
    jy = dy[:, 0] + fz * (dy[:, 1] - dy[:, 0])
    return enc, torch.stack([jx, jy, dz]) * res[(None, slice(None), None, *tail)]


def _block_encode(x: Tensor, table: Tensor, layout: GridLayout, res: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """One block of points: enc [p, L * F] (level-major) and, with ``res``, jac [3, L, p, F]
    (``d enc / d x_k``). Float32 feature pairs are interpolated as complex64 numbers: a real
    weight times a complex value scales both features, 5x faster than broadcasting over a
    trailing dimension of 2."""
    L, F = layout.levels, layout.features
    idx, _, frac = _corners(x, layout, weights=False)
    p = idx.shape[-1]
    g = _gather(table, idx.reshape(-1)).view(L, 2, 2, 2, p, F)
    pairs = _pairs(table) is not None
    enc, jac = _trilinear(torch.view_as_complex(g) if pairs else g, frac, res)
    if pairs:
        enc = torch.view_as_real(enc)  # [L, p, 2]
        jac = None if jac is None else torch.view_as_real(jac)  # [3, L, p, 2]
    return enc.transpose(0, 1).reshape(p, L * F), jac


def _position_grad(table: Tensor, idx: Tensor, frac: Tensor, go: Tensor, res: Tensor) -> Tensor:
    """[P, 3] d(sum go * encoding)/dx: the derivative of trilinear interpolation inside each cell
    (the encoding is continuous and piecewise polynomial; on cell faces one side's derivative)."""
    L, P = frac.shape[0], frac.shape[-1]
    g = (_gather(table, idx.reshape(-1)).view(L, 8, P, -1) * go[:, None]).sum(-1)  # [L, 8, P]
    return _trilinear(g.view(L, 2, 2, 2, P), frac, res)[1].sum(1).t()


@torch.no_grad()
def hash_encode_jacobian(x: Tensor, table: Tensor, layout: GridLayout) -> tuple[Tensor, Tensor]:
    """The encoding and its Jacobian with respect to the position, without autograd.

    Args:
        x: [P, 3] points in the unit cube; table, layout: as :func:`hash_encode`.

    Returns:
        enc: [P, L * F] as :func:`hash_encode`.
        jac: [3, P, L * F], ``jac[k] = d enc / d x_k`` (inside cells).
    """
    P, E = x.shape[0], layout.out_features
    res = _constants(layout, x.device, table.dtype)[0]
    enc_t = x.new_empty(P, E, dtype=table.dtype)
    jac_t = x.new_empty(3, P, E, dtype=table.dtype)
    for s in range(0, P, CHUNK):
        enc, jac = _block_encode(x[s : s + CHUNK], table, layout, res)
        enc_t[s : s + CHUNK] = enc
        jac_t[:, s : s + CHUNK] = jac.transpose(1, 2).reshape(3, -1, E)
    return enc_t, jac_t


@torch.no_grad()
def hash_encode_head_gradient(x: Tensor, table: Tensor, layout: GridLayout,
                              head: Callable[[Tensor], tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """A function of the encoding and the position gradient of one of its outputs, block by
    block (every temporary stays in the cache; no [3, P, L * F] Jacobian in memory).

    Args:
        x: [P, 3] points in the unit cube; table, layout: as :func:`hash_encode`.
        head: enc [p, L * F] -> (out [p, ...], v [p, L * F]), ``v`` the gradient of the output
            to differentiate with respect to the encoding (one reverse-mode pass of a small MLP).

    Returns:
        out [P, ...] (the head's outputs) and grad [P, 3] = ``v . d enc / d x`` (inside cells).
    """
    P, L, F = x.shape[0], layout.levels, layout.features
    res = _constants(layout, x.device, table.dtype)[0]
    outs, grads = [], []
    for s in range(0, P, CHUNK):
        enc, jac = _block_encode(x[s : s + CHUNK], table, layout, res)
        out, v = head(enc)
        vl = v.reshape(-1, L, F).transpose(0, 1)  # [L, p, F]
        grads.append((jac * vl).sum((1, 3)).t())  # [p, 3]
        outs.append(out)
    if not outs:  # no points: the head's outputs of an empty encoding
        return head(table.new_zeros(0, layout.out_features))[0], x.new_zeros(0, 3)
    return torch.cat(outs), torch.cat(grads)


def hash_encode(x: Tensor, table: Tensor, layout: GridLayout) -> Tensor:
    """Encode points with a multi-resolution hash grid.

    Args:
        x: [P, 3] points in the unit cube [0, 1]^3 (clamped into it).
        table: [L * T, F] features (level l's entries at rows l * T ... (l + 1) * T - 1).
        layout: the grid's static shape (:func:`grid_layout`).

    Returns:
        [P, L * F] features, level-major (level 0's F features first). Differentiable with
        respect to ``table`` and (first order, inside cells) ``x``.
    """
    assert x.dim() == 2 and x.shape[1] == 3, x.shape
    assert table.shape == (layout.levels * layout.table_size, layout.features), (table.shape, layout)
    if x.shape[0] == 0:
        return table.new_zeros(0, layout.out_features)
    if not (torch.is_grad_enabled() and (x.requires_grad or table.requires_grad)):
        return _encode_blocks(x, table, layout)  # the marching's many small no-grad batches
    return _HashEncode.apply(x, table, layout, None)


def hash_encode_reference(x: Tensor, table: Tensor, layout: GridLayout) -> Tensor:
    """The same encoding written plainly (int64 hash with the true primes, a loop over levels and
    corners, autograd through indexing): the slow reference the tests compare against."""
    T = layout.table_size
    out = []
    xc = x.clamp(0.0, 1.0 - 1e-6)
    for level, (r, dense) in enumerate(zip(layout.resolutions, layout.dense)):
        pos = xc * r
        cell = pos.detach().floor()
        frac = pos - cell
        c = cell.long()
        acc = 0
        for corner in range(8):
            bits = torch.tensor([corner & 1, (corner >> 1) & 1, (corner >> 2) & 1], device=x.device)
            v = c + bits  # [P, 3] vertex coordinates
            if dense:
                a = max(1, math.ceil(math.log2(r + 1)))
                e = v[:, 0] + (v[:, 1] << a) + (v[:, 2] << (2 * a))
            else:
                e = (v[:, 0] * PRIMES[0]) ^ (v[:, 1] * PRIMES[1]) ^ (v[:, 2] * PRIMES[2])
            e = (e % T) + level * T
            wk = torch.where(bits.bool(), frac, 1 - frac).prod(-1)  # [P]
            acc = acc + wk[:, None] * table[e]
        out.append(acc)
    return torch.cat(out, -1)


class HashGrid(torch.nn.Module):
    """The encoding with its trainable table (Instant-NGP init: uniform in [-1e-4, 1e-4]).

    Args:
        layout: the grid's static shape (:func:`grid_layout`).
        generator: random source for the initialization.
    """

    def __init__(self, layout: GridLayout, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.layout = layout
        init = torch.rand(layout.levels * layout.table_size, layout.features, generator=generator) * 2e-4 - 1e-4
        self.table = torch.nn.Parameter(init)

    @property
    def out_features(self) -> int:
        return self.layout.out_features

    def forward(self, x: Tensor, given: Tensor | None = None) -> Tensor:  # [P, 3] in [0, 1]^3 -> [P, L * F]
        """:func:`hash_encode` of ``x`` with the module's table. Under autograd the table's
        gradient is accumulated in place into ``table.grad`` (kept allocated: clear it with
        ``optimizer.zero_grad(set_to_none=False)``); it reaches ``table.grad`` only, not
        ``torch.autograd.grad`` (use :func:`hash_encode` for that).

        ``given``: this table's encoding of ``x``, computed earlier without autograd (the
        marching's): returned as the result (a copy under autograd, whose backward is the
        encoding's), not recomputed."""
        assert x.dim() == 2 and x.shape[1] == 3, x.shape
        if x.shape[0] == 0:
            return self.table.new_zeros(0, self.layout.out_features)
        if torch.is_grad_enabled() and self.table.requires_grad:
            # a detached alias that requires grad makes autograd call the backward, which adds
            # the gradient into self.table.grad and returns none for the alias
            return _HashEncode.apply(x, self.table.detach().requires_grad_(), self.layout, self, given)
        return hash_encode(x, self.table, self.layout) if given is None else given
