"""A triangle mesh from the trained field: marching cubes of its density (``mesh.ply``).

1. **Volume.** The density on a lattice of ``voxel_pixels`` pixel footprints (at most
   ``max_lattice`` points a side) over the occupancy grid's box, evaluated where the grid is
   occupied (0 elsewhere: empty or outside the visual hull). Half a pixel puts two lattice
   points across the satellite's ~1.2 px solar arrays, so that their slab survives as a closed
   sheet.
2. **Level, against the training masks.** The level set ``{sigma > tau}`` covers a pixel exactly
   when the density along the pixel's ray rises above ``tau`` somewhere, so its silhouette in a
   view is ``{max along the ray > tau}``. The per-ray maxima of the lattice's trilinear
   interpolation (what marching cubes meshes) are taken once for the pixels of
   ``threshold_views`` training views, and ``tau`` is the candidate (64, log-spaced) whose
   silhouettes have the highest IoU with the masks: the mesh's silhouettes are fitted to the
   data directly, with no marching cubes per candidate. (The opacity-1/2 surface would be the
   other choice; its density level varies with how sharply the field ends, thin parts ending
   more softly than the body, and the IoU criterion needs no such assumption.)
3. **Marching cubes** (scikit-image) at ``tau``, outward winding, after filling the cavities:
   regions below ``tau`` enclosed by the level set, which no ray reaches (the inside of the
   body keeps whatever density training left there).
4. **Decimation** to at most ``max_faces`` faces (quadric edge collapse,
   :func:`studio.geometry.decimate`): the half-pixel lattice gives millions of faces, most on
   smooth surfaces.
5. **Components the masks never see are dropped**: the mesh is rasterized into every training
   view, and a connected component survives where it is the front surface of at least
   ``min_component_pixels`` mask pixels. Bubbles inside the body and specks hidden behind it
   or outside every mask go.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.nerf.config import NerfMeshConfig
from studio.nerf.field import RadianceField
from studio.nerf.occupancy import OccupancyGrid
from studio.nerf.render import _null_profiler, march, pixel_rays

__all__ = ["choose_level", "density_volume", "extract_mesh", "lattice_voxel", "ray_maxima"]


def lattice_voxel(cfg: NerfMeshConfig, grid: OccupancyGrid, pixel_footprint: float) -> float:
    """The lattice spacing: ``voxel_pixels`` pixel footprints, or coarser where that would put
    more than ``max_lattice`` points along the box's longest side."""
    return max(cfg.voxel_pixels * pixel_footprint, float((grid.hi - grid.lo).max()) / max(1, cfg.max_lattice - 1))


@torch.no_grad()
def density_volume(field: RadianceField, grid: OccupancyGrid, voxel: float) -> tuple[Tensor, Tensor]:
    """[X, Y, Z] density at ``lo + voxel * (i, j, k)`` over the grid's box (0 where the grid is
    empty), and ``lo`` [3]."""
    lo, hi = grid.lo, grid.hi
    n = [int(math.ceil(float(e) / voxel)) + 1 for e in (hi - lo)]
    ax = [lo[i] + voxel * torch.arange(n[i], device=grid.device, dtype=torch.float32) for i in range(3)]
    vol = torch.zeros(n, device=grid.device)
    yz = torch.stack(torch.meshgrid(ax[1], ax[2], indexing="ij"), -1).reshape(-1, 3 - 1)
    for i in range(n[0]):  # one x slab at a time: a few hundred thousand points
        p = torch.cat([ax[0][i].expand(len(yz), 1), yz], -1)
        occ = grid.lookup(p)
        if bool(occ.any()):
            sl = vol[i].reshape(-1)
            sl[occ] = field.density(p[occ])[0]
    return vol, lo


