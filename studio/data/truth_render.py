"""The truth renderer of ``studio synth``: rasterized, supersampled Blinn-Phong shading of a
:class:`~studio.data.scene_parts.RenderMesh` under a directional light (the shading model is in
:mod:`studio.data.synth`)."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.data.scene_parts import RenderMesh
from studio.data.textures import sample_texture
from studio.render import interpolate_packed, rasterize


@dataclasses.dataclass(frozen=True)
class Shading:
    """Light and material settings of ``render``."""

    sun: float = 1.0
    specular: float = 0.25
    ambient: float = 0.03


def render(
    mesh: RenderMesh,
    cameras: Cameras,
    light_dirs: Tensor,  # [N, 3] unit vectors towards the sun, world (mesh) frame
    shading: Shading = Shading(),
    supersample: int = 3,
    batch: int = 4,
) -> tuple[Tensor, Tensor]:
    """Render truth images.

    Returns:
        rgb: [N, H, W, 3] in [0, 1], antialiased over a black background.
        coverage: [N, H, W] fraction of each pixel's ``supersample^2`` samples that hit the mesh.
    """
    N = len(cameras)
    assert light_dirs.shape == (N, 3), light_dirs.shape
    W, H, s = cameras.width, cameras.height, int(supersample)
    big = cameras.scaled(W * s, H * s)
    V, Fc = mesh.vertices, mesh.faces
    near, far = big.near_far(mesh.bounds, margin=0.05)
    # geometric face normals decide which side of an open surface the camera sees
    fn = torch.cross(V[Fc[:, 1]] - V[Fc[:, 0]], V[Fc[:, 2]] - V[Fc[:, 0]], dim=-1)
    fn = torch.nn.functional.normalize(fn, dim=-1)
    attr = torch.cat([V, mesh.normals, mesh.uv, mesh.vertex_colors], -1)  # [V, 11]
    rgbs, covs = [], []
    with torch.no_grad():
        for i0 in range(0, N, batch):
            cam = big[list(range(i0, min(N, i0 + batch)))]
            B = len(cam)
            frags = rasterize(cam.project_clip(V, near[i0 : i0 + B], far[i0 : i0 + B]), Fc, (H * s, W * s))
            a = interpolate_packed(attr, frags, Fc)
            pos, nrm, uv, vcol = a[:, :3], a[:, 3:6], a[:, 6:8], a[:, 8:11]
            b = frags.pix_batch
            part = mesh.face_part[frags.pix_face]
            albedo = mesh.part_color[part] * vcol
            for k, tex in mesh.textures.items():
                sel = (part == k).nonzero()[:, 0]
                if len(sel):
                    albedo[sel] = albedo[sel] * sample_texture(tex, uv[sel])
            view = torch.nn.functional.normalize(cam.centers[b] - pos, dim=-1)
            n_geo = fn[frags.pix_face]
            n = torch.nn.functional.normalize(nrm, dim=-1)
            n = torch.where(n.norm(dim=-1, keepdim=True) > 0.5, n, n_geo)  # degenerate normals
            flip = torch.where((n_geo * view).sum(-1, keepdim=True) < 0, -1.0, 1.0)
            n = n * flip  # double-sided: the side facing the camera
            l = light_dirs[i0 : i0 + B].to(V.dtype)[b]
            ndl = (n * l).sum(-1, keepdim=True)
            diffuse = ndl.clamp(min=0)
            half = torch.nn.functional.normalize(l + view, dim=-1)
            ndh = (n * half).sum(-1, keepdim=True).clamp(min=0)
            spec = ndh ** mesh.part_shininess[part][:, None] * (ndl > 0)
            metal = mesh.part_metallic[part][:, None]
            spec_color = (1 - metal) + metal * albedo
            col = albedo * (shading.ambient + shading.sun * diffuse) + shading.sun * shading.specular * spec_color * spec
            img = frags.scatter(col.clamp(0, 1))  # [B, Hs, Ws, 3]
            cov = frags.mask.to(V.dtype)[..., None]
            both = torch.cat([img, cov], -1).permute(0, 3, 1, 2)
            small = torch.nn.functional.avg_pool2d(both, s).permute(0, 2, 3, 1)
            rgbs.append(small[..., :3])
            covs.append(small[..., 3])
    return torch.cat(rgbs), torch.cat(covs)
