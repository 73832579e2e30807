"""UV atlas of a final mesh, and the texture size its views call for.

Why ``xatlas`` (Young's C++ port of thekla_atlas, via the ``xatlas`` Python bindings) and not
pymeshlab: xatlas segments the surface into charts of bounded normal deviation, flattens each
with least-squares conformal maps (with a fallback when a chart folds over itself), and packs
them into one square atlas at a requested resolution with a gutter of ``padding`` texels
("bilinear" packing: no two charts share a texel a bilinear lookup touches). It is
deterministic (the same input gives the same atlas) and needs no seed or clean-up. pymeshlab
2025.7 offers a trivial per-triangle parametrization (every triangle its own chart: seams
everywhere, so every bilinear or mip lookup bleeds into a foreign triangle), a flat-plane
projection (charts overlap on any closed surface) and a per-raster one that needs registered
photos; its Voronoi atlas is not in this build. Cost, measured: xatlas charts and packs
DTU 65's 56k-face mesh in ~37 s on a busy 2-core AVX2 EPYC, linear in the faces; it runs once,
after the last remesh.

The atlas splits vertices along seams: ``vmap`` says which input vertex each atlas vertex
copies; the faces keep their order and winding. UVs follow ``studio.texture.sample``'s
convention (``v`` down the rows of the texture image).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras

__all__ = ["Atlas", "face_uv_gradients", "texture_size", "uv_atlas"]


@dataclasses.dataclass
class Atlas:
    """A mesh's UV atlas (see the module doc).

    Attributes:
        vmap: [V'] int64 index of the input vertex each atlas vertex copies.
        faces: [F, 3] int64 faces over the atlas vertices (input order and winding).
        uv: [V', 2] texture coordinates in [0, 1], ``v`` down.
        size: side S of the square texture the charts were packed for.
        padding: gutter between charts in texels of level 0 (after fitting the packing into S).
        charts: number of charts.
        utilization: fraction of the S x S texels inside a chart.
    """

    vmap: Tensor
    faces: Tensor
    uv: Tensor
    size: int
    padding: int
    charts: int
    utilization: float

    def vertices(self, vertices: Tensor) -> Tensor:
        """[V, 3] input vertices (or any per-vertex attribute [V, C]) -> [V', C] per atlas vertex."""
        return vertices.index_select(0, self.vmap.to(vertices.device))


def uv_atlas(vertices: Tensor, faces: Tensor, size: int, padding: int = 4) -> Atlas:
    """Chart and pack a mesh into a ``size`` x ``size`` texture with xatlas.

    Args:
        vertices: [V, 3] positions (any units; only the shape of the surface matters).
        faces: [F, 3] int vertex indices.
        size: texture side in texels (a power of two, for the mip pyramid).
        padding: texels kept free around every chart at level 0.

    Returns:
        An :class:`Atlas` on the device of ``vertices``; ``uv`` in its dtype.
    """
    import xatlas

    assert vertices.dim() == 2 and vertices.shape[1] == 3, vertices.shape
    assert faces.dim() == 2 and faces.shape[1] == 3, faces.shape
    assert size >= 16 and size & (size - 1) == 0, f"size must be a power of two >= 16, got {size}"
    V = vertices.detach().cpu().numpy().astype(np.float32)
    Fc = faces.detach().cpu().numpy().astype(np.uint32)
    atlas = xatlas.Atlas()
    atlas.add_mesh(V, Fc)
    pack = xatlas.PackOptions()
    pack.resolution = size
    pack.padding = int(padding) + 1  # one spare texel: the packing is scaled into `size` below
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    if atlas.atlas_count != 1:
        raise RuntimeError(f"xatlas packed the mesh into {atlas.atlas_count} atlases, expected 1")
    vmap, idx, uv = atlas[0]
    w, h = int(atlas.width), int(atlas.height)
    # xatlas treats the resolution as a target: the packed rectangle may come out a little
    # larger or smaller than size x size. Scale it uniformly into the square (texel units).
    scale = min(1.0, size / max(w, h))
    uv = uv.astype(np.float64) * np.array([w, h]) * (scale / size)
    dev = vertices.device
    return Atlas(
        vmap=torch.as_tensor(vmap.astype(np.int64), device=dev),
        faces=torch.as_tensor(idx.astype(np.int64), device=dev),
        uv=torch.as_tensor(uv, dtype=vertices.dtype, device=dev),
        size=int(size),
        padding=int(math.floor((padding + 1) * scale)),
        charts=int(atlas.chart_count),
        utilization=float(atlas.utilization) * (w * h * scale * scale) / (size * size),
    )


def face_uv_gradients(vertices: Tensor, faces: Tensor, uv: Tensor) -> Tensor:
    """[F, 2, 3] ``G = d(u, v) / dX`` of each triangle's affine UV map (in its plane).

    With edges ``E = [P1 - P0, P2 - P0]`` [3, 2] and ``D = [T1 - T0, T2 - T0]`` [2, 2],
    ``G = D (E^T E)^-1 E^T``; zero for degenerate triangles.

    Args:
        vertices: [V, 3] positions, faces: [F, 3], uv: [V, 2] per vertex of ``faces``.
    """
    P = vertices.index_select(0, faces.reshape(-1)).reshape(-1, 3, 3)
    T = uv.to(vertices.dtype).index_select(0, faces.reshape(-1)).reshape(-1, 3, 2)
    E = torch.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], -1)  # [F, 3, 2]
    D = torch.stack([T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]], -1)  # [F, 2, 2]
    EtE = E.transpose(1, 2) @ E
    det = EtE[:, 0, 0] * EtE[:, 1, 1] - EtE[:, 0, 1] * EtE[:, 1, 0]
    ok = det.abs() > 1e-30 * EtE.abs().amax((1, 2)).square().clamp(min=1e-300)
    inv = torch.stack([EtE[:, 1, 1], -EtE[:, 0, 1], -EtE[:, 1, 0], EtE[:, 0, 0]], -1).reshape(-1, 2, 2)
    inv = inv / torch.where(ok, det, torch.ones_like(det))[:, None, None]
    G = D @ inv @ E.transpose(1, 2)
    return torch.where(ok[:, None, None], G, torch.zeros_like(G))


