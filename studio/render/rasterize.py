"""Triangle rasterization in pure PyTorch: exact z-buffer, differentiable barycentrics.

Two passes, as in a hardware pipeline split the nvdiffrast way:

1. Visibility (no autograd): every triangle expands into the pixel centres of its screen
   bounding box; edge functions decide coverage, the depth is interpolated, and an exact
   z-buffer is resolved by ``scatter_reduce("amin")`` over a packed int64 key
   ``(quantized depth << 32) | face id``. Edge and depth equations are written relative to
   the pixel and the triangle's first vertex, which keeps float32 precise on thin,
   edge-on triangles (REFERENCE.md, measured pitfall 1). Triangles that cross the near
   plane are clipped against it first; triangles entirely behind it are dropped.
2. Barycentrics (autograd): for each covered pixel, the perspective-correct barycentrics of
   the winning triangle are recomputed from the clip-space vertices with the homogeneous
   2-D edge functions (Olano & Greer), which stay valid for clipped triangles, so gradients
   flow from every attribute interpolation back to the vertex positions.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)

_MAX_CANDIDATES = 1 << 24  # triangle-pixel pairs per chunk; bounds peak memory (~0.5 GB)
_KEY_EMPTY = torch.iinfo(torch.int64).max


@dataclasses.dataclass
class Fragments:
    """What ``rasterize`` returns.

    Dense images are ``[B, H, W]``; the packed arrays list only covered pixels (``P`` of
    them), which is what shading needs. Row 0 is the top of the image and pixel (row r,
    col c) is the OpenCV pixel (u=c, v=r).

    Attributes:
        tri_id: [B, H, W] int64 face index, -1 on background.
        pix: [P] int64 flat index of each covered pixel into ``B * H * W``.
        pix_face: [P] int64 face index of each covered pixel.
        pix_bary: [P, 3] perspective-correct barycentrics (differentiable w.r.t. ``pos``).
        pix_depth: [P] camera-space depth (clip w), differentiable.
        resolution: (H, W).
        batch: B.
    """

    tri_id: Tensor
    pix: Tensor
    pix_face: Tensor
    pix_bary: Tensor
    pix_depth: Tensor
    resolution: tuple[int, int]
    batch: int

    @property
    def mask(self) -> Tensor:
        """[B, H, W] bool coverage."""
        return self.tri_id >= 0

    @property
    def pix_batch(self) -> Tensor:
        """[P] view index of each covered pixel."""
        H, W = self.resolution
        return self.pix // (H * W)

    def scatter(self, values: Tensor, background: float = 0.0) -> Tensor:
        """Packed per-pixel values [P, C] -> dense image [B, H, W, C] (differentiable)."""
        H, W = self.resolution
        out = values.new_full((self.batch * H * W, values.shape[-1]), background)
        out = out.index_copy(0, self.pix, values)
        return out.reshape(self.batch, H, W, values.shape[-1])

    @property
    def bary(self) -> Tensor:
        """[B, H, W, 3] dense barycentrics, 0 on background."""
        return self.scatter(self.pix_bary)

    @property
    def depth(self) -> Tensor:
        """[B, H, W] camera-space depth, 0 on background."""
        return self.scatter(self.pix_depth[:, None])[..., 0]


def _check_inputs(pos: Tensor, tri: Tensor) -> tuple[Tensor, Tensor]:
    if pos.dim() == 2:
        pos = pos[None]
    assert pos.dim() == 3 and pos.shape[-1] == 4, f"pos must be [B, V, 4] clip positions, got {tuple(pos.shape)}"
    assert tri.dim() == 2 and tri.shape[-1] == 3, f"tri must be [F, 3], got {tuple(tri.shape)}"
    if tri.dtype != torch.int64:
        tri = tri.long()
    return pos, tri


def rasterize(
    pos: Tensor,
    tri: Tensor,
    resolution: tuple[int, int],
    cull_backfaces: bool = False,
) -> Fragments:
    """Rasterize triangles for a batch of views.

    Args:
        pos: [B, V, 4] clip-space vertex positions (``Cameras.project_clip``).
        tri: [F, 3] vertex indices (int).
        resolution: (H, W) of the images.
        cull_backfaces: skip triangles whose outward side (counter-clockwise winding, right-
            hand normal) faces away from the camera. Exact for closed meshes, halves the work.

    Returns:
        Fragments with the face id per pixel and differentiable perspective-correct
        barycentrics and depth of the visible surface.
    """
    pos, tri = _check_inputs(pos, tri)
    B = pos.shape[0]
    H, W = int(resolution[0]), int(resolution[1])
    with torch.no_grad():
        tri_id = _visibility(pos.detach(), tri, H, W, cull_backfaces)
    pix = (tri_id.reshape(-1) >= 0).nonzero()[:, 0]
    pix_face = tri_id.reshape(-1)[pix]
    bary, depth = _perspective_barycentrics(pos, tri, pix, pix_face, H, W)
    return Fragments(tri_id, pix, pix_face, bary, depth, (H, W), B)


def _pixel_ndc(pix: Tensor, H: int, W: int, dtype) -> tuple[Tensor, Tensor]:
    rem = pix % (H * W)
    row, col = rem // W, rem % W
    px = (2 * col.to(dtype) + 1) / W - 1
    py = (2 * row.to(dtype) + 1) / H - 1
    return px, py


def _perspective_barycentrics(pos, tri, pix, pix_face, H, W) -> tuple[Tensor, Tensor]:
    """[P, 3] barycentrics and [P] depth of faces ``pix_face`` at pixels ``pix``.

    Homogeneous formulation, written relative to the pixel: with x_i' = x_i - px * w_i and
    y_i' = y_i - py * w_i, beta_0 ~ x_1' y_2' - x_2' y_1' (and cyclic), normalised to sum 1.
    """
    b = pix // (H * W)
    V = pos.shape[1]
    corner = (tri.index_select(0, pix_face) + (b * V)[:, None]).reshape(-1)
    v = pos.reshape(-1, 4).index_select(0, corner).reshape(-1, 3, 4)  # [P, 3, 4]
    px, py = _pixel_ndc(pix, H, W, pos.dtype)
    xr = v[..., 0] - px[:, None] * v[..., 3]
    yr = v[..., 1] - py[:, None] * v[..., 3]
    e0 = xr[:, 1] * yr[:, 2] - xr[:, 2] * yr[:, 1]
    e1 = xr[:, 2] * yr[:, 0] - xr[:, 0] * yr[:, 2]
    e2 = xr[:, 0] * yr[:, 1] - xr[:, 1] * yr[:, 0]
    e = torch.stack([e0, e1, e2], -1)
    s = e.sum(-1, keepdim=True)
    s = torch.where(s.abs() < 1e-30, torch.full_like(s, 1e-30), s)
    bary = e / s
    depth = (bary * v[..., 3]).sum(-1)
    return bary, depth


def _clip_near(fv: Tensor) -> tuple[Tensor, Tensor]:
    """Clip triangles [T, 3, 4] against the near plane z = -w.

    Returns sub-triangles [T', 3, 4] and the index [T'] of the triangle each came from.
    Winding is preserved. Triangles fully in front pass unchanged.
    """
    d = fv[..., 2] + fv[..., 3]  # >= 0 in front of the near plane
    inside = d >= 0
    n_in = inside.sum(-1)
    keep_all = n_in == 3
    one = (n_in == 1).nonzero()[:, 0]
    two = (n_in == 2).nonzero()[:, 0]
    out_v = [fv[keep_all]]
    out_i = [keep_all.nonzero()[:, 0]]
    ar = torch.arange(3, device=fv.device)

    def rolled(idx, odd_is_inside):
        # roll each triangle so that its odd vertex comes first (keeps the winding)
        k = (inside[idx] == odd_is_inside).float().argmax(-1)
        order = (k[:, None] + ar[None]) % 3
        v = torch.gather(fv[idx], 1, order[..., None].expand(-1, -1, 4))
        dd = torch.gather(d[idx], 1, order)
        return v, dd

    def cut(va, vb, da, db):
        t = (da / (da - db))[:, None]
        return va + t * (vb - va)

    if len(one):
        v, dd = rolled(one, True)
        i01 = cut(v[:, 0], v[:, 1], dd[:, 0], dd[:, 1])
        i02 = cut(v[:, 0], v[:, 2], dd[:, 0], dd[:, 2])
        out_v.append(torch.stack([v[:, 0], i01, i02], 1))
        out_i.append(one)
    if len(two):
        v, dd = rolled(two, False)
        i01 = cut(v[:, 0], v[:, 1], dd[:, 0], dd[:, 1])
        i02 = cut(v[:, 0], v[:, 2], dd[:, 0], dd[:, 2])
        out_v += [torch.stack([i01, v[:, 1], v[:, 2]], 1), torch.stack([i01, v[:, 2], i02], 1)]
        out_i += [two, two]
    return torch.cat(out_v), torch.cat(out_i)


def _face_corners(pos: Tensor, tri: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Every face in every view: corners [B * F, 3, 4] (clip space), face ids [B * F], view ids [B * F]."""
    B, Vn, _ = pos.shape
    F = tri.shape[0]
    device = pos.device
    # index_select, ~3x faster on CPU than pos[:, tri]
    corner = (tri.reshape(1, -1) + (torch.arange(B, device=device) * Vn)[:, None]).reshape(-1)
    fv = pos.reshape(-1, 4).index_select(0, corner).reshape(B, F, 3, 4)
    face_ids = torch.arange(F, device=device).expand(B, F)
    view_ids = torch.arange(B, device=device)[:, None].expand(B, F)
    return fv.reshape(-1, 3, 4), face_ids.reshape(-1), view_ids.reshape(-1)