def _trilinear(vol: Tensor, lo: Tensor, voxel: float, x: Tensor) -> Tensor:
    """[P] trilinear interpolation of the lattice ``vol`` at points x [P, 3] (0 outside)."""
    size = torch.tensor(vol.shape, dtype=x.dtype, device=x.device)
    g = ((x - lo.to(x)) / voxel) / (size - 1) * 2 - 1  # [-1, 1] over the lattice (align_corners=True)
    g = g.flip(-1).reshape(1, -1, 1, 1, 3)  # grid_sample's last coordinate indexes the first axis
    return torch.nn.functional.grid_sample(vol[None, None], g, align_corners=True, padding_mode="zeros")[0, 0, :, 0, 0]


@torch.no_grad()
def ray_maxima(vol: Tensor, lo: Tensor, voxel: float, grid: OccupancyGrid, cameras: Cameras, views: list[int],
               chunk: int = 1 << 14) -> Tensor:
    """[len(views), H * W] the maximum of the interpolated density along each pixel's ray."""
    H, W = cameras.height, cameras.width
    dev = vol.device
    v, u = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).float()
    out = torch.zeros(len(views), H * W, device=dev)
    for a, i in enumerate(views):
        for s in range(0, H * W, chunk):
            n = min(chunk, H * W - s)
            o, d, _ = pixel_rays(cameras, torch.full((n,), i, dtype=torch.long, device=dev), uv[s : s + n])
            smp = march(o, d, grid, voxel)  # half a voxel: 2.2x the time, the same IoU (Hubble: 0.97246 / 0.97245)
            if len(smp.t):
                val = _trilinear(vol, lo, voxel, smp.x)
                m = torch.zeros(n, device=dev).scatter_reduce(0, smp.ray, val, "amax", include_self=True)
                out[a, s : s + n] = m
    return out


def choose_level(maxima: Tensor, masks: Tensor, candidates: int = 64) -> tuple[float, float]:
    """The level whose silhouettes ``maxima > level`` best match ``masks`` [V, H * W] (pooled
    IoU over the views): (level, its IoU)."""
    fg = masks > 0.5
    inside = maxima[fg]
    inside = inside[inside > 0]
    if inside.numel() == 0:
        return float("nan"), 0.0
    lo = max(float(torch.quantile(inside, 0.01)), 1e-6)
    hi = max(float(maxima.max()), lo * 1.001)
    levels = torch.logspace(math.log10(lo), math.log10(hi), candidates)
    best = (levels[0].item(), -1.0)
    for tau in levels.tolist():
        sil = maxima > tau
        inter = float((sil & fg).sum())
        union = float((sil | fg).sum())
        iou = inter / max(union, 1.0)
        if iou > best[1]:
            best = (tau, iou)
    return best


def _cavities(vol: np.ndarray, tau: float) -> np.ndarray:
    """[X, Y, Z] bool: voxels below ``tau`` enclosed by the level set (not connected to the
    lattice's border). No ray reaches them, so their density is whatever training left there;
    meshing them would put surfaces inside the object. They are filled."""
    from scipy import ndimage

    labels, _ = ndimage.label(vol <= tau)
    outside = labels[0, 0, 0]  # the padding: below tau and connected all around
    return (labels != outside) & (labels > 0)