def texture_size(
    vertices: Tensor,
    faces: Tensor,
    cameras: Cameras,
    texels_per_pixel: float = 1.0,
    utilization: float = 0.7,
    min_size: int = 256,
    max_size: int = 4096,
) -> int:
    """Texture side so that a texel is about one image pixel at the views' typical distance.

    Each view sees the surface at ``f / z`` pixels per world unit (``f`` its focal length,
    ``z`` the median depth of the mesh's vertices in it); the median over views, times
    ``texels_per_pixel``, is the texel density wanted. The surface's area at that density,
    over the fraction of the atlas that charts fill (``utilization``, xatlas: ~0.7 with a
    4-texel gutter), is the texel count; its square root rounded to the nearest power of two
    (in log2: within a factor 1.41 of the density wanted), clamped to [min_size, max_size], is
    the side.

    Args:
        vertices: [V, 3] world positions; faces: [F, 3].
        cameras: the training views.

    Returns:
        The side S (a power of two).
    """
    V = vertices.detach().to(cameras.dtype)
    z = cameras.world_to_camera(V)[..., 2]  # [N, V]
    z = torch.where(z > 0, z, torch.full_like(z, float("nan"))).nanmedian(1).values  # [N]
    f = 0.5 * (cameras.K[:, 0, 0] + cameras.K[:, 1, 1])
    density = float((f / z).nanmedian()) * texels_per_pixel  # texels per world unit
    P = V.index_select(0, faces.reshape(-1).long()).reshape(-1, 3, 3)
    area = float(0.5 * torch.linalg.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]).norm(dim=-1).sum())
    side = math.sqrt(max(area, 1e-30) * density * density / utilization)
    s = 2 ** round(math.log2(max(side, 1.0)))
    return int(min(max(s, min_size), max_size))
