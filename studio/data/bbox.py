"""Bounding boxes of the object: estimated from masks and cameras, and checked against views.

The estimate bounds a coarse visual hull, with the NDS rule for it (REFERENCE.md): a grid
point is kept when it projects inside the image and inside the (slightly dilated) mask of every
view. The grid starts as a cube around the point closest to the rays through the mask
centroids, sized from the masks' pixel extents; it doubles while the hull touches its faces,
then a finer grid refines the bound. The object lies inside its visual hull, so when it stays
in frame in every view the box contains it, as tightly as the views allow (a side that no view
sees edge-on, such as the back of a half-orbit capture, stays loose). When the object leaves
the frame of some views those views carve it; the box's faces are then pushed out until its
projection covers every mask pixel of every view.

Internally numpy, one view at a time: these are many small array operations, which
multi-threaded torch runs slowly on a loaded CPU.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from studio.cameras import Cameras

_CORNER_INDEX = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
_PAIRS = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)])  # 28 corner pairs


def box_corners(bbox: Tensor) -> Tensor:
    """[8, 3] corners of a box given as [2, 3] (min row, max row)."""
    return bbox[torch.as_tensor(_CORNER_INDEX, device=bbox.device), torch.arange(3, device=bbox.device)]


def _np_cameras(cameras: Cameras) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
    return f(cameras.K), f(cameras.R), f(cameras.t)


def _project_corners(cameras: Cameras, bbox: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Box corners in every view: uv [N, 8, 2] pixels and depth z [N, 8]."""
    K, R, t = _np_cameras(cameras)
    b = bbox.detach().cpu().double().numpy()
    X = b[_CORNER_INDEX, np.arange(3)]  # [8, 3]
    xc = np.einsum("nij,pj->npi", R, X) + t[:, None]
    z = xc[..., 2]
    x = np.einsum("nij,npj->npi", K, xc)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = x[..., :2] / z[..., None]
    return uv, z