def _components(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """[F] connected-component label of each face (faces sharing a vertex are connected)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    A = coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = connected_components(A, directed=False)
    return labels[F[:, 0]]


@torch.no_grad()
def seen_pixels(V: Tensor, F: Tensor, labels: Tensor, n_labels: int, cameras: Cameras, masks: Tensor, batch: int = 4) -> Tensor:
    """[n_labels] mask pixels of all views whose front surface belongs to each component."""
    from studio.render import rasterize

    counts = torch.zeros(n_labels, dtype=torch.long)
    box = torch.stack([V.min(0).values, V.max(0).values])
    for s in range(0, len(cameras), batch):
        cams = cameras[list(range(s, min(s + batch, len(cameras))))]
        near, far = cams.near_far(box, margin=0.05)
        frags = rasterize(cams.project_clip(V, near, far), F, (cams.height, cams.width), cull_backfaces=False)
        hit = frags.tri_id.reshape(-1)
        seen = (hit >= 0) & (masks[s : s + len(cams)].reshape(-1) > 0.5)
        counts += torch.bincount(labels[hit[seen]].cpu(), minlength=n_labels)
    return counts


def extract_mesh(field: RadianceField, grid: OccupancyGrid, cameras: Cameras, masks: Tensor, cfg: NerfMeshConfig,
                 pixel_footprint: float, step: float, seed: int = 0,
                 profiler: Callable | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The field's surface as a mesh (module docstring).

    Args:
        field, grid: the trained field and its occupancy grid (normalized space).
        cameras, masks: the training views (normalized cameras, [N, H, W] masks).
        cfg: the mesh settings.
        pixel_footprint: normalized size of a pixel at the box centre.
        step: the field's sample spacing (unused by the lattice; kept for callers' symmetry).
        seed: unused (the extraction is deterministic).
        profiler: ``profiler(name)`` context manager timing each stage (``studio.profiling.Profiler``).

    Returns:
        V [V, 3] float32 (normalized space), F [F, 3] int32, and
        {"threshold", "train_iou", "voxel", "components", "components_dropped", "faces_marching_cubes"}.
    """
    from skimage.measure import marching_cubes

    del step, seed
    prof = profiler if profiler is not None else _null_profiler
    voxel = lattice_voxel(cfg, grid, pixel_footprint)
    with prof("density lattice"):
        vol, lo = density_volume(field, grid, voxel)
    info = {"voxel": voxel, "components": 0, "components_dropped": 0, "train_iou": float("nan"), "faces_marching_cubes": 0}
    n = len(cameras)
    views = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, max(1, cfg.threshold_views)))})
    if cfg.threshold > 0:
        tau = float(cfg.threshold)
    else:
        with prof("level (ray maxima)"):
            maxima = ray_maxima(vol, lo, voxel, grid, cameras, views)
            tau, iou = choose_level(maxima, masks[views].reshape(len(views), -1))
        info["train_iou"] = iou
    info["threshold"] = tau
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), info)
    v = vol.cpu().numpy()
    if not np.isfinite(tau) or not (v > tau).any() or not (v < tau).any():
        return empty
    with prof("cavities and marching cubes"):
        padded = np.pad(v, 1)  # zeros all around: surfaces close at the box
        padded[_cavities(padded, tau)] = 2 * tau
        verts, faces, _, _ = marching_cubes(padded, level=tau, spacing=(voxel,) * 3)
    V = torch.as_tensor(verts - voxel, dtype=torch.float32) + lo.cpu()
    F = torch.as_tensor(faces.astype(np.int64))
    if len(F) == 0:
        return empty
    from studio.geometry import decimate, drop_unused_vertices, signed_volume

    if float(signed_volume(V.double(), F)) < 0:  # outward winding, as the visual hull's
        F = F[:, [0, 2, 1]]
    info["faces_marching_cubes"] = len(F)
    # Decimated before the components are rasterized into every training view: the edge
    # collapse keeps components apart, and rasterizing the smaller mesh is most of the saving
    # (Hubble, 1.8M faces, 50 views: 103 s for the full mesh).
    with prof("decimation"):
        V, F = decimate(V, F, cfg.max_faces)
    with prof("visible components"):
        labels = torch.as_tensor(_components(F.numpy(), len(V)))
        n_lab = int(labels.max()) + 1
        counts = seen_pixels(V.to(grid.device), F.to(grid.device), labels.to(grid.device), n_lab, cameras, masks)
    keep_lab = counts >= cfg.min_component_pixels
    info["components"], info["components_dropped"] = n_lab, int((~keep_lab).sum())
    V, F = drop_unused_vertices(V.numpy(), F[keep_lab[labels]].numpy())
    return V.astype(np.float32), F.astype(np.int32), info
