"""What a finished or running reconstruction renders from, without the training loop: the
world <-> normalized coordinate map, a frozen mesh + shader snapshot, the lighting constant
and the names of the recorded loss terms. Evaluation, run folders and the studio import this.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.normalization import HEADLIGHT, Normalization
from studio.geometry import vertex_normals
from studio.render import antialias, face_neighbors, interpolate_packed, rasterize
from studio.nds.shader import NeuralShader, shade


LOSS_TERMS = ("total", "mask", "shading", "laplacian", "normal", "edge")
"""Objective terms recorded per iteration in ``ReconstructionSession.history``."""


@dataclass
class RenderSnapshot:
    """Mesh (normalized space) + shader, frozen for rendering novel views from any thread."""

    vertices: Tensor
    faces: Tensor
    shader: NeuralShader
    norm: Normalization
    precision: str = "auto"
    """"auto" (``studio.precision.resolve_precision``), "bf16" or "fp32"."""
    light_camera: Tensor | None = None
    """[3] light direction in camera axes for views without one of their own (shaders with
    ``light_input``; see ``ReconstructionSession.light_camera``)."""
    neighbors: Tensor | None = None
    """[F, 3] face adjacency (``face_neighbors``) for antialiasing; built on first use."""

    @torch.no_grad()
    def render(
        self, camera: Cameras, mode: str = "shaded", background: float = 0.0, light_dir: Tensor | None = None,
        antialiased: bool = True,
    ) -> dict[str, np.ndarray]:
        """Render one world-unit camera.

        Args:
            camera: 1 camera (world units); its width/height set the resolution.
            mode: "shaded" (neural shader), "normals" (world normals as colours), "mask", or
                "depth" (camera z, world units, 0 on background).
            light_dir: [3] unit direction towards the light, world axes, for a shader with
                ``light_input`` (a held-out view's own light); default: ``light_camera`` turned
                with this camera (the light keeps its place relative to the viewer).
            antialiased: blend the image across silhouette and occlusion edges by the edge's
                position inside the pixel (:func:`studio.render.antialias`, the same filter
                the mask loss uses). A photo's edge pixels mix object and background, and
                without the blend the band along the silhouette holds much of the error.

        Returns:
            {"image": [H, W, 3] float32 in [0, 1], "mask": [H, W] bool (pixel centres
            covered; not antialiased), "depth": [H, W] float32 world-unit camera depth (0 on
            background)}.
        """
        cam = self.norm.cameras(camera.to(self.vertices.device, torch.float32))
        V, F = self.vertices, self.faces
        near, far = cam.near_far(torch.stack([V.min(0).values, V.max(0).values]), margin=0.05)
        pos = cam.project_clip(V, near, far)
        frags = rasterize(pos, F, (cam.height, cam.width), cull_backfaces=False)
        H, W = cam.height, cam.width
        mask = frags.mask[0]
        depth = (frags.depth[0] * self.norm.scale).float()
        img = torch.full((H * W, 3), float(background), device=V.device)
        if len(frags.pix):
            vn = vertex_normals(V, F)
            if mode == "shaded":
                g = interpolate_packed(torch.cat([V, vn], -1), frags, F)
                vd = torch.nn.functional.normalize(cam.centers[0] - g[:, :3], dim=-1)
                ld = None
                if self.shader.config.light_input:
                    if light_dir is None:
                        lc = self.light_camera if self.light_camera is not None else torch.tensor(HEADLIGHT)
                        light_dir = cam.R[0].T @ lc.to(cam.R)
                    ld = torch.nn.functional.normalize(torch.as_tensor(light_dir).to(vd).reshape(1, 3), dim=-1).expand_as(vd)
                img[frags.pix] = shade(self.shader, g[:, :3], g[:, 3:], vd, self.precision, light_dir=ld).clamp(0, 1)
            elif mode == "normals":
                n = torch.nn.functional.normalize(interpolate_packed(vn, frags, F), dim=-1)
                img[frags.pix] = n * 0.5 + 0.5
            elif mode == "mask":
                img[frags.pix] = 1.0
            elif mode == "depth":
                d = frags.pix_depth
                dn = (d - d.min()) / (d.max() - d.min()).clamp(min=1e-8)
                img[frags.pix] = (1 - dn)[:, None].expand(-1, 3)
            else:
                raise ValueError(f"unknown render mode {mode!r}; use shaded, normals, mask or depth")
        img = img.reshape(1, H, W, 3)
        if antialiased and len(frags.pix):
            if self.neighbors is None:
                self.neighbors = face_neighbors(F)
            img = antialias(img, frags, pos, F, self.neighbors).clamp(0, 1)
        return {
            "image": img[0].cpu().numpy(),
            "mask": mask.cpu().numpy(),
            "depth": depth.cpu().numpy(),
        }
