"""Rays, marching through the occupancy grid, volume-rendering compositing, and the
:class:`FieldSnapshot` that renders a trained field like :class:`studio.nds.snapshot.RenderSnapshot`.

Rays: the ray of pixel (u, v) leaves the camera centre along ``R^T K^-1 [u, v, 1]``, pixel
(0, 0) being the centre of the top-left pixel (OpenCV, :mod:`studio.cameras`, whose
``Cameras.rays`` builds them); the rasterizer puts its pixel centres at the same integer
coordinates, so a NeRF render and a mesh render of one camera align pixel for pixel.

Marching: samples at ``t = t_near + (m + u) * step`` (``u`` a per-ray jitter in training, 1/2
when rendering) inside the box, only in occupied cells: first whole intervals of
``coarse_factor`` cells are tested against the coarse grid, then the samples of the surviving
intervals against the fine one. Samples are packed ``[S]`` (sorted by ray, then by ``t``).

Compositing (Max 1995; NeRF Eq. 3): ``alpha_i = 1 - exp(-sigma_i dt_i)``,
``T_i = exp(-sum_{j<i} sigma_j dt_j)``, ``w_i = T_i alpha_i``; colour ``sum w_i c_i`` over a black
background, opacity ``sum w_i``, depth ``sum w_i t_i``. The per-ray exclusive sums come from
one float64 cumulative sum over the packed samples minus each ray's start (float32 would lose
the small optical depths of a ray behind the large running total of the rays before it).

Training and rendering share :func:`render_rays`: :func:`march_terminate` marches front to back
without autograd and finds the samples that matter (transmittance above ``early_stop``,
opacity above ``alpha_min``: nerfacc's early termination) without generating the samples
behind opaque surfaces; only those are coloured, and in training only those are evaluated
again with autograd, in cache-sized blocks. :func:`march` (every sample in occupied cells)
and :func:`terminate_reference` are the slow reference it is tested against.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.nerf.field import RadianceField
from studio.nerf.occupancy import OccupancyGrid
from studio.normalization import HEADLIGHT, Normalization

__all__ = ["FieldSnapshot", "composite", "distortion", "march", "march_terminate", "terminate_reference", "pixel_rays", "ray_box", "render_rays", "transmittance"]


def pixel_rays(cameras: Cameras, view: Tensor, uv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rays through pixel positions: :meth:`studio.cameras.Cameras.rays` (see there).

    Args:
        cameras: N cameras.
        view: [R] long, the camera of each ray.
        uv: [R, 2] pixel coordinates (OpenCV: integers are pixel centres).

    Returns:
        origins [R, 3] (camera centres), unit directions [R, 3] (world axes of ``cameras``), and
        [R] the camera depth per unit of ``t`` (``z = t * zscale``).
    """
    return cameras.rays(view, uv)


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
    j = torch.arange(n_f, device=dev)
    ray = hit[rr]
    m = kk[:, None] * n_f + j[None]  # [M, n_f] lattice index of each fine sample on its ray
    t = t0[ray, None] + (m.to(o.dtype) + u[ray, None]) * step
    ok = t < t1[ray][:, None]
    ray = ray[:, None].expand(-1, n_f)[ok]
    t = t[ok]
    x = torch.addcmul(o.index_select(0, ray), d.index_select(0, ray), t[:, None])  # as march_terminate, bit for bit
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
    base = cs.index_select(0, starts.clamp(max=len(cs) - 1))  # the running total where each ray begins
    return torch.exp(-(cs - base.index_select(0, ray))).to(tau.dtype)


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


@dataclass
class KeptSamples:
    """The samples that matter (after early termination), sorted by ray then distance, with the
    densities and features the termination pass computed for them."""

    ray: Tensor  # [S] long
    t: Tensor  # [S]
    x: Tensor  # [S, 3]
    sigma: Tensor  # [S]
    geo: Tensor  # [S, G]
    candidates: int  # samples in occupied cells the marcher generated
    evaluated: int  # of those, whose density was computed
    enc: Tensor | None = None  # [S, L * F] their hash encodings (``keep_encoding``), else None


def _density(field: RadianceField, x: Tensor, keep_encoding: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """Density, features and (with ``keep_encoding``) the encoding, in cache-sized blocks (no autograd)."""
    def block(xb: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        enc = field.encode(xb) if keep_encoding else None
        return (*field.density(xb, enc), enc)

    if len(x) <= FIELD_CHUNK:
        return block(x)
    parts = [block(x[c : c + FIELD_CHUNK]) for c in range(0, len(x), FIELD_CHUNK)]
    return (torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]),
            torch.cat([p[2] for p in parts]) if keep_encoding else None)


