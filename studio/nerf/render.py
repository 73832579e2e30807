"""Rays, marching through the occupancy grid, volume-rendering compositing, and the
:class:`FieldSnapshot` that renders a trained field like :class:`studio.snapshot.RenderSnapshot`.

Rays: the ray of pixel (u, v) leaves the camera centre along ``R^T K^-1 [u, v, 1]``, pixel
(0, 0) being the centre of the top-left pixel (OpenCV, :mod:`studio.cameras`); the rasterizer
puts its pixel centres at the same integer coordinates, so a NeRF render and a mesh render of
one camera align pixel for pixel.

Marching: samples at ``t = t_near + (m + u) * step`` (``u`` a per-ray jitter in training, 1/2
when rendering) inside the box, only in occupied cells: first whole intervals of
``coarse_factor`` cells are tested against the coarse grid, then the samples of the surviving
intervals against the fine one. Samples are packed ``[S]`` (sorted by ray, then by ``t``).

Compositing (Max 1995; NeRF Eq. 3): ``alpha_i = 1 - exp(-sigma_i dt_i)``,
``T_i = exp(-sum_{j<i} sigma_j dt_j)``, ``w_i = T_i alpha_i``; colour ``sum w_i c_i`` over a black
background, opacity ``sum w_i``, depth ``sum w_i t_i``. The per-ray exclusive sums come from
one float64 cumulative sum over the packed samples minus each ray's start (float32 would lose
the small optical depths of a ray behind the large running total of the rays before it).

Training and rendering share :func:`render_rays`: a density pass without autograd finds the
samples that matter (transmittance above ``early_stop``, opacity above ``alpha_min``:
nerfacc's early termination), only those are coloured, and in training only those are
evaluated again with autograd, in cache-sized blocks.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.nerf.field import RadianceField
from studio.nerf.occupancy import OccupancyGrid
from studio.snapshot import HEADLIGHT, Normalization

__all__ = ["FieldSnapshot", "composite", "distortion", "march", "pixel_rays", "ray_box", "render_rays", "transmittance"]


def pixel_rays(cameras: Cameras, view: Tensor, uv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rays through pixel positions.

    Args:
        cameras: N cameras.
        view: [R] long, the camera of each ray.
        uv: [R, 2] pixel coordinates (OpenCV: integers are pixel centres).

    Returns:
        origins [R, 3] (camera centres), unit directions [R, 3] (world axes of ``cameras``), and
        [R] the camera depth per unit of ``t`` (``z = t * zscale``).
    """
    assert uv.dim() == 2 and uv.shape[1] == 2 and view.shape == uv.shape[:1], (view.shape, uv.shape)
    K_inv = torch.linalg.inv(cameras.K)[view]  # [R, 3, 3]
    pix = torch.cat([uv, torch.ones_like(uv[:, :1])], -1)
    d_cam = (K_inv @ pix[:, :, None])[:, :, 0]
    R = cameras.R[view]
    d = torch.nn.functional.normalize((R.transpose(1, 2) @ d_cam[:, :, None])[:, :, 0], dim=-1)
    zscale = (R[:, 2] * d).sum(-1)
    return cameras.centers[view], d, zscale


