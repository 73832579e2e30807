"""The occupancy grid: where along a ray samples are taken (Instant-NGP, Sec. 5.3).

A grid of cubic cells over the bounding box (normalized space) holds, per cell, whether it is
*carved* (outside the visual hull: no training mask contains its projection) and a cached
density (an exponential moving maximum, Instant-NGP's update). Samples go only to cells that
are inside the hull and whose cached density is above the threshold, grown by ``dilation``
cells; a second grid ``coarse_factor`` times coarser (a cell is set when any of its fine
cells is) lets the marcher skip long empty stretches of a ray in a few steps.

The hull is carved from the masks directly (not through :func:`studio.geometry.visual_hull`'s
mesh): each cell centre is projected into every training view and kept where the mask, grown
by the cell's projected radius plus ``hull_mask_dilation`` pixels, covers it, or where it falls
outside the image (a view cannot carve what it does not see). Growing the masks keeps thin
parts (a solar array edge-on is one pixel wide) that a centre test alone would carve away.
The hull bounds the field for good: the object lies inside every silhouette cone, so nothing
outside it is ever sampled or meshed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from studio.cameras import Cameras

__all__ = ["OccupancyGrid", "carve_hull", "footprint"]


def _dilate3d(occ: Tensor, radius: int) -> Tensor:
    """[X, Y, Z] bool grown by ``radius`` cells (cube structuring element)."""
    if radius <= 0:
        return occ
    k = 2 * radius + 1
    return torch.nn.functional.max_pool3d(occ[None, None].float(), k, stride=1, padding=radius)[0, 0] > 0


def _dilate2d(masks: Tensor, radius: int) -> Tensor:
    """[N, H, W] bool grown by ``radius`` pixels (square structuring element; separable: two 1-D
    max-pools, 8x faster than one 2-D pool on the CPU at radius 2)."""
    if radius <= 0:
        return masks
    k = 2 * radius + 1
    m = masks[:, None].float()
    m = torch.nn.functional.max_pool2d(m, (1, k), stride=1, padding=(0, radius))
    m = torch.nn.functional.max_pool2d(m, (k, 1), stride=1, padding=(radius, 0))
    return m[:, 0] > 0


def carve_hull(cameras: Cameras, masks: Tensor, centers: Tensor, cell: float, dilation_px: int = 2) -> Tensor:
    """Which points survive carving by the masks.

    Args:
        cameras: N cameras in the points' (normalized) space.
        masks: [N, H, W] masks (foreground > 0.5).
        centers: [P, 3] cell centres.
        cell: the cells' edge length (their projected radius grows the masks).
        dilation_px: extra pixels by which the masks are grown.

    Returns:
        [P] bool: inside every view's grown mask, or outside that view's image or behind it.
    """
    N, H, W = masks.shape
    assert len(cameras) == N and (cameras.height, cameras.width) == (H, W)
    fg = masks > 0.5
    keep = torch.ones(centers.shape[0], dtype=torch.bool, device=centers.device)
    alive = torch.arange(centers.shape[0], device=centers.device)
    # one common growth: the largest projected cell radius over the views (at the nearest camera distance)
    dist = (cameras.centers[:, None] - centers[None, :: max(1, centers.shape[0] // 4096)]).norm(dim=-1).min(1).values
    r_px = float((cameras.K[:, 0, 0] * cell * math.sqrt(3) / 2 / dist.clamp(min=1e-6)).max())
    grown = _dilate2d(fg, int(math.ceil(r_px)) + int(dilation_px))
    for i in range(N):
        if len(alive) == 0:
            break
        uv, z = cameras[i].project(centers[alive])
        u, v = torch.round(uv[0, :, 0]), torch.round(uv[0, :, 1])
        inside = (z[0] > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        ok = ~inside
        ok[inside] = grown[i, v[inside].long(), u[inside].long()]
        alive = alive[ok]
    keep[:] = False
    keep[alive] = True
    return keep


def footprint(cameras: Cameras, centers: Tensor, cell: float) -> Tensor:
    """[N, H, W] bool: the pixels whose rays may meet a cell with one of ``centers`` [P, 3] (the
    centres' projections grown by the largest projected cell radius plus one pixel). Training
    rays are drawn from these: every other ray meets no occupied cell and renders nothing."""
    N, H, W = len(cameras), cameras.height, cameras.width
    out = torch.zeros(N, H * W, dtype=torch.bool, device=centers.device)
    if centers.shape[0] == 0:
        return out.reshape(N, H, W)
    dist = (cameras.centers[:, None] - centers[None, :: max(1, centers.shape[0] // 4096)]).norm(dim=-1).min(1).values
    r_px = float((cameras.K[:, 0, 0] * cell * math.sqrt(3) / 2 / dist.clamp(min=1e-6)).max())
    grow = int(math.ceil(r_px)) + 1
    for i in range(N):
        uv, z = cameras[i].project(centers)
        u, v = torch.round(uv[0, :, 0]), torch.round(uv[0, :, 1])
        ok = (z[0] > 0) & (u >= -grow) & (u <= W - 1 + grow) & (v >= -grow) & (v <= H - 1 + grow)
        u, v = u[ok].clamp(0, W - 1), v[ok].clamp(0, H - 1)  # just outside: its growth reaches the border
        out[i, (v * W + u).long()] = True
    return _dilate2d(out.reshape(N, H, W), grow)


@dataclass
class OccupancyGrid:
    """Cells over the box ``lo + cell * [0, shape)`` (normalized space).

    Attributes:
        lo: [3] the grid's minimum corner.
        cell: cubic cell edge.
        shape: cells per axis (X, Y, Z).
        hull: [X, Y, Z] bool, inside the visual hull.
        density: [X, Y, Z] cached density (moving maximum; 0 outside the hull).
        occupied: [X, Y, Z] bool, where samples may go.
        coarse_factor: fine cells per coarse cell along an axis.
        coarse: [ceil(X / f), ceil(Y / f), ceil(Z / f)] bool, any fine cell occupied.
    """

    lo: Tensor
    cell: float
    shape: tuple[int, int, int]
    hull: Tensor
    density: Tensor
    occupied: Tensor
    coarse_factor: int
    coarse: Tensor

    @staticmethod
    def over_box(box: Tensor, resolution: int, coarse_factor: int = 8) -> "OccupancyGrid":
        """An all-occupied grid of cubic cells, ``resolution`` along the box's longest side."""
        box = torch.as_tensor(box, dtype=torch.float32)
        ext = box[1] - box[0]
        cell = float(ext.max()) / int(resolution)
        shape = tuple(max(1, int(math.ceil(float(e) / cell - 1e-4))) for e in ext)
        ones = torch.ones(shape, dtype=torch.bool, device=box.device)
        g = OccupancyGrid(box[0].clone(), cell, shape, ones, torch.zeros(shape, device=box.device), ones.clone(),
                          int(coarse_factor), ones)
        g.refresh_coarse()
        return g

    @property
    def device(self) -> torch.device:
        return self.hull.device

    @property
    def hi(self) -> Tensor:
        return self.lo + self.cell * torch.tensor(self.shape, dtype=self.lo.dtype, device=self.lo.device)

    def centers(self, index: Tensor | None = None) -> Tensor:
        """[P, 3] centres of the cells with flat ``index`` (all cells when None)."""
        if index is None:
            index = torch.arange(math.prod(self.shape), device=self.device)
        X, Y, Z = self.shape
        ijk = torch.stack([index // (Y * Z), (index // Z) % Y, index % Z], -1)
        return self.lo.to(self.device) + (ijk.to(self.lo.dtype) + 0.5) * self.cell

    def carve(self, cameras: Cameras, masks: Tensor, dilation_px: int = 1) -> None:
        """Restrict the grid to the visual hull of ``masks`` seen by ``cameras`` (normalized).

        Coarse to fine: cells of ``coarse_factor`` fine cells are carved first (each with its
        own, larger projected radius), then only the fine cells of the surviving coarse cells;
        a fine cell inside a coarse cell that is carved is carved too (it lies in that cell)."""
        masks = masks.to(self.device)
        f = self.coarse_factor
        X, Y, Z = self.shape
        cshape = (math.ceil(X / f), math.ceil(Y / f), math.ceil(Z / f))
        cidx = torch.arange(math.prod(cshape), device=self.device)
        cijk = torch.stack([cidx // (cshape[1] * cshape[2]), (cidx // cshape[2]) % cshape[1], cidx % cshape[2]], -1)
        ccent = self.lo + (cijk.float() + 0.5) * self.cell * f
        ckeep = carve_hull(cameras, masks, ccent, self.cell * f, dilation_px).reshape(cshape)
        up = ckeep.repeat_interleave(f, 0).repeat_interleave(f, 1).repeat_interleave(f, 2)[:X, :Y, :Z]
        cand = up.reshape(-1).nonzero()[:, 0]
        flat = torch.zeros(X * Y * Z, dtype=torch.bool, device=self.device)
        flat[cand] = carve_hull(cameras, masks, self.centers(cand), self.cell, dilation_px)
        self.hull = flat.reshape(self.shape)
        self.occupied = self.hull.clone()
        self.refresh_coarse()

    def refresh_coarse(self) -> None:
        """Rebuild the coarse grid: a coarse cell is set when any of its fine cells or of its 26
        neighbours' is occupied. The neighbours make the marcher's test of one point per ray
        interval (an interval no longer than a coarse cell) conservative: an interval that
        touches an occupied cell has its midpoint in that cell or next to it."""
        f = self.coarse_factor
        occ = self.occupied[None, None].float()
        c = torch.nn.functional.max_pool3d(occ, f, stride=f, ceil_mode=True)[0, 0] > 0
        self.coarse = _dilate3d(c, 1)

    def _cell_index(self, x: Tensor, factor: int = 1) -> Tensor:
        """[P] flat index into the (coarse when factor > 1) grid of the cells of points x [P, 3];
        points outside the grid take the nearest cell (the marcher only asks about points of
        the box, which rounding may put a hair outside it)."""
        X, Y, Z = self.shape if factor == 1 else tuple(self.coarse.shape)
        u = ((x - self.lo.to(x)) * (1.0 / (self.cell * factor))).floor_().clamp_(min=0)
        # per column with scalar bounds: 2x faster than one broadcast minimum over [P, 3]
        i, j, k = (u[:, a].clamp(max=n - 1).long() for a, n in enumerate((X, Y, Z)))
        return (i * Y + j) * Z + k

    def lookup(self, x: Tensor) -> Tensor:
        """[P] bool: x [P, 3] lies in an occupied cell."""
        return self.occupied.reshape(-1).index_select(0, self._cell_index(x))

    def lookup_coarse(self, x: Tensor) -> Tensor:
        return self.coarse.reshape(-1).index_select(0, self._cell_index(x, self.coarse_factor))

    @torch.no_grad()
    def update(self, density_fn: Callable[[Tensor], Tensor], threshold: float, decay: float, dilation: int,
               generator: torch.Generator | None = None, fraction: float = 1.0, chunk: int = 8192,
               horizon: int = 0) -> int:
        """Instant-NGP's update: every hull cell's cached density decays by ``decay``, and a random
        ``fraction`` of them takes the maximum with the density at a random point inside; cells
        are occupied where above ``min(threshold, mean over the hull)`` (the mean keeps a young
        field from emptying the grid), grown by ``dilation`` cells.

        ``horizon`` > 0: only cells whose cached density (after the decay) is below
        ``threshold / decay**horizon`` are candidates for sampling. The maximum never lowers a
        cached density, so a cell above that level stays occupied through the next ``horizon``
        updates whether it is sampled or not: sampling it could only raise a value that already
        decides nothing. A cell sinks into the band below that level at the decay's pace and is
        sampled there again (a truly dense cell is lost only if none of ``horizon`` draws in a
        row picks it: ``(1 - fraction)**horizon``). Returns the number of density evaluations."""
        cells = self.hull.reshape(-1).nonzero()[:, 0]
        if len(cells) == 0:
            return 0
        flat = self.density.reshape(-1)
        flat[cells] *= decay
        if horizon > 0:
            cells = cells.index_select(0, (flat.index_select(0, cells) < threshold / decay**horizon).nonzero()[:, 0])
        if fraction < 1:
            n = max(1, int(round(fraction * len(cells))))
            # back in raster order: neighbouring points share grid corners, so the hash-table
            # gathers hit the cache more often (the update 5 % quicker than in random order)
            cells = cells[torch.randperm(len(cells), generator=generator)[:n].to(self.device)].sort().values
        new = torch.empty(len(cells), device=self.device)
        for s in range(0, len(cells), chunk):  # cache-sized blocks (see studio.nerf.render.FIELD_CHUNK)
            c = cells[s : s + chunk]
            jitter = torch.rand(len(c), 3, generator=generator).to(self.device) - 0.5
            new[s : s + chunk] = density_fn(self.centers(c) + jitter * self.cell)
        flat[cells] = torch.maximum(flat[cells], new)
        thr = min(float(threshold), float(self.density[self.hull].mean()))
        occ = (self.density > thr) & self.hull
        self.occupied = _dilate3d(occ, dilation) & self.hull
        self.refresh_coarse()
        return len(cells)

    def state_dict(self) -> dict:
        """Copies (never the live tensors: ``update`` changes ``density`` in place, and a snapshot or a
        checkpoint built from this must not change under it)."""
        return {"lo": self.lo.cpu().clone(), "cell": self.cell, "shape": list(self.shape), "hull": self.hull.cpu().clone(),
                "density": self.density.cpu().clone(), "occupied": self.occupied.cpu().clone(),
                "coarse_factor": self.coarse_factor}

    @staticmethod
    def from_state_dict(s: dict, device: str | torch.device = "cpu") -> "OccupancyGrid":
        shape = tuple(int(v) for v in s["shape"])
        g = OccupancyGrid(s["lo"].to(device, torch.float32), float(s["cell"]), shape, s["hull"].to(device).bool(),
                          s["density"].to(device, torch.float32), s["occupied"].to(device).bool(), int(s["coarse_factor"]),
                          torch.zeros(1, dtype=torch.bool))
        g.refresh_coarse()
        return g