def _in_front(fv: Tensor, face_ids: Tensor, view_ids: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The triangles [T, 3, 4] in front of the near plane, those crossing it clipped (rare in object-centric
    scenes, so only where needed), with their face and view ids [T']."""
    d = fv[..., 2] + fv[..., 3]
    all_front = (d >= 0).all(-1) & (fv[..., 3] > 0).all(-1)
    any_front = (d >= 0).any(-1)
    crossing = any_front & ~all_front
    if crossing.any():
        cv, ci = _clip_near(fv[crossing])
        cross_idx = crossing.nonzero()[:, 0][ci]
        fv = torch.cat([fv[all_front], cv])
        face_ids = torch.cat([face_ids[all_front], face_ids[cross_idx]])
        view_ids = torch.cat([view_ids[all_front], view_ids[cross_idx]])
        return fv, face_ids, view_ids
    return fv[all_front], face_ids[all_front], view_ids[all_front]


def _screen_triangles(
    fv: Tensor, face_ids: Tensor, view_ids: Tensor, H: int, W: int, cull_backfaces: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The triangles [T, 3, 4] that can cover a pixel centre, in screen space.

    Returns:
        tf [T', 10] (sx0..2, sy0..2 in pixels, pixel centres at integers; NDC depth sz0..2;
        1 / signed area), the first row y0 [T'] and row count ny [T'] of each, and their face
        and view ids [T'].
    """
    w = fv[..., 3]
    sx = (fv[..., 0] / w + 1) * (0.5 * W) - 0.5
    sy = (fv[..., 1] / w + 1) * (0.5 * H) - 0.5
    sz = fv[..., 2] / w  # NDC depth in [-1, 1] for the visible range
    # Signed area: < 0 for front faces in this y-down frame (see module tests).
    area = (sx[:, 1] - sx[:, 0]) * (sy[:, 2] - sy[:, 0]) - (sx[:, 2] - sx[:, 0]) * (sy[:, 1] - sy[:, 0])
    keep = area.abs() > 1e-12
    if cull_backfaces:
        keep &= area < 0
    y0 = torch.ceil(sy.min(-1).values).clamp(min=0)
    y1 = torch.floor(sy.max(-1).values).clamp(max=H - 1)
    x_lo = sx.min(-1).values
    x_hi = sx.max(-1).values
    keep &= (y1 >= y0) & (x_hi >= 0) & (x_lo <= W - 1) & (sz.min(-1).values <= 1)
    idx = keep.nonzero()[:, 0]
    sx, sy, sz, area = sx[idx], sy[idx], sz[idx], area[idx]
    y0 = y0[idx].long()
    ny = y1[idx].long() - y0 + 1
    tf = torch.cat([sx, sy, sz, (1.0 / area)[:, None]], -1)  # [T, 10]
    return tf, y0, ny, face_ids[idx], view_ids[idx]


def _row_spans(
    tf: Tensor, y0: Tensor, ny: Tensor, face_ids: Tensor, view_ids: Tensor, W: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Each triangle expanded into the pixel rows it crosses, each row into the pixel centres between
    the row's intersections with the triangle's edges.

    Candidates are then about the covered pixels plus two per row, instead of the whole bounding
    box (>= 2x fewer for any triangle, 100x fewer for long thin ones).

    Returns:
        per row R: its triangle's tf [R, 10], (first column, row, face, view) [R, 4] and the
        number of candidate pixels [R].
    """
    device = tf.device
    n_rows = int(ny.sum())
    rt = torch.repeat_interleave(torch.arange(len(ny), device=device), ny, output_size=n_rows)
    rstart = torch.cumsum(ny, 0) - ny
    ry = y0.index_select(0, rt) + (torch.arange(n_rows, device=device) - rstart.index_select(0, rt))
    rf = tf.index_select(0, rt)
    y = ry.to(rf.dtype)
    xl = torch.full_like(y, float("inf"))
    xr = torch.full_like(y, -float("inf"))
    for a_, b_ in ((0, 1), (1, 2), (2, 0)):
        xa, xb, ya, yb = rf[:, a_], rf[:, b_], rf[:, 3 + a_], rf[:, 3 + b_]
        on = (torch.minimum(ya, yb) <= y) & (y <= torch.maximum(ya, yb))
        dy = yb - ya
        flat = dy == 0
        x = xa + (y - ya) / torch.where(flat, torch.ones_like(dy), dy) * (xb - xa)
        x_min = torch.where(flat, torch.minimum(xa, xb), x)
        x_max = torch.where(flat, torch.maximum(xa, xb), x)
        xl = torch.where(on, torch.minimum(xl, x_min), xl)
        xr = torch.where(on, torch.maximum(xr, x_max), xr)
    pad = 0.05  # pixels; the exact edge test below decides, the span only has to contain it
    rx0 = torch.ceil((xl - pad).clamp(min=0, max=W)).long()
    rx1 = torch.floor((xr + pad).clamp(min=-1, max=W - 1)).long()
    counts = (rx1 - rx0 + 1).clamp(min=0)
    ti = torch.stack([rx0, ry, face_ids.index_select(0, rt), view_ids.index_select(0, rt)], -1)  # [R, 4]
    return rf, ti, counts


def _visibility(pos: Tensor, tri: Tensor, H: int, W: int, cull_backfaces: bool) -> Tensor:
    """[B, H, W] int64 id of the nearest face covering each pixel centre, -1 where none."""
    B, _, _ = pos.shape
    F = tri.shape[0]
    device = pos.device
    keys = torch.full((B * H * W,), _KEY_EMPTY, dtype=torch.int64, device=device)
    if F == 0:
        return torch.full((B, H, W), -1, dtype=torch.int64, device=device)
    fv, face_ids, view_ids = _in_front(*_face_corners(pos, tri))
    tf, y0, ny, face_ids, view_ids = _screen_triangles(fv, face_ids, view_ids, H, W, cull_backfaces)
    rf, ti, counts = _row_spans(tf, y0, ny, face_ids, view_ids, W)

    # Process rows in chunks of bounded candidate count.
    csum = torch.cumsum(counts, 0)
    start_t, T = 0, len(counts)
    while start_t < T:
        base = int(csum[start_t - 1]) if start_t > 0 else 0
        end_t = max(int(torch.searchsorted(csum, base + _MAX_CANDIDATES, right=True)), start_t + 1)
        c = counts[start_t:end_t]
        n_cand = int(c.sum())
        if n_cand:
            _rasterize_chunk(keys, c, n_cand, rf[start_t:end_t], ti[start_t:end_t], H, W)
        start_t = end_t

    tri_id = torch.where(keys == _KEY_EMPTY, torch.full_like(keys, -1), keys & 0xFFFFFFFF)
    return tri_id.reshape(B, H, W)


def _rasterize_chunk(keys, counts, n_cand, tf, ti, H, W):
    """Test the candidate pixels of a chunk of row spans and resolve them into ``keys``."""
    device = keys.device
    t = torch.repeat_interleave(torch.arange(len(counts), device=device), counts, output_size=n_cand)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(n_cand, device=device) - start.index_select(0, t)
    g = ti.index_select(0, t)  # x0, y, face, view
    px = g[:, 0] + local
    py = g[:, 1]
    f = tf.index_select(0, t)  # sx0..2, sy0..2, sz0..2, 1/area

    # Edge functions relative to the pixel (precise for thin triangles).
    fx = px.to(tf.dtype)
    fy = py.to(tf.dtype)
    ax, bx, cx = f[:, 0] - fx, f[:, 1] - fx, f[:, 2] - fx
    ay, by, cy = f[:, 3] - fy, f[:, 4] - fy, f[:, 5] - fy
    ia = f[:, 9]
    b0 = (bx * cy - cx * by) * ia
    b1 = (cx * ay - ax * cy) * ia
    b2 = (ax * by - bx * ay) * ia
    inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
    # NDC depth, interpolated relative to the first vertex; must be inside [-1, 1].
    z0 = f[:, 6]
    z = z0 + b1 * (f[:, 7] - z0) + b2 * (f[:, 8] - z0)
    inside &= (z >= -1) & (z <= 1)
    sel = inside.nonzero()[:, 0]
    if len(sel) == 0:
        return
    g, px, py, z = g[sel], px[sel], py[sel], z[sel]
    zq = ((z.double() + 1) * (0.5 * (2**31 - 2))).long()
    key = (zq << 32) | g[:, 2]
    flat = (g[:, 3] * H + py) * W + px
    keys.scatter_reduce_(0, flat, key, reduce="amin", include_self=True)
