"""The texture stage of a run: after the last remesh and the shader polish, the final mesh
(decimated to ``max_faces``) gets a UV atlas, a base-colour texture baked from the training photos and fitted through the
rasterizer, and a small view-dependent term; the run folder then holds it as ``mesh.glb`` and
``mesh.obj`` + ``.mtl`` + ``.png`` (``studio.texture.export``).

:class:`TextureStage` does it one unit at a time, so a trainer can interleave it: the first
:meth:`TextureStage.step` charts, bakes and rasterizes the views (seconds to a minute), each
later one is an Adam step of the fit. It reads the mesh and the views given when it was made
and changes nothing else, so it needs no lock of the session it came from.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.geometry import decimate
from studio.texture.atlas import texture_size, uv_atlas
from studio.texture.bake import bake_texture, texel_surface
from studio.texture.fit import Appearance, TexturedMesh, TextureFit, prepare_views, view_averaged_base


@dataclass(frozen=True)
class TextureConfig:
    """The texture stage (``--set texture.field=value``)."""

    enabled: bool = True
    """Texture the final mesh (mesh.glb, mesh.obj with its texture) after the polish."""
    steps: int = 300
    """Adam steps of the fit (0: the bake alone). Sized to cost a small share of a default run:
    on DTU 65's default mesh (decimated to 30k faces, idle 2-core Zen 3) 100 steps of one view
    took 11 s for 22.95 dB held out, 300 of two 24 s for 24.12, 600 of two 41 s for 24.46 (the
    shader: 25.10); raise it for a sharper texture."""
    views_per_step: int = 2
    """Training views in each step."""
    lr: float = 0.01
    """Step size, decayed exponentially to ``lr_final``."""
    lr_final: float = 0.001
    sh_degree: int = 2
    """View-dependent term: real spherical harmonics of this degree per texel (0: none)."""
    view_weight: float = 0.1
    """Weight of the view term's mean square (keeps the base colour's answer where few views see)."""
    texels_per_pixel: float = 1.0
    """Texel density: texels per image pixel at the views' typical distance."""
    max_size: int = 2048
    """Largest texture side (a power of two)."""
    max_faces: int = 30_000
    """The textured mesh is the final mesh decimated to at most this many faces (quadric edge
    collapse; 0: all): the atlas's time grows with the faces (xatlas: 62 s for 56k faces, 127 s
    for 149k on a busy 2-core CPU), while the texture, not the triangles, carries the detail a
    viewer sees."""


class TextureStage:
    """The texture of one mesh, fitted to the training views (see the module doc).

    Args:
        config: the stage's settings.
        vertices: [V, 3] world positions; faces: [F, 3].
        images: [N, H, W, 3]; masks: [N, H, W]; cameras: N views (world units).
        light_dirs: [N, 3] unit directions towards each view's sun (world axes), or None.
        seed: of the views drawn per step.
    """

    def __init__(self, config: TextureConfig, vertices: Tensor, faces: Tensor, images: Tensor, masks: Tensor,
                 cameras: Cameras, light_dirs: Tensor | None = None, seed: int = 0) -> None:
        self.config = config
        self.V, self.F = vertices.detach().float(), faces.detach().long()
        self.images, self.masks, self.cameras, self.light_dirs = images, masks, cameras, light_dirs
        self.seed = seed
        self.mesh: TexturedMesh | None = None
        self.appearance: Appearance | None = None
        self._fit: TextureFit | None = None
        self.seconds: dict[str, float] = {}
        self.info: dict = {}

    @property
    def total(self) -> int:
        """Units of work: the preparation and the fit's steps."""
        return 1 + max(0, int(self.config.steps))

    @property
    def done(self) -> int:
        return 0 if self.mesh is None else 1 + (self._fit.done if self._fit is not None else 0)

    @property
    def finished(self) -> bool:
        return self.mesh is not None and (self._fit is None or self._fit.finished)

    def _prepare(self) -> None:
        c = self.config
        t = time.perf_counter()
        if c.max_faces and self.F.shape[0] > c.max_faces:
            V, F = decimate(self.V.cpu().numpy(), self.F.cpu().numpy(), int(c.max_faces))
            self.V = torch.as_tensor(V, dtype=torch.float32, device=self.V.device)
            self.F = torch.as_tensor(F, dtype=torch.int64, device=self.F.device)
            self.seconds["decimate"] = time.perf_counter() - t
            t = time.perf_counter()
        size = texture_size(self.V, self.F, self.cameras, texels_per_pixel=c.texels_per_pixel, max_size=c.max_size)
        atlas = uv_atlas(self.V, self.F, size)
        self.seconds["atlas"] = time.perf_counter() - t
        t = time.perf_counter()
        mesh = TexturedMesh.from_atlas(self.V, self.F, atlas)
        surface = texel_surface(mesh.vertices, mesh.normals, atlas)
        app = Appearance.initial(torch.zeros(size, size, 3), sh_degree=c.sh_degree, lit=self.light_dirs is not None)
        albedo, weight = bake_texture(self.V, self.F, surface, self.images, self.masks, self.cameras, self.light_dirs,
                                      shading=app.shading or (0.3, 0.7))
        app.albedo = albedo
        self.seconds["bake"] = time.perf_counter() - t
        self.info = dict(size=size, charts=atlas.charts, utilization=round(atlas.utilization, 4),
                         seen=round(float((weight > 0).float().mean()), 4), faces=int(self.F.shape[0]))
        self.mesh, self.appearance = mesh, app
        if c.steps > 0:
            t = time.perf_counter()
            views = prepare_views(mesh, app, self.images, self.masks, self.cameras, self.light_dirs)
            self._fit = TextureFit(views, app, c.steps, c.lr, c.lr_final, c.view_weight, c.views_per_step, self.seed)
            self.seconds["prepare"] = time.perf_counter() - t

    def step(self) -> float:
        """One unit: the preparation first (returns NaN), then a fit step (returns its loss)."""
        if self.mesh is None:
            self._prepare()
            return float("nan")
        if self._fit is None or self._fit.finished:
            return float("nan")
        t = time.perf_counter()
        loss = self._fit.step()
        self.seconds["fit"] = self.seconds.get("fit", 0.0) + time.perf_counter() - t
        if self._fit.finished:
            self.appearance = self._fit.result()
            t = time.perf_counter()
            self.appearance.base = view_averaged_base(self._fit.views, self.appearance)
            self.seconds["base"] = time.perf_counter() - t
        return loss

    def result(self) -> tuple[TexturedMesh, Appearance]:
        """The textured mesh and its appearance (the bake's until the fit has finished)."""
        if self.mesh is None:
            raise RuntimeError("the texture stage has not run yet")
        return self.mesh, self.appearance  # the fit's, with its exported base colour, once it finished
