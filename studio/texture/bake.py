"""Texture initialization: visibility-aware projection of the training photos onto the atlas.

For every texel whose centre lies in a chart, its surface point and normal come from
rasterizing the mesh in UV space (:func:`texel_surface`: the rasterizer with clip positions
``(2u - 1, 2v - 1, 0, 1)``, so texel (i, j) is "pixel" (i, j)). Each point is projected into
every training view; it counts as seen where the view's z-buffer (the mesh rasterized from
that camera) holds the same depth within ``depth_tol_px`` pixel footprints and the mask covers
it. Seen colours are averaged with the weight ``(cos(theta) f^2 / z^2) ** sharpness``: the
number of photo pixels a unit of surface covers in that view (viewing angle and footprint in
one number), so the closest, most frontal views dominate; ``sharpness`` > 1 favours the best
view further (less blur where views disagree by misregistration). Texels no view sees, and the
gutter between charts, are then filled by push-pull (Gortler et al. 1996, "The Lumigraph",
pull-push): weighted averages down a 2x2 pyramid, holes filled from the coarser level on the
way up, so bilinear and mip lookups at chart borders read plausible colours.

With per-view sun directions, the photos show ``albedo * (ambient + diffuse max(0, n . l))``;
each observation is divided by that factor (the renderer's smooth normals, the initial
scalars) and weighted by its square, so the bake estimates albedo.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import Tensor

from studio.cameras import Cameras
from studio.render import interpolate_packed, rasterize
from studio.texture.atlas import Atlas

__all__ = ["TexelSurface", "bake_texture", "push_pull", "texel_surface"]


@dataclasses.dataclass
class TexelSurface:
    """The surface point under each covered texel centre.

    Attributes:
        texel: [T] int64 flat index (row-major, row 0 on top) into the S x S texture.
        face: [T] int64 face of the atlas (same as of the input mesh).
        points: [T, 3] world positions.
        face_normals: [T, 3] unit normals of the texels' triangles.
        normals: [T, 3] interpolated (smooth) unit vertex normals, as the renderer shades.
        size: S.
    """

    texel: Tensor
    face: Tensor
    points: Tensor
    face_normals: Tensor
    normals: Tensor
    size: int


def texel_surface(vertices: Tensor, normals: Tensor, atlas: Atlas) -> TexelSurface:
    """Rasterize the mesh in UV space.

    Args:
        vertices: [V', 3] world positions of the atlas vertices (``atlas.vertices(V)``).
        normals: [V', 3] unit vertex normals of the atlas vertices.
        atlas: the mesh's atlas.
    """
    S = atlas.size
    uv = atlas.uv.to(vertices.dtype)
    clip = torch.cat([2 * uv - 1, torch.zeros_like(uv[:, :1]), torch.ones_like(uv[:, :1])], -1)
    with torch.no_grad():
        frags = rasterize(clip[None], atlas.faces, (S, S))
        pts = interpolate_packed(vertices, frags, atlas.faces)
        nrm = F.normalize(interpolate_packed(normals, frags, atlas.faces), dim=-1)
        P = vertices.index_select(0, atlas.faces.reshape(-1)).reshape(-1, 3, 3)
        fn = F.normalize(torch.linalg.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), dim=-1)
    return TexelSurface(frags.pix, frags.pix_face, pts, fn.index_select(0, frags.pix_face), nrm, S)


def _sample_image(img: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup of [H, W, C] at OpenCV pixel coordinates [T, 2] -> [T, C] (0 outside)."""
    H, W, _ = img.shape
    g = torch.stack([(2 * uv[:, 0] + 1) / W - 1, (2 * uv[:, 1] + 1) / H - 1], -1).to(img.dtype)
    out = F.grid_sample(img.permute(2, 0, 1)[None], g[None, None], mode="bilinear", align_corners=False)
    return out[0, :, 0].T


@torch.no_grad()
def bake_texture(
    vertices: Tensor,
    faces: Tensor,
    surface: TexelSurface,
    images: Tensor,
    masks: Tensor,
    cameras: Cameras,
    light_dirs: Tensor | None = None,
    shading: tuple[float, float] = (0.3, 0.7),
    sharpness: float = 2.0,
    depth_tol_px: float = 3.0,
) -> tuple[Tensor, Tensor]:
    """Project the training photos into the texture (see the module doc).

    Args:
        vertices: [V, 3] world positions of the mesh rasterized for visibility; faces: [F, 3].
        surface: the texels' surface points (:func:`texel_surface`).
        images: [N, H, W, 3] photos in [0, 1]; masks: [N, H, W] in [0, 1].
        cameras: the N views.
        light_dirs: [N, 3] unit vectors towards each view's sun (world), or None (unlit).
        shading: (ambient, diffuse) assumed for the division by the lighting.
        sharpness: exponent of the per-view weight.
        depth_tol_px: z-buffer tolerance, in pixel footprints (``z / f``) at the point.

    Returns:
        texture [S, S, 3] (every texel filled, by push-pull where no view sees it) and
        weight [S, S] (the summed view weights; 0: filled).
    """
    N, H, W, _ = images.shape
    assert masks.shape == (N, H, W) and len(cameras) == N, (masks.shape, len(cameras))
    assert light_dirs is None or light_dirs.shape == (N, 3), light_dirs.shape
    S, dt, dev = surface.size, surface.points.dtype, surface.points.device
    T = surface.texel.shape[0]
    acc = torch.zeros(T, 3, dtype=dt, device=dev)
    wsum = torch.zeros(T, dtype=dt, device=dev)
    cams = cameras.to(device=dev, dtype=dt)
    bbox = torch.stack([vertices.amin(0), vertices.amax(0)]).to(dt)
    near, far = cams.near_far(bbox)
    for i in range(N):
        cam = cams[i]
        frags = rasterize(cam.project_clip(vertices.to(dt), near[i], far[i]), faces, (H, W))
        zbuf = frags.depth[0]  # [H, W], 0 on background
        uv, z = cam.project(surface.points)
        uv, z = uv[0], z[0]
        col, row = torch.round(uv[:, 0]).long(), torch.round(uv[:, 1]).long()
        inside = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        zb = zbuf.reshape(-1).index_select(0, (row.clamp(0, H - 1) * W + col.clamp(0, W - 1)))
        f = 0.5 * (cam.K[0, 0, 0] + cam.K[0, 1, 1])
        seen = inside & (zb > 0) & ((z - zb).abs() <= depth_tol_px * z / f)
        to_cam = F.normalize(cam.centers[0] - surface.points, dim=-1)
        cos = (to_cam * surface.face_normals).sum(-1).clamp(min=0)
        m = _sample_image(masks[i].to(dev, dt)[..., None], uv)[:, 0]
        w = (cos * (f / z.clamp(min=1e-12)) ** 2) ** sharpness * seen * (m >= 0.5) * m
        c = _sample_image(images[i].to(dev, dt), uv)
        if light_dirs is not None:
            ndl = (surface.normals * light_dirs[i].to(dev, dt)).sum(-1).clamp(min=0)
            s = shading[0] + shading[1] * ndl
            c = c / s.clamp(min=1e-3)[:, None]
            w = w * s * s
        acc += w[:, None] * c
        wsum += w
    tex = torch.zeros(S * S, 3, dtype=dt, device=dev)
    wt = torch.zeros(S * S, dtype=dt, device=dev)
    tex[surface.texel] = acc / wsum.clamp(min=1e-30)[:, None]
    wt[surface.texel] = wsum
    tex, wt = tex.reshape(S, S, 3), wt.reshape(S, S)
    return push_pull(tex, wt > 0), wt


def push_pull(values: Tensor, known: Tensor) -> Tensor:
    """Fill the unknown texels of an image from its known ones, coarse to fine.

    Args:
        values: [H, W, C]; known: [H, W] bool (or weights >= 0).

    Returns:
        [H, W, C]: known texels unchanged, the others from the nearest known ones at the
        coarsest pyramid level that has any (bilinearly upsampled, so fills are smooth).
    """
    assert values.dim() == 3 and known.shape == values.shape[:2], (values.shape, known.shape)
    w = known.to(values.dtype)[None, None]
    x = values.permute(2, 0, 1)[None] * w
    pyr = [(x, w)]
    while min(pyr[-1][0].shape[-2:]) > 1:
        x, w = pyr[-1]
        pyr.append((F.avg_pool2d(x, 2, ceil_mode=True), F.avg_pool2d(w, 2, ceil_mode=True)))
    x, w = pyr[-1]
    fill = x / w.clamp(min=1e-30)
    for x, w in reversed(pyr[:-1]):
        up = F.interpolate(fill, size=x.shape[-2:], mode="bilinear", align_corners=False)
        have = w > 0
        fill = torch.where(have, x / w.clamp(min=1e-30), up)
    return fill[0].permute(1, 2, 0)
