"""A textured mesh: its appearance model, its renderer, and the fit through our rasterizer.

Appearance (:class:`Appearance`): a base-colour texture plus a view-dependent term, low-order
real spherical harmonics per texel (bands 1..``sh_degree`` of the view direction, three
colour channels each; band 0 is the base colour; degree 2 by default: on DTU 65 it gained
~1.2 dB held out over degree 1, benchmarks/texture_bake.py). Chosen over MobileNeRF's feature texture
and tiny MLP because it is linear in its coefficients (the fit is a least-squares problem
Adam solves in a few hundred steps, nothing can saturate or die), costs three (degree 1) or
eight (degree 2) multiply-adds a pixel, needs no network to export, and any glTF viewer can
ignore it and still show the base colour. It lives on a texture of a quarter of the side by default
(highlights are smoother than albedo) and is penalized by its mean square where it is used,
so that views seen by few photos keep the base colour's answer.

Lighting: when the views record the sun (``Dataset.light_dirs``, world axes), the texture is
albedo and the colour is ``albedo (a + d max(0, n . l)) + view term`` with ``a = sigmoid(s)``
and ``d = 1 - a`` fitted (``a + d = 1`` removes the scale the albedo could trade with them;
the sun's brightness goes into the albedo). ``n`` are the smooth vertex normals. Without
light directions the colour is ``albedo + view term``.

The mesh is frozen while the texture fits: every training view is rasterized once
(:func:`prepare_views`) and each Adam step only looks the textures up at the stored fragments.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from studio.cameras import Cameras
from studio.geometry import vertex_normals
from studio.render import antialias, face_neighbors, rasterize
from studio.texture.atlas import Atlas, face_uv_gradients
from studio.texture.sample import (
    gather_taps,
    mip_pyramid,
    mip_table,
    mip_taps,
    texture_lod,
    uv_screen_jacobian,
)

__all__ = [
    "Appearance",
    "PreparedViews",
    "TexturedMesh",
    "fit_texture",
    "prepare_views",
    "render_textured",
    "sh_basis",
    "view_averaged_base",
]


@dataclasses.dataclass
class TexturedMesh:
    """Geometry with texture coordinates, split along the atlas's seams.

    Attributes:
        vertices: [V', 3] world positions (the dataset's units).
        faces: [F, 3] int64.
        uv: [V', 2] in [0, 1], ``v`` down (``studio.texture.sample``).
        normals: [V', 3] unit smooth normals of the unsplit mesh (no shading seams).
        neighbors: [F, 3] face adjacency of the unsplit mesh (``face_neighbors``; for antialiasing).
    """

    vertices: Tensor
    faces: Tensor
    uv: Tensor
    normals: Tensor
    neighbors: Tensor

    @staticmethod
    def from_atlas(vertices: Tensor, faces: Tensor, atlas: Atlas) -> TexturedMesh:
        """vertices [V, 3], faces [F, 3] of the mesh ``atlas`` was made from."""
        n = vertex_normals(vertices, faces.long())
        return TexturedMesh(atlas.vertices(vertices), atlas.faces, atlas.uv, atlas.vertices(n), face_neighbors(faces))

    @property
    def uv_grad(self) -> Tensor:
        """[F, 2, 3] d(u, v) / dX per face."""
        return face_uv_gradients(self.vertices, self.faces, self.uv)

    def face_normals(self) -> Tensor:
        P = self.vertices.index_select(0, self.faces.reshape(-1)).reshape(-1, 3, 3)
        return F.normalize(torch.linalg.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), dim=-1)


@dataclasses.dataclass
class Appearance:
    """What colours a :class:`TexturedMesh`.

    Attributes:
        albedo: [S, S, 3] base colour (albedo under ``lighting``), photo values in [0, 1].
        sh: [S', S', 3 * K] coefficients of SH bands 1..sh_degree (K = (sh_degree + 1)^2 - 1,
            channel ``3 k + c``: basis function k, colour c), or None.
        sh_degree: 0 (no view term), 1 or 2.
        lighting: [1] logit of the ambient share ``a`` (``d = 1 - a``), or None (unlit).
        max_anisotropy: of the mip level selection (``studio.texture.sample.texture_lod``).
        base: [S, S, 3] the base colour for viewers without the view term
            (:func:`view_averaged_base`), or None: the albedo. Not used by :func:`render_textured`.
    """

    albedo: Tensor
    sh: Tensor | None = None
    sh_degree: int = 0
    lighting: Tensor | None = None
    max_anisotropy: float = 4.0
    base: Tensor | None = None

    @staticmethod
    def initial(albedo: Tensor, sh_degree: int = 2, sh_scale: int = 4, lit: bool = False,
                ambient: float = 0.3) -> Appearance:
        """From a baked albedo [S, S, 3]: zero view term on an (S / sh_scale)^2 texture."""
        S = albedo.shape[0]
        K = (sh_degree + 1) ** 2 - 1
        sh = albedo.new_zeros(S // sh_scale, S // sh_scale, 3 * K) if sh_degree > 0 else None
        light = albedo.new_tensor([math.log(ambient / (1 - ambient))]) if lit else None
        return Appearance(albedo.clone(), sh, sh_degree, light)

    @property
    def shading(self) -> tuple[float, float] | None:
        """(ambient, diffuse), or None when unlit."""
        if self.lighting is None:
            return None
        a = float(torch.sigmoid(self.lighting.detach())[0])
        return a, 1 - a

    def detach(self) -> Appearance:
        d = lambda t: None if t is None else t.detach().clone()
        return Appearance(d(self.albedo), d(self.sh), self.sh_degree, d(self.lighting), self.max_anisotropy, d(self.base))


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """[P, 3] unit directions -> [P, K] real SH bands 1..degree (K = 3 or 8; band 0 omitted)."""
    x, y, z = dirs.unbind(-1)
    out = [0.488603 * y, 0.488603 * z, 0.488603 * x]
    if degree >= 2:
        out += [1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z,
                0.546274 * (x * x - y * y)]
    return torch.stack(out, -1)


@dataclasses.dataclass
class _Fragments:
    """One view's visible surface, packed: what a texture lookup needs."""

    pix: Tensor  # [P] flat pixel index into H * W
    uv: Tensor  # [P, 2]
    duv: Tensor  # [P, 2, 2] d(uv) / d(pixel)
    dirs: Tensor  # [P, 3] unit, surface -> camera
    normals: Tensor  # [P, 3] smooth


def _fragments(mesh: TexturedMesh, frags, b: int, cam: Cameras, fn: Tensor, G: Tensor) -> _Fragments:
    """The packed fragments of view ``b`` of a rasterization."""
    sel = (frags.pix_batch == b).nonzero()[:, 0]
    H, W = frags.resolution
    face = frags.pix_face.index_select(0, sel)
    bary = frags.pix_bary.index_select(0, sel)
    corner = mesh.faces.index_select(0, face)

    def interp(attr: Tensor) -> Tensor:
        v = attr.index_select(0, corner.reshape(-1)).reshape(-1, 3, attr.shape[-1])
        return (bary.to(v.dtype)[..., None] * v).sum(1)

    pts = interp(mesh.vertices)
    C = cam.centers[0].to(pts.dtype)
    duv = uv_screen_jacobian(pts, fn.index_select(0, face), G.index_select(0, face), C, cam.R[0], cam.K[0])
    return _Fragments(
        frags.pix.index_select(0, sel) % (H * W), interp(mesh.uv), duv, F.normalize(C - pts, dim=-1),
        F.normalize(interp(mesh.normals), dim=-1),
    )


@dataclasses.dataclass
class _Plan:
    """What shading a fixed set of fragments needs besides the textures: their lookup taps
    (``studio.texture.sample.mip_taps``), the SH basis of their view directions and their
    cosine to the sun."""

    alb_idx: Tensor  # [P, K] into mip_table(mip_pyramid(albedo))
    alb_w: Tensor  # [P, K]
    sh_idx: Tensor | None  # [P, K'] into mip_table(mip_pyramid(sh))
    sh_w: Tensor | None
    basis: Tensor | None  # [P, Kb]
    ndl: Tensor | None  # [P, 1] max(0, n . l)


def _levels(t: Tensor) -> list[tuple[int, int]]:
    return [(lv.shape[0], lv.shape[1]) for lv in mip_pyramid(t[..., :1])]


def _plan(app: Appearance, fr: _Fragments, light_dir: Tensor | None) -> _Plan:
    S = app.albedo.shape[0]
    lod = texture_lod(fr.duv, (S, S), app.max_anisotropy)
    ai, aw = mip_taps(_levels(app.albedo), fr.uv.to(app.albedo.dtype), lod)
    si = sw = basis = ndl = None
    if app.sh is not None:
        # bilinear at level 0: the SH texture is already S / 4, a view that minifies it further
        # is rare, and 4 taps of 24 channels instead of 8 halve the fit's dominant cost
        si, sw = mip_taps(_levels(app.sh)[:1], fr.uv.to(app.sh.dtype), None)
        basis = sh_basis(fr.dirs, app.sh_degree).to(app.sh.dtype)
    if app.lighting is not None and light_dir is not None:
        ndl = (fr.normals * light_dir.to(fr.normals.dtype)).sum(-1, keepdim=True).clamp(min=0)
    return _Plan(ai, aw, si, sw, basis, ndl)


def _tables(app: Appearance) -> tuple[Tensor, Tensor | None]:
    """The flat mip tables of the albedo and SH textures (differentiable)."""
    return mip_table(mip_pyramid(app.albedo)), (mip_table(mip_pyramid(app.sh)) if app.sh is not None else None)


def _shade(app: Appearance, tables: tuple[Tensor, Tensor | None], plan: _Plan) -> tuple[Tensor, Tensor | None]:
    """Colour [P, 3] (unclamped) and the view term [P, 3] (None without one) of planned fragments."""
    alb, sh = tables
    col = gather_taps(alb, plan.alb_idx, plan.alb_w)
    if plan.ndl is not None:
        a = torch.sigmoid(app.lighting)
        col = col * (a + (1 - a) * plan.ndl)
    view = None
    if sh is not None:
        coef = gather_taps(sh, plan.sh_idx, plan.sh_w)  # [P, 3K]
        K = plan.basis.shape[1]
        view = torch.bmm(plan.basis[:, None], coef.reshape(-1, K, 3))[:, 0]
        col = col + view
    return col, view


def _near_far(mesh: TexturedMesh, cams: Cameras) -> tuple[Tensor, Tensor]:
    v = mesh.vertices.detach().to(cams.dtype)
    return cams.near_far(torch.stack([v.amin(0), v.amax(0)]))


@torch.no_grad()
def render_textured(
    mesh: TexturedMesh,
    app: Appearance,
    cameras: Cameras,
    light_dirs: Tensor | None = None,
    background: float = 0.0,
    antialiased: bool = True,
) -> tuple[Tensor, Tensor]:
    """Render a textured mesh (mip-mapped lookups, silhouettes antialiased).

    Args:
        mesh, app: the textured mesh.
        cameras: B views (rendered one at a time: memory stays that of one image).
        light_dirs: [B, 3] unit vectors towards the sun (world), for a lit appearance; None
            renders a lit appearance's albedo unshaded.
        background: colour of uncovered pixels.
        antialiased: blend silhouette pixels with the background by their coverage
            (``studio.render.antialias``); False: point-sampled, as a ray caster sees it.

    Returns:
        image [B, H, W, 3] in [0, 1] and coverage [B, H, W] in [0, 1].
    """
    cams = cameras.to(device=mesh.vertices.device, dtype=mesh.vertices.dtype)
    H, W = cams.height, cams.width
    near, far = _near_far(mesh, cams)
    fn, G = mesh.face_normals(), mesh.uv_grad
    tables = _tables(app)
    images, covs = [], []
    for b in range(len(cams)):
        clip = cams[b].project_clip(mesh.vertices, near[b], far[b])
        frags = rasterize(clip, mesh.faces, (H, W))
        fr = _fragments(mesh, frags, 0, cams[b], fn, G)
        col, _ = _shade(app, tables, _plan(app, fr, None if light_dirs is None else light_dirs[b]))
        rgba = torch.cat([col.clamp(0, 1), torch.ones_like(col[:, :1])], -1)
        img = frags.scatter(rgba)  # [1, H, W, 4], 0 outside
        if antialiased:
            img = antialias(img, frags, clip, mesh.faces, mesh.neighbors)
        cov = img[..., 3].clamp(0, 1)
        images.append(img[..., :3] + background * (1 - cov[..., None]))
        covs.append(cov)
    return torch.cat(images), torch.cat(covs)


class _Adam:
    """Adam (Kingma & Ba 2015, default betas) on a few tensors, in place. torch.optim's first
    step imports torch._dynamo (9-12 s, measured on the busy 2-core machine), longer than a
    whole texture fit of a test; this is the same update in a few foreach ops."""

    def __init__(self, params: list[Tensor], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.params, self.betas, self.eps, self.t = params, betas, eps, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    @torch.no_grad()
    def step(self, grads: list[Tensor], lr: float) -> None:
        b1, b2 = self.betas
        self.t += 1
        torch._foreach_lerp_(self.m, list(grads), 1 - b1)
        torch._foreach_mul_(self.v, b2)
        torch._foreach_addcmul_(self.v, grads, grads, 1 - b2)
        denom = torch._foreach_add(torch._foreach_sqrt(torch._foreach_div(self.v, 1 - b2**self.t)), self.eps)
        torch._foreach_addcdiv_(self.params, self.m, denom, -lr / (1 - b1**self.t))


@dataclasses.dataclass
class PreparedViews:
    """The training views rasterized once, restricted to covered pixels inside the mask, and
    planned for one appearance's texture sizes (:func:`prepare_views`)."""

    plans: list[_Plan]
    targets: list[Tensor]  # [P_i, 3] photo colours
    shapes: tuple  # (albedo shape, SH shape or None, SH degree, lit, max_anisotropy) the plans are for


def _plan_key(app: Appearance) -> tuple:
    return (tuple(app.albedo.shape), None if app.sh is None else tuple(app.sh.shape), app.sh_degree,
            app.lighting is not None, app.max_anisotropy)


@torch.no_grad()
def prepare_views(mesh: TexturedMesh, app: Appearance, images: Tensor, masks: Tensor, cameras: Cameras,
                  light_dirs: Tensor | None = None) -> PreparedViews:
    """Rasterize each view once, keep its covered pixels inside the mask (mask >= 0.5) and plan
    their lookups into textures of ``app``'s sizes.

    Args:
        mesh: the textured mesh; app: an appearance of the sizes to fit (its values do not matter).
        images: [N, H, W, 3]; masks: [N, H, W]; cameras: N views; light_dirs: [N, 3] or None.
    """
    N, H, W, _ = images.shape
    assert masks.shape == (N, H, W) and len(cameras) == N
    assert light_dirs is None or light_dirs.shape == (N, 3), light_dirs.shape
    cams = cameras.to(device=mesh.vertices.device, dtype=mesh.vertices.dtype)
    near, far = _near_far(mesh, cams)
    fn, G = mesh.face_normals(), mesh.uv_grad
    plans, tgts = [], []
    for i in range(N):
        frags = rasterize(cams[i].project_clip(mesh.vertices, near[i], far[i]), mesh.faces, (H, W))
        fr = _fragments(mesh, frags, 0, cams[i], fn, G)
        keep = (masks[i].reshape(-1).to(fr.pix.device).index_select(0, fr.pix) >= 0.5).nonzero()[:, 0]
        fr = _Fragments(*(t.index_select(0, keep) for t in dataclasses.astuple(fr)))
        plans.append(_plan(app, fr, None if light_dirs is None else light_dirs[i].to(fr.uv)))
        tgts.append(images[i].reshape(-1, 3).to(fr.uv).index_select(0, fr.pix))
    return PreparedViews(plans, tgts, _plan_key(app))


@torch.no_grad()
def view_averaged_base(views: PreparedViews, app: Appearance) -> Tensor:
    """[S, S, 3] the base colour for viewers without the view term (``mesh.glb``, ``mesh.obj``):
    the albedo plus, per texel, the view term averaged over the training fragments whose
    level-0 lookups reach it (weighted by their tap weights), clamped to [0, 1].

    The SH bands are not zero on average over the views a texel was seen from (the cameras sit
    on one side of it), so the albedo alone is darker or lighter than every photo: DTU 65's
    default mesh ray cast with the albedo scores 19.3 dB held out against 24.1 with the view
    term. Texels no level-0 lookup reaches take the nearest reached texels' average by
    push-pull, so chart borders and the gutter do not step.
    """
    from studio.texture.bake import push_pull

    if app.sh is None or not views.plans:
        return app.albedo.detach().clamp(0, 1)
    S = app.albedo.shape[0]
    n = S * app.albedo.shape[1]
    tables = _tables(app)
    acc = app.albedo.new_zeros(n, 3)
    wsum = app.albedo.new_zeros(n)
    for plan in views.plans:
        _, view = _shade(app, tables, plan)  # [P, 3]
        level0 = plan.alb_idx < n
        rows = torch.arange(len(view), device=view.device)[:, None].expand_as(plan.alb_idx)[level0]
        w = plan.alb_w[level0].to(acc.dtype)
        acc.index_add_(0, plan.alb_idx[level0], w[:, None] * view[rows].to(acc.dtype))
        wsum.index_add_(0, plan.alb_idx[level0], w)
    known = wsum > 1e-3
    mean = torch.where(known[:, None], acc / wsum.clamp(min=1e-12)[:, None], 0.0).reshape(app.albedo.shape)
    mean = push_pull(mean, known.reshape(app.albedo.shape[:2]))
    return (app.albedo.detach() + mean).clamp(0, 1)


class TextureFit:
    """The appearance fit, one Adam step at a time (:meth:`step`); :func:`fit_texture` runs it
    to the end. Arguments as :func:`fit_texture`'s."""

    def __init__(self, views: PreparedViews, app: Appearance, steps: int = 800, lr: float = 0.01,
                 lr_final: float = 0.001, view_weight: float = 0.1, views_per_step: int = 1, seed: int = 0) -> None:
        if _plan_key(app) != views.shapes:
            raise ValueError(f"views were prepared for appearance {views.shapes}, got {_plan_key(app)}")
        self.views, self.steps, self.lr, self.lr_final = views, int(steps), float(lr), float(lr_final)
        self.view_weight, self.views_per_step = float(view_weight), int(views_per_step)
        self.app = app.detach()
        self.params = [t.requires_grad_() for t in (self.app.albedo, self.app.sh, self.app.lighting) if t is not None]
        self.adam = _Adam(self.params)
        self.gen = torch.Generator().manual_seed(seed)
        self.done = 0
        self.losses: list[float] = []

    @property
    def finished(self) -> bool:
        return self.done >= self.steps

    def step(self) -> float:
        """One Adam step on ``views_per_step`` random views; returns its loss."""
        views, app = self.views, self.app
        tables = _tables(app)
        loss = 0.0
        for i in torch.randint(len(views.plans), (self.views_per_step,), generator=self.gen).tolist():
            col, view = _shade(app, tables, views.plans[i])
            loss = loss + (col - views.targets[i]).square().mean()
            if view is not None and self.view_weight > 0:
                loss = loss + self.view_weight * view.square().mean()
        loss = loss / self.views_per_step
        grads = torch.autograd.grad(loss, self.params)
        self.adam.step(grads, self.lr * (self.lr_final / self.lr) ** (self.done / max(self.steps - 1, 1)))
        self.done += 1
        self.losses.append(float(loss.detach()))
        return self.losses[-1]

    def result(self) -> Appearance:
        return self.app.detach()


def fit_texture(
    views: PreparedViews,
    app: Appearance,
    steps: int = 800,
    lr: float = 0.01,
    lr_final: float = 0.001,
    view_weight: float = 0.1,
    views_per_step: int = 1,
    seed: int = 0,
    callback: Callable[[int, float], None] | None = None,
) -> tuple[Appearance, dict]:
    """Fit the appearance to the prepared views with Adam (L2 in the mask).

    Args:
        views: from :func:`prepare_views`.
        app: the initial appearance (e.g. ``Appearance.initial(baked)``); not modified.
        steps: Adam steps, each on ``views_per_step`` random views.
        lr, lr_final: step size, decayed exponentially from one to the other.
        view_weight: weight of the mean square of the view term where it is used.
        callback: called as ``callback(step, loss)`` after every step.

    Returns:
        The fitted appearance (detached) and stats: ``seconds``, ``loss`` (mean of the last
        10% of steps), ``steps``.
    """
    fit = TextureFit(views, app, steps, lr, lr_final, view_weight, views_per_step, seed)
    t0 = time.perf_counter()
    while not fit.finished:
        loss = fit.step()
        if callback is not None:
            callback(fit.done - 1, loss)
    tail = fit.losses[-max(1, steps // 10):] or [float("nan")]
    stats = dict(seconds=time.perf_counter() - t0, loss=sum(tail) / len(tail), steps=steps)
    return fit.result(), stats