def _row_intervals(uv: np.ndarray, rows: np.ndarray, tol_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Per view and image row, the u-interval [lo, hi] of the convex hull of 8 projected points.

    The hull's intersection with a row is spanned by the row's intersections with the 28
    segments between the points. Rows within ``tol_px`` of the hull's top or bottom take the
    interval of that extreme row; intervals are widened by ``tol_px``.

    Args:
        uv: [N, 8, 2]; rows: [H] row coordinates. Returns lo, hi: [N, H] (lo > hi: empty).
    """
    v = uv[..., 1]
    vmin, vmax = v.min(1, keepdims=True), v.max(1, keepdims=True)  # [N, 1]
    r = np.broadcast_to(rows[None], (len(uv), len(rows)))
    r = np.where((r < vmin) & (r >= vmin - tol_px), vmin, r)
    r = np.where((r > vmax) & (r <= vmax + tol_px), vmax, r)
    p, q = uv[:, _PAIRS[:, 0]], uv[:, _PAIRS[:, 1]]  # [N, 28, 2]
    dv = q[..., 1] - p[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (r[:, None, :] - p[..., 1:2]) / dv[..., None]  # [N, 28, H]
        ok = (s >= 0) & (s <= 1) & (np.abs(dv)[..., None] > 1e-12)
        u = p[..., 0:1] + s * (q[..., 0:1] - p[..., 0:1])
    lo = np.where(ok, u, np.inf).min(1) - tol_px
    hi = np.where(ok, u, -np.inf).max(1) + tol_px
    return lo, hi


class _MaskRows:
    """Row-wise prefix counts of mask pixels: a projected box is convex, so it covers one
    interval of pixels per row, and two lookups count the covered mask pixels of a row."""

    def __init__(self, masks: Tensor) -> None:
        fg = (masks > 0.5).cpu().numpy()
        N, H, W = fg.shape
        self.csum = np.zeros((N, H, W + 1), dtype=np.int32)
        np.cumsum(fg, axis=2, out=self.csum[:, :, 1:])
        self.total = self.csum[:, :, -1].sum(1)

    def coverage(self, cameras: Cameras, bbox: Tensor, tol_px: float = 0.5) -> np.ndarray:
        N, H, W1 = self.csum.shape
        uv, z = _project_corners(cameras, bbox)
        behind = (z <= 0).any(1)
        uv = np.where(behind[:, None, None], 0.0, uv)
        lo, hi = _row_intervals(uv, np.arange(H, dtype=np.float64), tol_px)
        first = np.clip(np.ceil(lo), 0, W1 - 1).astype(np.int64)
        last = np.clip(np.floor(hi) + 1, 0, W1 - 1).astype(np.int64)  # exclusive
        last = np.maximum(last, first)
        n_idx, r_idx = np.arange(N)[:, None], np.arange(H)[None]
        inside = (self.csum[n_idx, r_idx, last] - self.csum[n_idx, r_idx, first]).sum(1)
        cov = inside / np.maximum(self.total, 1)
        cov[(self.total == 0) | behind] = 1.0
        return cov


def mask_coverage(cameras: Cameras, masks: Tensor, bbox: Tensor, tol_px: float = 0.5) -> Tensor:
    """[N] fraction of each view's mask pixels (mask > 0.5) whose centre lies inside the box's
    projection (``tol_px`` of slack); 1 for an empty mask or a box reaching behind the camera.

    Args:
        masks: [N, H, W].
        bbox: [2, 3].
    """
    N, H, W = masks.shape
    assert len(cameras) == N and (cameras.width, cameras.height) == (W, H)
    return torch.from_numpy(_MaskRows(masks).coverage(cameras, bbox, tol_px)).to(masks.device)


def box_overlaps_image(cameras: Cameras, bbox: Tensor) -> Tensor:
    """[N] bool: the box's projection overlaps the image. A box reaching behind the camera
    counts as overlapping when part of it lies in front."""
    H = cameras.height
    uv, z = _project_corners(cameras, bbox)
    behind = (z <= 0).any(1)
    uv = np.where(behind[:, None, None], 0.0, uv)
    lo, hi = _row_intervals(uv, np.arange(H, dtype=np.float64), 0.5)
    hit = ((hi >= -0.5) & (lo <= cameras.width - 0.5) & (lo <= hi)).any(1)
    out = np.where(behind, (z > 0).any(1), hit)
    return torch.from_numpy(out).to(cameras.device)


def _carve(
    cameras: Cameras, fg: np.ndarray, lo: np.ndarray, hi: np.ndarray, res: int
) -> tuple[np.ndarray, np.ndarray]:
    """Visual-hull occupancy [res, res, res] of a grid over the box (lo, hi), and its axes [3, res].

    The grid is separable, so a view's projection of all points is a sum of per-axis terms.
    Coordinates are taken relative to the grid centre so that float32 stays precise far from 0.
    """
    axes = np.stack([np.linspace(lo[d], hi[d], res) for d in range(3)])
    origin = 0.5 * (lo + hi)
    K, R, t = _np_cameras(cameras)
    P = K @ np.concatenate([R, (t + R @ origin)[..., None]], 2)  # [N, 3, 4]
    keep = np.ones((res, res, res), dtype=bool)
    W, H = cameras.width, cameras.height
    for i in range(len(P)):
        c = [np.outer(axes[d] - origin[d], P[i, :, d]).astype(np.float32) for d in range(3)]  # [res, 3]
        x = c[0][:, None, None] + c[1][None, :, None] + (c[2] + P[i, :, 3].astype(np.float32))[None, None]
        z = x[..., 2]
        front = z > 0
        zs = np.where(front, z, np.float32(1))
        u, v = np.rint(x[..., 0] / zs), np.rint(x[..., 1] / zs)
        in_img = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        ui = np.clip(u, 0, W - 1).astype(np.int64)
        vi = np.clip(v, 0, H - 1).astype(np.int64)
        keep &= in_img & fg[i][vi, ui]
    return keep, axes


def _occupied_bounds(occ: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.empty(3), np.empty(3)
    for d in range(3):
        hit = np.nonzero(occ.any(axis=tuple(a for a in range(3) if a != d)))[0]
        lo[d], hi[d] = axes[d, hit[0]], axes[d, hit[-1]]
    return lo, hi


def _touching(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which faces (min side [3], max side [3]) the occupied cells touch."""
    t_lo = np.array([occ[0].any(), occ[:, 0].any(), occ[:, :, 0].any()])
    t_hi = np.array([occ[-1].any(), occ[:, -1].any(), occ[:, :, -1].any()])
    return t_lo, t_hi


def _ray_centre(fg: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[3] the least-squares closest point to the rays through the centroids of the masks ``fg`` [N, H, W]."""
    H, W = fg.shape[1:]
    area = fg.sum((1, 2)).astype(np.float64)
    cx = (fg.sum(1) * np.arange(W)).sum(1) / area
    cy = (fg.sum(2) * np.arange(H)).sum(1) / area
    pix = np.stack([cx, cy, np.ones_like(cx)], -1)
    d = np.einsum("nji,nj->ni", R, np.linalg.solve(K, pix[..., None])[..., 0])  # R^T K^-1 x
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = -np.einsum("nji,nj->ni", R, t)  # camera centres
    A = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    return np.linalg.lstsq(A.sum(0), np.einsum("nij,nj->i", A, o), rcond=None)[0]


def _half_size(fg: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, centre: np.ndarray) -> float:
    """Half side of a cube about ``centre`` [3] that holds the object: the farthest corner of each mask's
    pixel bounds from the projected centre, back-projected at the centre's depth (x 1.2)."""
    xc = np.einsum("nij,j->ni", R, centre) + t
    z = xc[:, 2]
    if (z <= 0).any():
        raise ValueError(
            "the rays through the mask centres do not meet in front of the cameras (check the camera convention)"
        )
    uv = np.einsum("nij,nj->ni", K, xc)[:, :2] / z[:, None]
    cols, rows = fg.any(1), fg.any(2)
    radius = 0.0
    for i in range(len(fg)):
        c, r = np.nonzero(cols[i])[0], np.nonzero(rows[i])[0]
        du = max(abs(c[0] - uv[i, 0]), abs(c[-1] - uv[i, 0]))
        dv = max(abs(r[0] - uv[i, 1]), abs(r[-1] - uv[i, 1]))
        radius = max(radius, math.hypot(du, dv) * z[i] / (0.5 * (K[i, 0, 0] + K[i, 1, 1])))
    return 1.2 * radius + 1e-9


def _coarse_pass(
    cams: Cameras, fg_dil: np.ndarray, lo: np.ndarray, hi: np.ndarray, resolution: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cube (lo, hi) [3] doubled until the hull is strictly inside: occupancy [r, r, r], axes [3, r], lo, hi."""
    for _ in range(8):
        occ, axes = _carve(cams, fg_dil, lo, hi, resolution)
        if not occ.any():
            raise ValueError(
                "no point projects inside every mask: masks and cameras disagree (check the camera convention)"
            )
        t_lo, t_hi = _touching(occ)
        if not (t_lo.any() or t_hi.any()):
            return occ, axes, lo, hi
        mid, size = 0.5 * (lo + hi), hi - lo
        lo, hi = mid - size, mid + size
    raise ValueError("the masks' visual hull is unbounded (do the masks fill the images?)")


def _fine_pass(
    cams: Cameras, fg_dil: np.ndarray, occ: np.ndarray, axes: np.ndarray, lo: np.ndarray, hi: np.ndarray, resolution: int
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds lo, hi [3] of a finer grid inside the coarse pass's (occ, axes over lo, hi); faces the hull
    still touches move out by a coarse cell. The coarse bound when the hull is thinner than the fine spacing."""
    cell_c = (hi - lo) / (resolution - 1)
    lo_c, hi_c = _occupied_bounds(occ, axes)
    lo, hi = lo_c - cell_c, hi_c + cell_c
    res2 = resolution * 4 // 3
    for _ in range(8):
        occ2, axes2 = _carve(cams, fg_dil, lo, hi, res2)
        if not occ2.any():  # the hull is thinner than the fine spacing: keep the coarse bound
            break
        t_lo, t_hi = _touching(occ2)
        if not (t_lo.any() or t_hi.any()):
            break
        lo, hi = lo - cell_c * t_lo, hi + cell_c * t_hi
    if occ2.any():
        cell = (hi - lo) / (res2 - 1)
        lo, hi = _occupied_bounds(occ2, axes2)
        lo, hi = lo - cell, hi + cell
    return lo, hi


def _cover_masks(cams: Cameras, fg: np.ndarray, bbox: Tensor) -> Tensor:
    """``bbox`` [2, 3] with faces pushed out, greedily, until its projection covers every mask pixel.

    Views that carve an object leaving their frame can leave other views' mask pixels outside
    the box: each step moves out the faces whose move covers more mask pixels (all of them
    when no single face helps), by 2 % of the box's longest side.
    """
    rows_ = _MaskRows(torch.from_numpy(fg))
    cov = rows_.coverage(cams, bbox, 0.0).sum()
    step = 0.02 * float((bbox[1] - bbox[0]).max())
    for _ in range(100):
        if cov >= len(fg) - 1e-12:
            break
        gains = []
        for side in range(2):
            for ax in range(3):
                b = bbox.clone()
                b[side, ax] += step if side else -step
                gains.append((rows_.coverage(cams, b, 0.0).sum(), side, ax))
        if max(g[0] for g in gains) <= cov:  # no single face helps: grow them all
            bbox = torch.stack([bbox[0] - step, bbox[1] + step])
        else:
            for g, side, ax in gains:
                if g > cov:
                    bbox[side, ax] += step if side else -step
        cov = rows_.coverage(cams, bbox, 0.0).sum()
    return bbox


def estimate_bbox(
    cameras: Cameras,
    masks: Tensor,
    resolution: int = 48,
    dilate_px: int = 2,
    margin: float = 0.02,
) -> Tensor:
    """[2, 3] box around the visual hull of the masks (see the module docstring).

    Args:
        masks: [N, H, W] (foreground > 0.5); views with an empty mask are ignored.
        resolution: grid points per axis of the coarse pass (the fine pass uses 4/3 of it).
        dilate_px: mask dilation before carving: slack for calibration error and mask edges.
        margin: padding added to every side, as a fraction of the box's longest side.

    Raises:
        ValueError: every mask is empty, masks and cameras disagree (empty hull), or the hull is
            unbounded (for example masks that fill whole images).
    """
    N, H, W = masks.shape
    assert len(cameras) == N and (cameras.width, cameras.height) == (W, H)
    fg = (masks > 0.5).cpu().numpy()
    idx = np.nonzero(fg.reshape(N, -1).any(1))[0].tolist()
    if not idx:
        raise ValueError("every mask is empty")
    cams, fg = cameras[idx], fg[idx]
    K, R, t = _np_cameras(cams)
    k = 2 * dilate_px + 1
    fg_dil = F.max_pool2d(torch.from_numpy(fg)[:, None].float(), k, stride=1, padding=dilate_px)[:, 0]
    fg_dil = (fg_dil > 0.5).numpy()

    centre = _ray_centre(fg, K, R, t)
    half = _half_size(fg, K, R, t, centre)
    occ, axes, lo, hi = _coarse_pass(cams, fg_dil, centre - half, centre + half, resolution)
    lo, hi = _fine_pass(cams, fg_dil, occ, axes, lo, hi, resolution)
    pad = margin * (hi - lo).max()
    bbox = _cover_masks(cams, fg, torch.from_numpy(np.stack([lo - pad, hi + pad])))
    return bbox.to(device=cameras.device, dtype=cameras.dtype)