@torch.no_grad()
def march_terminate(field: RadianceField, grid: OccupancyGrid, o: Tensor, d: Tensor, step: float,
                    jitter: Tensor | None = None, early_stop: float = 1e-4, alpha_min: float = 1e-4,
                    keep_encoding: bool = False) -> KeptSamples:
    """:func:`march` and early termination in one front-to-back pass, without autograd.
    With ``keep_encoding`` the kept samples' hash encodings come along (``KeptSamples.enc``),
    so that the training's gradient pass need not compute them again.

    The coarse grid gives every ray its occupied intervals in order; then in rounds (each
    ray's first occupied interval, the next one, then 2, 4, ... more of the rays still
    transparent) the fine samples of those intervals are generated, looked up and their
    density evaluated. A ray stops once its transmittance is below ``early_stop``, so neither
    the samples behind an opaque surface nor their densities are ever computed (generating all
    of them first cost more than evaluating the ones that matter). A sample is kept when the
    transmittance before it is above ``early_stop`` and its opacity above ``alpha_min``: the
    same set as evaluating every sample of :func:`march` (:func:`terminate_reference`).
    """
    R, dev, G = o.shape[0], o.device, field.config.geo_features
    # integer gathers by index_select throughout: advanced indexing (v[idx], v[mask]) cost
    # ~0.25 ms a call here and was a quarter of this function's time
    t0, t1 = ray_box(o, d, grid.lo, grid.hi)
    hit = _nz(t1 > t0)
    none = KeptSamples(torch.zeros(0, dtype=torch.long, device=dev), o.new_zeros(0), o.new_zeros(0, 3), o.new_zeros(0),
                       o.new_zeros(0, G), 0, 0)
    if len(hit) == 0:
        return none
    n_f = max(1, int(round(grid.cell * grid.coarse_factor / step)))
    span = n_f * step
    th0 = t0.index_select(0, hit)
    length = t1.index_select(0, hit) - th0
    K = int(math.ceil(float(length.max()) / span))
    k = torch.arange(K, device=dev, dtype=o.dtype)
    mid = th0[:, None] + (k[None] + 0.5) * span
    pts = o.index_select(0, hit)[:, None] + d.index_select(0, hit)[:, None] * mid[..., None]
    occ = (k[None] * span < length[:, None]) & grid.lookup_coarse(pts.reshape(-1, 3)).reshape(len(hit), K)
    flat = _nz(occ.reshape(-1))  # occupied intervals, by ray then by distance
    if len(flat) == 0:
        return none
    rr, kk = flat // K, flat % K
    ray_of = hit.index_select(0, rr)
    counts = torch.bincount(rr, minlength=len(hit))
    rank = torch.arange(len(rr), device=dev) - (torch.cumsum(counts, 0) - counts).index_select(0, rr)
    order = torch.argsort(rank, stable=True)
    top = int(counts.max())
    bounds = torch.searchsorted(rank.index_select(0, order), torch.arange(top + 1, device=dev)).tolist()
    u = torch.full((R,), 0.5, device=dev, dtype=o.dtype) if jitter is None else jitter.to(o)
    j = torch.arange(n_f, device=dev)
    depth = torch.zeros(R, dtype=torch.float64, device=dev)  # optical depth so far
    stop, tau_min = -math.log(early_stop), -math.log1p(-alpha_min)
    kept: list[tuple[Tensor, ...]] = []
    counts_ce = [0, 0]
    lo, width = 0, 2
    while lo < top:
        hi = min(lo + width, top)
        sel = order[bounds[lo] : bounds[hi]]
        sel = sel.index_select(0, _nz(depth.index_select(0, ray_of.index_select(0, sel)) < stop)).sort().values
        lo, width = hi, width * 2  # live rays' next intervals, back in (ray, distance) order
        if len(sel) == 0:
            break
        ray = ray_of.index_select(0, sel)
        m = kk.index_select(0, sel)[:, None] * n_f + j[None]  # [I, n_f] lattice index on the ray
        t = t0.index_select(0, ray)[:, None] + (m.to(o.dtype) + u.index_select(0, ray)[:, None]) * step
        ok = _nz((t < t1.index_select(0, ray)[:, None]).reshape(-1))
        ray, m, t = ray.index_select(0, ok // n_f), m.reshape(-1).index_select(0, ok), t.reshape(-1).index_select(0, ok)
        x = torch.addcmul(o.index_select(0, ray), d.index_select(0, ray), t[:, None])
        occd = _nz(grid.lookup(x))
        ray, m, t, x = ray.index_select(0, occd), m.index_select(0, occd), t.index_select(0, occd), x.index_select(0, occd)
        counts_ce[0] += len(t)
        if len(t):
            kept += _front_to_back(field, ray, m, t, x, depth, step, stop, tau_min, counts_ce, keep_encoding=keep_encoding)
    candidates, evaluated = counts_ce
    if not kept:
        return dataclasses.replace(none, candidates=candidates, evaluated=evaluated)
    key = torch.cat([kp[0] * (K * n_f) + kp[1] for kp in kept])
    idx = torch.argsort(key)
    cat = [torch.cat([kp[i] for kp in kept]).index_select(0, idx) for i in range(2, 7 if keep_encoding else 6)]
    return KeptSamples(key.index_select(0, idx) // (K * n_f), cat[0], cat[1], cat[2], cat[3], candidates, evaluated,
                       cat[4] if keep_encoding else None)


def _nz(mask: Tensor) -> Tensor:
    """[n] long indices of the true entries of a 1-D bool tensor."""
    return mask.nonzero().squeeze(1)


def _front_to_back(field: RadianceField, ray: Tensor, m: Tensor, t: Tensor, x: Tensor, depth: Tensor, step: float,
                   stop: float, tau_min: float, counts: list[int], first: int = 2,
                   keep_encoding: bool = False) -> list[tuple[Tensor, ...]]:
    """Evaluate candidates (sorted by ray, then distance) in rounds of each live ray's next
    ``first``, 2 ``first``, 4 ``first``... samples, adding their optical depth into ``depth`` [R]
    (float64) in place; returns the kept samples' (ray, m, t, x, sigma, geo[, enc]) per round."""
    n = len(t)
    c = torch.bincount(ray)
    rank = torch.arange(n, device=t.device) - (torch.cumsum(c, 0) - c).index_select(0, ray)
    order = torch.argsort(rank, stable=True)
    top = int(c.max())
    bounds = torch.searchsorted(rank.index_select(0, order), torch.arange(top + 1, device=t.device)).tolist()
    out = []
    lo, width = 0, first
    while lo < top:
        hi = min(lo + width, top)
        idx = order[bounds[lo] : bounds[hi]]
        idx = idx.index_select(0, _nz(depth.index_select(0, ray.index_select(0, idx)) < stop)).sort().values
        lo, width = hi, width * 2
        if len(idx) == 0:
            break
        r = ray.index_select(0, idx)
        sigma, geo, enc = _density(field, x.index_select(0, idx), keep_encoding)
        counts[1] += len(idx)
        tau = sigma * step
        T = transmittance(tau, r, len(depth)) * torch.exp(-depth.index_select(0, r)).to(tau.dtype)
        keep = _nz((T > math.exp(-stop)) & (tau > tau_min))
        depth.index_add_(0, r, tau.double())
        ik = idx.index_select(0, keep)
        out.append((r.index_select(0, keep), m.index_select(0, ik), t.index_select(0, ik), x.index_select(0, ik),
                    sigma.index_select(0, keep), geo.index_select(0, keep))
                   + ((enc.index_select(0, keep),) if keep_encoding else ()))
    return out


@torch.no_grad()
def terminate_reference(field: RadianceField, s: RaySamples, n_rays: int, step: float, early_stop: float = 1e-4,
                        alpha_min: float = 1e-4) -> Tensor:
    """[S] bool: the samples of :func:`march` that :func:`march_terminate` keeps, found the slow
    way (every density evaluated): the reference the tests compare with."""
    if len(s.t) == 0:
        return torch.zeros(0, dtype=torch.bool, device=s.t.device)
    tau = field.density(s.x)[0] * step
    return (transmittance(tau, s.ray, n_rays) > early_stop) & (tau > -math.log1p(-alpha_min))


FIELD_CHUNK = 8192
"""Samples per block when the field is evaluated for the gradient: each block's activations
(8192 x 64 floats: 2 MB a layer) stay in the cache. One autograd graph over a whole batch
(150k samples early in training) streamed 37 MB per MLP activation through memory and spent
more in the MLPs' matmuls and ReLUs than in the hash encoding."""


def density_normals(field: RadianceField, x: Tensor, sigma: Tensor, t: Tensor, step: float, ray: Tensor,
                    n_rays: int, min_weight: float = 0.0) -> Tensor:
    """[S] samples -> [S, 3] outward unit density normals; samples whose compositing weight
    (``composite``'s, from ``sigma`` alone) is below ``min_weight`` get zeros (they add at most
    that share of their pixel, and each normal costs a pass through the hash grid's Jacobian)."""
    if min_weight > 0:
        w = composite(sigma, sigma.new_zeros(len(sigma), 3), t, step, ray, n_rays)["weights"]
        idx = (w >= min_weight).nonzero()[:, 0]
    else:
        idx = None
    xs = x if idx is None else x[idx]
    nk = torch.cat([field.density_and_normal(xs[c : c + FIELD_CHUNK])[2] for c in range(0, len(xs), FIELD_CHUNK)]) \
        if len(xs) else x.new_zeros(0, 3)
    return nk if idx is None else x.new_zeros(len(x), 3).index_copy_(0, idx, nk)


def _null_profiler(name: str):
    return contextlib.nullcontext()


def render_rays(field: RadianceField, grid: OccupancyGrid, o: Tensor, d: Tensor, step: float,
                light: Tensor | None = None, jitter: Tensor | None = None, early_stop: float = 1e-4,
                alpha_min: float = 1e-4, normals: bool = False,
                loss_fn: Callable[[dict[str, Tensor]], dict[str, Tensor]] | None = None,
                profiler: Callable | None = None, normal_min_weight: float = 0.0) -> dict[str, Tensor]:
    """Render rays (o, d) [R, 3] (normalized space) through ``field``; with ``loss_fn``, also
    put the gradient of its ``"total"`` into the field's parameters' ``.grad``.

    Training in two passes, so that every tensor stays small: the samples are marched without
    autograd (their hash encodings kept), the colours are computed with autograd in blocks of
    :data:`FIELD_CHUNK` samples (the MLPs from the kept encodings: one forward for the colours
    and the gradient, each block's graph kept), the loss is differentiated with respect to the
    kept samples' densities and colours only (the compositing), and then each block
    backpropagates its share of those gradients. The parameters' gradients are exactly those
    of one big graph.

    Args:
        light: [R, 3] unit sun directions for fields with ``light_input``.
        jitter: [R] sample-lattice offsets (training); None: 1/2.
        normals: also composite the density normals ("normal" [R, 3], unnormalized).
        normal_min_weight: samples whose compositing weight (from the densities alone) is below
            this get a zero normal instead of the density normal (``MarchConfig.normal_min_weight``).
        loss_fn: composite dict -> dict of scalar tensors with "total" (training).
        profiler: a ``studio.profiling.Profiler`` for the stages' times.

    Returns:
        :func:`composite`'s dict (detached) plus "samples" (kept after early termination),
        "candidates" (generated in occupied cells), "evaluated" (of those, with a density
        evaluation), and with ``loss_fn`` "losses" (its terms, detached).
    """
    prof = profiler if profiler is not None else _null_profiler
    R = o.shape[0]
    with prof("marching and early termination"):
        s = march_terminate(field, grid, o, d, step, jitter, early_stop, alpha_min, keep_encoding=loss_fn is not None)
    ray, t, x = s.ray, s.t, s.x
    dirs = d[ray]
    lt = None if light is None else light[ray]
    normal = None
    if (normals or field.config.normal_input) and len(x):
        with prof("normals"):
            normal = density_normals(field, x, s.sigma, t, step, ray, R, normal_min_weight)
    n_in = normal if field.config.normal_input else None
    sigma, geo = s.sigma, s.geo
    graphs: list[tuple[Tensor, Tensor]] = []  # training: each block's (sigma, rgb) with its autograd graph
    with prof("colour"), torch.set_grad_enabled(loss_fn is not None):
        rgb = x.new_zeros(len(x), 3)
        for c in range(0, len(x), FIELD_CHUNK):
            sl = slice(c, c + FIELD_CHUNK)
            g = geo[sl]
            if loss_fn is not None:  # the MLPs' forward of the gradient pass, done once (not again after the loss)
                sg, g = field.density(x[sl], None if s.enc is None else s.enc[sl])
            col = field.color(g, dirs[sl], None if lt is None else lt[sl], None if n_in is None else n_in[sl])
            if loss_fn is not None:
                graphs.append((sg, col))
            rgb[sl] = col.detach()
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
            with prof("field backward"):
                for (sg, col), c in zip(graphs, range(0, len(x), FIELD_CHUNK)):
                    sl = slice(c, c + FIELD_CHUNK)
                    torch.autograd.backward([sg, col], [sigma_l.grad[sl], rgb_l.grad[sl]])
        graphs.clear()
    if normals:
        nrm = o.new_zeros(R, 3)
        if normal is not None:
            nrm = nrm.index_add(0, ray, out["weights"][:, None] * normal)
        out["normal"] = nrm
    out["samples"] = torch.tensor(len(t))
    out["candidates"] = torch.tensor(s.candidates)
    out["evaluated"] = torch.tensor(s.evaluated)
    return out


@dataclass
class FieldSnapshot:
    """A frozen field with its occupancy grid, rendering any world-unit camera from any thread.

    ``render`` returns what :meth:`studio.nds.snapshot.RenderSnapshot.render` returns, so that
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
    normal_min_weight: float = 0.0
    """``MarchConfig.normal_min_weight`` of the training (0 for fields saved before it)."""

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
                              normals=mode == "normals", normal_min_weight=self.normal_min_weight)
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