def ray_box(o: Tensor, d: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Slab test: [R] entry and exit distances (entry clamped at 0); exit <= entry on a miss."""
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    a, b = (lo.to(o) - o) * inv, (hi.to(o) - o) * inv
    t0 = torch.minimum(a, b).max(-1).values.clamp(min=0)
    t1 = torch.maximum(a, b).min(-1).values
    return t0, t1


@dataclass
class RaySamples:
    """Packed samples, sorted by ray and then distance."""

    ray: Tensor  # [S] long
    t: Tensor  # [S] distance of the sample point along its (unit) ray
    x: Tensor  # [S, 3] the sample points


def march(o: Tensor, d: Tensor, grid: OccupancyGrid, step: float, jitter: Tensor | None = None) -> RaySamples:
    """Samples of the rays (o, d) [R, 3] in occupied cells, ``step`` apart.

    Args:
        jitter: [R] offsets in [0, 1) of each ray's sample lattice (None: 1/2).
    """
    R = o.shape[0]
    dev = o.device
    t0, t1 = ray_box(o, d, grid.lo, grid.hi)
    hit = (t1 > t0).nonzero()[:, 0]
    empty = RaySamples(torch.zeros(0, dtype=torch.long, device=dev), o.new_zeros(0), o.new_zeros(0, 3))
    if len(hit) == 0:
        return empty
    n_f = max(1, int(round(grid.cell * grid.coarse_factor / step)))
    span = n_f * step  # an interval: no longer than a coarse cell (see OccupancyGrid.refresh_coarse)
    th0, length = t0[hit], t1[hit] - t0[hit]
    K = int(math.ceil(float(length.max()) / span))
    k = torch.arange(K, device=dev, dtype=o.dtype)
    mid = th0[:, None] + (k[None] + 0.5) * span  # [Rh, K]
    pts = o[hit, None] + d[hit, None] * mid[..., None]
    occ = (k[None] * span < length[:, None]) & grid.lookup_coarse(pts.reshape(-1, 3)).reshape(len(hit), K)
    rr, kk = occ.nonzero(as_tuple=True)  # row-major: by ray, then by interval
    if len(rr) == 0:
        return empty
    u = torch.full((R,), 0.5, device=dev, dtype=o.dtype) if jitter is None else jitter.to(o)
    j = torch.arange(n_f, device=dev, dtype=o.dtype)
    ray = hit[rr]
    t = th0[rr, None] + kk[:, None].to(o.dtype) * span + (j[None] + u[ray][:, None]) * step  # [M, n_f]
    ok = t < t1[ray][:, None]
    ray = ray[:, None].expand(-1, n_f)[ok]
    t = t[ok]
    x = o[ray] + d[ray] * t[:, None]
    keep = grid.lookup(x)
    return RaySamples(ray[keep], t[keep], x[keep])


def transmittance(tau: Tensor, ray: Tensor, n_rays: int) -> Tensor:
    """[S] transmittance before each sample, ``exp(-sum of the ray's earlier tau)``; ``tau`` [S]
    optical depths of packed samples sorted by ray (differentiable)."""
    if tau.numel() == 0:
        return tau
    cs = torch.cumsum(tau.double(), 0) - tau.double()  # exclusive, over all rays
    counts = torch.bincount(ray, minlength=n_rays)
    starts = torch.cumsum(counts, 0) - counts
    base = cs[starts.clamp(max=len(cs) - 1)]  # the running total where each ray begins
    return torch.exp(-(cs - base[ray])).to(tau.dtype)


def distortion(w: Tensor, t: Tensor, step: float, ray: Tensor, n_rays: int) -> Tensor:
    """[R] mip-NeRF 360's distortion loss (Barron et al. 2022, Eq. 15) of packed weights:
    ``sum_ij w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 step``, in O(S) with per-ray exclusive sums
    (``sum_ij = 2 sum_i w_i (t_i W_<i - S_<i)``, samples sorted by t within each ray). Small
    when each ray's weight sits in one short interval: a sharp surface, early termination."""
    if w.numel() == 0:
        return w.new_zeros(n_rays)
    counts = torch.bincount(ray, minlength=n_rays)
    starts = torch.cumsum(counts, 0) - counts

    def excl(v: Tensor) -> Tensor:  # per-ray exclusive cumulative sum (float64: see transmittance)
        cs = torch.cumsum(v.double(), 0) - v.double()
        return (cs - cs[starts.clamp(max=len(cs) - 1)][ray]).to(v.dtype)

    inter = 2 * w * (t * excl(w) - excl(w * t))
    return w.new_zeros(n_rays).index_add(0, ray, inter + w.square() * (step / 3))


def composite(sigma: Tensor, rgb: Tensor, t: Tensor, step: float, ray: Tensor, n_rays: int) -> dict[str, Tensor]:
    """Volume rendering of packed samples (see the module docstring).

    Args:
        sigma: [S] densities; rgb: [S, 3] colours; t: [S] distances; step: sample spacing;
        ray: [S] ray of each sample (sorted); n_rays: R.

    Returns:
        {"color": [R, 3] over black, "opacity": [R], "depth": [R] sum w t (not divided by the
        opacity), "weights": [S]}.
    """
    tau = sigma * step
    w = transmittance(tau, ray, n_rays) * (1 - torch.exp(-tau))
    color = rgb.new_zeros(n_rays, 3).index_add(0, ray, w[:, None] * rgb)
    acc = sigma.new_zeros(n_rays).index_add(0, ray, w)
    depth = sigma.new_zeros(n_rays).index_add(0, ray, w * t)
    return {"color": color, "opacity": acc, "depth": depth, "weights": w, "t": t, "ray": ray}


@torch.no_grad()
def _terminate(field: RadianceField, s: RaySamples, n_rays: int, step: float, early_stop: float, alpha_min: float,
               first: int = 8) -> tuple[Tensor, Tensor, Tensor]:
    """Early ray termination without autograd: which samples matter.

    The samples are evaluated front to back in rounds (the first ``first`` of every ray, then
    twice as many of the rays still transparent enough, ...), so that the inside of a solid
    body behind its opaque surface costs no density evaluations at all.

    Returns:
        alive [S] bool (transmittance before the sample above ``early_stop`` and opacity above
        ``alpha_min``), and the densities [S] and features [S, G] of the evaluated samples
        (-1 / 0 where not evaluated).
    """
    S = len(s.t)
    dev = s.t.device
    G = field.config.geo_features
    sigma = torch.full((S,), -1.0, device=dev)
    geo = torch.zeros(S, G, device=dev)
    alive = torch.zeros(S, dtype=torch.bool, device=dev)
    if S == 0:
        return alive, sigma, geo
    counts = torch.bincount(s.ray, minlength=n_rays)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(S, device=dev) - starts[s.ray]  # position of each sample on its ray
    depth = torch.zeros(n_rays, dtype=torch.float64, device=dev)  # optical depth so far
    tau_min = -math.log1p(-alpha_min)
    lo, width, top = 0, first, int(counts.max())
    order = torch.argsort(rank, stable=True)  # samples by rank: each round is a contiguous range
    bounds = torch.searchsorted(rank[order], torch.arange(0, top + 2 * first + 1, device=dev))
    while lo < top:
        hi = lo + width
        idx = order[bounds[lo] : bounds[min(hi, len(bounds) - 1)]]
        live = depth[s.ray[idx]] < -math.log(early_stop)
        idx = idx[live]
        if len(idx) == 0:
            break
        idx = idx.sort().values  # back to ray order within the round
        sg, gf = field.density(s.x[idx])
        sigma[idx], geo[idx] = sg, gf
        tau = sg * step
        ray = s.ray[idx]
        T = transmittance(tau, ray, n_rays) * torch.exp(-depth[ray]).to(tau.dtype)
        alive[idx] = (T > early_stop) & (tau > tau_min)
        depth.index_add_(0, ray, tau.double())
        lo, width = hi, width * 2
    return alive, sigma, geo


FIELD_CHUNK = 8192
"""Samples per block when the field is evaluated for the gradient: each block's activations
(8192 x 64 floats: 2 MB a layer) stay in the cache. One autograd graph over a whole batch
(150k samples early in training) streamed 37 MB per MLP activation through memory and spent
more in the MLPs' matmuls and ReLUs than in the hash encoding."""


def _null_profiler(name: str):
    return contextlib.nullcontext()


def render_rays(field: RadianceField, grid: OccupancyGrid, o: Tensor, d: Tensor, step: float,
                light: Tensor | None = None, jitter: Tensor | None = None, early_stop: float = 1e-4,
                alpha_min: float = 1e-4, normals: bool = False,
                loss_fn: Callable[[dict[str, Tensor]], dict[str, Tensor]] | None = None,
                profiler: Callable | None = None) -> dict[str, Tensor]:
    """Render rays (o, d) [R, 3] (normalized space) through ``field``; with ``loss_fn``, also
    put the gradient of its ``"total"`` into the field's parameters' ``.grad``.

    Training in two passes, so that every tensor stays small: the samples are rendered without
    autograd, the loss is differentiated with respect to the kept samples' densities and
    colours only (the compositing), and then the field is evaluated again with autograd in
    blocks of :data:`FIELD_CHUNK` samples, each block backpropagating its share of those
    gradients. The parameters' gradients are exactly those of one big graph.

    Args:
        light: [R, 3] unit sun directions for fields with ``light_input``.
        jitter: [R] sample-lattice offsets (training); None: 1/2.
        normals: also composite the density normals ("normal" [R, 3], unnormalized).
        loss_fn: composite dict -> dict of scalar tensors with "total" (training).
        profiler: a ``studio.profiling.Profiler`` for the stages' times.

    Returns:
        :func:`composite`'s dict (detached) plus "samples" (kept after early termination),
        "candidates" (marched), and with ``loss_fn`` "losses" (its terms, detached).
    """
    prof = profiler if profiler is not None else _null_profiler
    R = o.shape[0]
    with prof("marching"):
        s = march(o, d, grid, step, jitter)
    with prof("early termination"):
        alive, sigma0, geo0 = _terminate(field, s, R, step, early_stop, alpha_min)
    ray, t, x = s.ray[alive], s.t[alive], s.x[alive]
    dirs = d[ray]
    lt = None if light is None else light[ray]
    normal = None
    if (normals or field.config.normal_input) and len(x):
        with prof("normals"):
            normal = torch.cat([field.density_and_normal(x[c : c + FIELD_CHUNK])[2] for c in range(0, len(x), FIELD_CHUNK)])
    n_in = normal if field.config.normal_input else None
    sigma, geo = sigma0[alive], geo0[alive]
    with prof("colour"), torch.no_grad():
        rgb = x.new_zeros(len(x), 3)
        for c in range(0, len(x), FIELD_CHUNK):
            sl = slice(c, c + FIELD_CHUNK)
            rgb[sl] = field.color(geo[sl], dirs[sl], None if lt is None else lt[sl], None if n_in is None else n_in[sl])
    out: dict[str, Tensor]
    if loss_fn is None:
        with torch.no_grad():
            out = composite(sigma, rgb, t, step, ray, R)
    else:
        with prof("compositing and loss"), torch.enable_grad():
            sigma_l, rgb_l = sigma.detach().requires_grad_(), rgb.detach().requires_grad_()
            out = composite(sigma_l, rgb_l, t, step, ray, R)
            losses = loss_fn(out)
            if losses["total"].requires_grad:
                losses["total"].backward()
        out = {k: v.detach() for k, v in out.items()}
        out["losses"] = {k: v.detach() for k, v in losses.items()}
        if sigma_l.grad is not None:
            with prof("field backward"), torch.enable_grad():
                for c in range(0, len(x), FIELD_CHUNK):
                    sl = slice(c, c + FIELD_CHUNK)
                    sg, gf = field.density(x[sl])
                    col = field.color(gf, dirs[sl], None if lt is None else lt[sl], None if n_in is None else n_in[sl])
                    torch.autograd.backward([sg, col], [sigma_l.grad[sl], rgb_l.grad[sl]])
    if normals:
        nrm = o.new_zeros(R, 3)
        if normal is not None:
            nrm = nrm.index_add(0, ray, out["weights"][:, None] * normal)
        out["normal"] = nrm
    out["samples"] = torch.tensor(len(t))
    out["candidates"] = torch.tensor(len(s.t))
    return out


@dataclass
class FieldSnapshot:
    """A frozen field with its occupancy grid, rendering any world-unit camera from any thread.

    ``render`` returns what :meth:`studio.snapshot.RenderSnapshot.render` returns, so that
    ``studio.evaluation.scored_views`` and the studio render both methods alike.
    """

    field: RadianceField
    grid: OccupancyGrid
    norm: Normalization
    step: float
    """Sample spacing (normalized units)."""
    light_camera: Tensor | None = None
    """[3] default sun direction in camera axes for fields with ``light_input`` (the training
    views' mean; see ``NerfSession.light_camera``)."""
    early_stop: float = 1e-4
    alpha_min: float = 1e-4
    chunk: int = 1 << 14
    """Rays per batch when rendering an image."""

    @torch.no_grad()
    def render(self, camera: Cameras, mode: str = "shaded", light_dir: Tensor | None = None, antialiased: bool = True,
               background: float = 0.0) -> dict[str, np.ndarray]:
        """Render one world-unit camera.

        Args:
            camera: 1 camera (world units); its width/height set the resolution.
            mode: "shaded" (the field's colour), "normals" (density-gradient normals as colours,
                world axes), "mask" (white where the opacity exceeds 1/2) or "depth" (grey,
                near = bright).
            light_dir: [3] unit direction towards the sun (world axes) for a field with
                ``light_input``; default ``light_camera`` turned with this camera.
            antialiased: accepted for the RenderSnapshot contract. One ray per pixel centre
                already reproduces the photos' blended edge pixels: the field was fitted to
                them with exactly these rays, and its opacity at the edges is fractional.
            background: grey level behind the object (the training photos are on black).

        Returns:
            {"image": [H, W, 3] float32 in [0, 1], "mask": [H, W] bool (opacity > 0.5),
            "depth": [H, W] float32 world-unit camera depth (0 on background)}.
        """
        if mode not in ("shaded", "normals", "mask", "depth"):
            raise ValueError(f"unknown render mode {mode!r}; use shaded, normals, mask or depth")
        dev = self.grid.device
        cam = self.norm.cameras(camera.to(dev, torch.float32))
        H, W = cam.height, cam.width
        v, u = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
        uv = torch.stack([u, v], -1).reshape(-1, 2).float()
        view = torch.zeros(H * W, dtype=torch.long, device=dev)
        light = None
        if self.field.config.light_input:
            if light_dir is None:
                lc = self.light_camera if self.light_camera is not None else torch.tensor(HEADLIGHT)
                light_dir = cam.R[0].T @ lc.to(cam.R)
            light = torch.nn.functional.normalize(torch.as_tensor(light_dir, dtype=torch.float32).to(dev).reshape(1, 3), dim=-1)
        color = torch.zeros(H * W, 3, device=dev)
        acc = torch.zeros(H * W, device=dev)
        depth = torch.zeros(H * W, device=dev)
        nrm = torch.zeros(H * W, 3, device=dev)
        for s in range(0, H * W, self.chunk):
            o, d, zs = pixel_rays(cam, view[s : s + self.chunk], uv[s : s + self.chunk])
            lt = None if light is None else light.expand(len(o), 3)
            out = render_rays(self.field, self.grid, o, d, self.step, lt, None, self.early_stop, self.alpha_min,
                              normals=mode == "normals")
            color[s : s + self.chunk] = out["color"]
            acc[s : s + self.chunk] = out["opacity"]
            depth[s : s + self.chunk] = out["depth"] * zs  # sum w t z/t: camera z, weighted
            if mode == "normals":
                nrm[s : s + self.chunk] = out["normal"]
        mask = acc > 0.5
        z = torch.where(mask, depth / acc.clamp(min=1e-6) * self.norm.scale, torch.zeros_like(depth))
        if mode == "shaded":
            img = color + (1 - acc[:, None]) * background
        elif mode == "mask":
            img = mask[:, None].float().expand(-1, 3)
        elif mode == "normals":
            n = torch.nn.functional.normalize(nrm, dim=-1)
            img = torch.where(mask[:, None], n * 0.5 + 0.5, torch.full_like(n, background))
        else:
            zm = z[mask]
            img = torch.full((H * W, 3), float(background), device=dev)
            if len(zm):
                dn = (z - zm.min()) / (zm.max() - zm.min()).clamp(min=1e-8)
                img[mask] = (1 - dn[mask])[:, None].expand(-1, 3)
        return {
            "image": img.clamp(0, 1).reshape(H, W, 3).cpu().numpy().astype(np.float32),
            "mask": mask.reshape(H, W).cpu().numpy(),
            "depth": z.reshape(H, W).cpu().numpy().astype(np.float32),
        }
