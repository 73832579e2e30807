"""Motion searched without a model: silhouette coherence over the few parameters of a tumble.

Relative to the camera a rigid body spinning at a constant rate moves on a circle: its attitude
is ``R(tau) = exp(tau c^) R0``, three numbers ``c`` (rad per frame, camera axes) for the whole
sequence. The shape is not needed to test such a motion: for the right motion the visual hull of
all silhouettes reprojects onto every silhouette, while a wrong one carves the object away
(Hernandez, Schmitt and Cipolla, "Silhouette coherence for camera calibration under circular
motion", PAMI 29(2), 2007). :func:`coherence` scores a batch of hypothesized camera trajectories
that way on a coarse voxel grid at low resolution (mean Dice over the views between the hull's
reprojection and the silhouette), so thousands of hypotheses cost seconds.

Models (:func:`two_rate_attitudes`, :func:`torque_free_attitudes`). The object frame is a gauge
(rotating the object and every camera together changes no image), so ``R0 = I`` at the reference
view; scale is a gauge too (the object gets bounding radius ~1). A constant-rate spin seen by an
observer that drifts on a great circle without roll is exactly ``R(tau) = exp(tau a^) exp(tau c^)``
(``a``: the observer's rate, camera axes; ``c``: the body's spin), and so is the torque-free
precession of an axially symmetric body (``a`` about the angular momentum, ``c`` about the
symmetry axis). A triaxial torque-free body follows Euler's equations: the initial angular
velocity, two inertia ratios and the principal axes at the reference view.

The search (:func:`search_motion`) is global in ``c`` and coarse to fine in time: on a short
window of views the error of a rate grows only with the window, so a lattice over the ball of
plausible rates (half of it: a rate and its depth-reversed twin ``(-cx, -cy, cz)`` give the same
weak-perspective images) is scored on a few views, the best distinct rates are polished by a
compass search on a window twice as long, and so on to the whole sequence, where the observer's
rate ``a`` and the image position of the rotation centre join the polished parameters. Every
fourth view is held out of all of it; :func:`heldout_coherence` then measures how well the hull
of the other views predicts those silhouettes from the neighbours' cameras: a confidence that a
wrong trajectory cannot earn, unlike a low Dice loss of a fitted model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import torch
import torch.nn.functional as Fnn
from torch import Tensor

from studio.data.motion import torque_free_rotation
from studio.poses.rotations import geodesic_deg, so3_exp
from studio.poses.silhouettes import resize_masks

__all__ = [
    "CoherenceGrid",
    "MotionHypothesis",
    "MotionSearchConfig",
    "coherence",
    "heldout_coherence",
    "search_motion",
    "spin_attitudes",
    "torque_free_attitudes",
    "two_rate_attitudes",
]


@dataclass
class MotionSearchConfig:
    """The model-free motion search and how :func:`~studio.poses.pipeline.recover_poses` uses it."""

    paths: Literal["both", "motion", "candidates"] = "both"
    """Which recoveries run: the motion search, the per-view candidates of a fitted model, or both
    (the one whose held-out silhouettes are better predicted goes on to the model refits)."""
    resolution: int = 32
    """Image height of the search (pixels)."""
    grid: int = 28
    """Voxels per axis of the search's hull (a cube of side 2.3 bounding radii)."""
    max_rate_deg: float = 30.0
    """Fastest spin searched, degrees per frame (faster tumbles alias at any frame rate we meet)."""
    first_window: int = 9
    """Views (consecutive frames) of the first, global stage."""
    first_grid: int = 20
    """Voxels per axis of the first stage (many hypotheses, errors of several degrees anyway)."""
    first_spacing_deg: float = 2.0
    """Lattice spacing of the rates of the first stage, degrees per frame; halved with every
    doubling of the window (the error at the window's ends stays ~ window x spacing / 2)."""
    keep: int = 24
    """Distinct rates kept after the first stage (halved at every later stage, at least 4)."""
    max_views: int = 30
    """Views that score one hypothesis at most (spread evenly over the window)."""
    carve_dilation_px: int = 1
    """Carving tolerance around the masks, pixels of the search resolution."""
    hypotheses: int = 2
    """Distinct motions handed to the refinement."""
    heldout_every: int = 4
    """Every this many views one is held out of the search (its score is the confidence)."""
    evidence_resolution: int = 64
    """Image height of :func:`heldout_coherence` when the two recoveries are compared."""
    evidence_grid: int = 56
    """Voxels per axis of that comparison."""
    torque_free: bool = True
    """Also polish a torque-free (Euler's equations) model from the best spin; kept where it
    predicts the held-out views better."""


# ================================================================================ motion models
def spin_attitudes(
    w: Tensor,  # [..., 3] rotation per frame (rad), camera axes
    tau: Tensor,  # [N] frame offsets from the reference view
) -> Tensor:
    """[..., N, 3, 3] ``exp(tau w^)``: a constant-rate spin relative to the camera."""
    return so3_exp(tau[:, None].to(w) * w[..., None, :])


def two_rate_attitudes(
    a: Tensor,  # [..., 3] observer (or precession) rate, camera axes
    c: Tensor,  # [..., 3] body spin rate, in the body axes of the reference view
    tau: Tensor,  # [N]
) -> Tensor:
    """[..., N, 3, 3] ``exp(tau a^) exp(tau c^)`` (see the module docstring)."""
    return spin_attitudes(a, tau) @ spin_attitudes(c, tau)


def torque_free_attitudes(
    R0: np.ndarray,  # [..., 3, 3] R_camera_body at the reference view
    w_body: np.ndarray,  # [..., 3] body angular velocity there (rad per frame)
    ratios: np.ndarray,  # [..., 2] I2 / I1, I3 / I1
    tau: np.ndarray,  # [N] integer frame offsets, ascending, containing 0
    substeps: int = 16,
) -> np.ndarray:
    """[..., N, 3, 3] R_camera_body of a torque-free body (camera frame taken as inertial).

    Euler's equations integrated forwards and backwards from the reference view
    (:func:`studio.data.motion.torque_free_rotation`).
    """
    tau = np.asarray(tau, dtype=np.float64)
    inertia = np.concatenate([np.ones_like(np.asarray(ratios)[..., :1]), np.asarray(ratios)], -1)
    fwd, bwd = tau[tau >= 0], tau[tau <= 0][::-1]
    Rf, _ = torque_free_rotation(inertia, w_body, fwd, R0, substeps)
    parts = [Rf]
    if len(bwd) > 1:
        Rb, _ = torque_free_rotation(inertia, w_body, bwd, R0, substeps)
        parts.insert(0, Rb[..., :0:-1, :, :])
    return np.concatenate(parts, -3)


# ================================================================================== coherence
@dataclass
class CoherenceGrid:
    """Silhouettes prepared for coherence at one resolution, and the voxel grid.

    Attributes:
        carve: [N, h * w] bool, the dilated silhouettes (a voxel survives where it projects into
            them). K: [N, 3, 3] at that resolution. size: (h, w).
        points: [P, 3] voxel centres, object frame (a cube of half side ``half`` about 0).
        center_xy: [N, 2] where the rotation centre projects (normalized image coordinates,
            a line in time fitted to the silhouette centroids); depth: its distance, chosen so
            that the object's bounding radius is ~1.
    """

    carve: Tensor
    K: Tensor
    size: tuple[int, int]
    points: Tensor
    center_xy: Tensor
    depth: float
    half: float


def prepare_grid(masks: Tensor, K: Tensor, resolution: int, grid: int, dilation_px: int, half: float = 1.15) -> CoherenceGrid:
    """Low-resolution carving masks, the rotation centre's image track, the depth gauge, the grid."""
    N, H, W = masks.shape
    m, Kr, size = resize_masks(masks.float(), K.float(), resolution)
    carve = m > 0  # any coverage: a thin plate edge-on must not carve itself away
    if dilation_px > 0:
        k = 2 * dilation_px + 1
        carve = Fnn.max_pool2d(carve.float()[:, None], k, 1, dilation_px)[:, 0] > 0
    # silhouette centroids (normalized coordinates, full resolution), a line in time
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    area = masks.flatten(1).sum(1).clamp(min=1)
    xn = (u[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    yn = (v[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    cx = (masks * xn).flatten(1).sum(1) / area
    cy = (masks * yn).flatten(1).sum(1) / area
    tt = torch.arange(N, dtype=torch.float32) - (N - 1) / 2
    A = torch.stack([torch.ones(N), tt], -1)
    coef = torch.linalg.lstsq(A, torch.stack([cx, cy], -1)).solution  # [2, 2]
    center_xy = A @ coef
    # the object's angular radius about that track: its bounding radius is 1 at depth 1 / rho
    r2 = (xn - center_xy[:, 0, None, None]) ** 2 + (yn - center_xy[:, 1, None, None]) ** 2
    rho = float(torch.where(masks > 0.5, r2, torch.zeros_like(r2)).flatten(1).max(1).values.sqrt().max())
    depth = 1.0 / max(rho, 1e-6)
    g = (torch.arange(grid, dtype=torch.float32) + 0.5) / grid * 2 * half - half
    pts = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[pts.norm(dim=-1) <= half * 1.0]  # the bounding ball with a margin
    return CoherenceGrid(carve.flatten(1), Kr, size, pts, center_xy, depth, half)


def _project(points: Tensor, R: Tensor, t: Tensor, K: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Pixel index [B, n, P] (clamped) and in-image flag of voxel centres in every camera."""
    h, w = size
    X = torch.einsum("bnij,pj->bnpi", R, points) + t[:, :, None, :]
    z = X[..., 2].clamp(min=1e-6)
    u = torch.round(K[None, :, 0, 0, None] * X[..., 0] / z + K[None, :, 0, 2, None])
    v = torch.round(K[None, :, 1, 1, None] * X[..., 1] / z + K[None, :, 1, 2, None])
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (X[..., 2] > 1e-6)
    pix = (v.clamp(0, h - 1) * w + u.clamp(0, w - 1)).long()
    return pix, ok


def coherence(
    G: CoherenceGrid,
    R: Tensor,  # [B, n, 3, 3] cameras of the views in ``views`` (object frame -> camera)
    t: Tensor,  # [B, n, 3]
    views: Tensor,  # [n] indices of those views in the sequence
    carving: Tensor | None = None,  # [n] bool: views that carve (default: all of them)
    outliers: int = 0,
    chunk: int = 8,
) -> Tensor:
    """[B, n] Dice between each view's silhouette and the reprojection of the hull of the carving views.

    Voxel centres survive where they project into the dilated silhouettes of all carving views
    but ``outliers``; the survivors are splatted into every view (one pixel each, closed by a
    3x3 max filter, the silhouettes likewise) and compared. Views that do not carve are
    predictions: their score is the held-out evidence.
    """
    B, n = R.shape[:2]
    assert R.shape == (B, n, 3, 3) and t.shape == (B, n, 3) and views.shape == (n,), (R.shape, t.shape, views.shape)
    carving = torch.ones(n, dtype=torch.bool) if carving is None else carving
    h, w = G.size
    target = G.carve[views].float()  # [n, hw]
    target = Fnn.max_pool2d(target.reshape(n, 1, h, w), 3, 1, 1).reshape(n, -1)
    K = G.K[views]
    need = int(carving.sum()) - outliers
    out = []
    for b0 in range(0, B, chunk):
        Rb, tb = R[b0 : b0 + chunk].float(), t[b0 : b0 + chunk].float()
        pix, ok = _project(G.points, Rb, tb, K, G.size)
        inside = torch.gather(G.carve[views][None].expand(len(Rb), -1, -1), 2, pix) & ok  # [b, n, P]
        occ = inside[:, carving].sum(1) >= need  # [b, P]
        splat = torch.zeros(len(Rb), n, h * w)
        splat.scatter_add_(2, pix, (occ[:, None, :] & ok).float())
        proj = Fnn.max_pool2d((splat > 0).float().reshape(-1, 1, h, w), 3, 1, 1).reshape(len(Rb), n, -1)
        inter = (proj * target[None]).sum(-1)
        out.append(2 * inter / (proj.sum(-1) + target.sum(-1)[None]).clamp(min=1))
    return torch.cat(out)


def _neighbour_prediction(R: np.ndarray, t: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cameras of the held-out views from their nearest kept neighbours (slerp / lerp, or extrapolation)."""
    from scipy.spatial.transform import Rotation, Slerp

    keep = np.nonzero(~held)[0]
    Rp, tp = R.copy(), t.copy()
    rots = Rotation.from_matrix(R[keep])
    sl = Slerp(keep.astype(np.float64), rots)
    for i in np.nonzero(held)[0]:
        if keep[0] < i < keep[-1]:
            Rp[i] = sl([float(i)]).as_matrix()[0]
            j = np.searchsorted(keep, i)
            a, b = keep[j - 1], keep[j]
            tp[i] = t[a] + (i - a) / (b - a) * (t[b] - t[a])
        else:  # extrapolate at constant velocity from the two nearest kept views
            a, b = (keep[0], keep[1]) if i < keep[0] else (keep[-2], keep[-1])
            rel = Rotation.from_matrix(R[b] @ R[a].T).as_rotvec() / (b - a)
            Rp[i] = Rotation.from_rotvec(rel * (i - b)).as_matrix() @ R[b]
            tp[i] = t[b] + (i - b) / (b - a) * (t[b] - t[a])
    return Rp, tp


def heldout_views(n: int, every: int) -> np.ndarray:
    """[n] bool: every ``every``-th view, never the first or the last (they cannot be interpolated)."""
    held = np.zeros(n, dtype=bool)
    if every >= 2 and n >= 2 * every:
        held[every // 2 :: every] = True
        held[0] = held[-1] = False
    return held


def heldout_coherence(
    masks: Tensor, K: Tensor, R: np.ndarray | Tensor, t: np.ndarray | Tensor, resolution: int = 64, grid: int = 56,
    every: int = 4, half: float = 1.35,
) -> dict:
    """How well a trajectory predicts silhouettes that did not shape its hull.

    The hull is carved by all views but every ``every``-th; the held-out views' cameras are
    predicted from their neighbours (slerp), not taken from the trajectory, so a trajectory
    fitted view by view gains nothing from having fitted them. Cameras in any frame whose object
    lies within ``half`` of the origin (the pipeline's frames have bounding radius ~1).

    Returns:
        ``{"heldout": mean Dice of the held-out views, "fit": mean Dice of the carving views,
        "views": [the held-out indices]}``.
    """
    R = np.asarray(R.detach() if isinstance(R, Tensor) else R, dtype=np.float64)
    t = np.asarray(t.detach() if isinstance(t, Tensor) else t, dtype=np.float64)
    N = len(R)
    held = heldout_views(N, every)
    G = prepare_grid(masks, K, resolution, grid, 1, half)
    Rp, tp = _neighbour_prediction(R, t, held) if held.any() else (R, t)
    d = coherence(G, torch.tensor(Rp[None], dtype=torch.float32), torch.tensor(tp[None], dtype=torch.float32),
                  torch.arange(N), torch.tensor(~held), outliers=max(1, N // 30))[0]
    return {"heldout": float(d[torch.tensor(held)].mean()) if held.any() else float("nan"),
            "fit": float(d[torch.tensor(~held)].mean()), "views": np.nonzero(held)[0].tolist()}


# ===================================================================================== search
@dataclass
class MotionHypothesis:
    """A motion found by the search, as per-view cameras (object frame: bounding radius ~1).

    Attributes:
        R, t: [N, 3, 3], [N, 3]. model: "two-rate" or "torque-free". params: its parameters
        (JSON-ready). score: mean coherence of the searched views; heldout: of the held-out ones.
    """

    R: np.ndarray
    t: np.ndarray
    model: str
    params: dict
    score: float
    heldout: float


class _Problem:
    """The two-rate model's parameters ``theta = [c (3), a (3), dx, dy]`` -> cameras and scores."""

    def __init__(self, G: CoherenceGrid, n: int, ref: int, held: np.ndarray, max_views: int) -> None:
        self.G, self.n, self.ref, self.held, self.max_views = G, n, ref, held, max_views
        self.tau = torch.arange(n, dtype=torch.float32) - ref
        # every hypothesis puts the reference view at R = I: voxels outside its cone (with 2 px
        # to spare for the centre offsets) are carved by all of them
        h, w = G.size
        ref_mask = Fnn.max_pool2d(G.carve[ref].float().reshape(1, 1, h, w), 5, 1, 2).reshape(1, -1) > 0
        t_ref = G.depth * torch.cat([G.center_xy[ref], torch.ones(1)])
        pix, ok = _project(G.points, torch.eye(3)[None, None], t_ref[None, None], G.K[ref : ref + 1], G.size)
        keep = (ref_mask[0][pix[0, 0]] & ok[0, 0])
        self.G = CoherenceGrid(G.carve, G.K, G.size, G.points[keep], G.center_xy, G.depth, G.half)

    def views(self, window: int) -> Tensor:
        lo, hi = max(0, self.ref - window // 2), min(self.n, self.ref + (window + 1) // 2)
        idx = np.array([i for i in range(lo, hi) if not self.held[i]])
        if len(idx) > self.max_views:
            idx = idx[np.round(np.linspace(0, len(idx) - 1, self.max_views)).astype(int)]
        return torch.tensor(idx, dtype=torch.long)

    def cameras(self, theta: Tensor, views: Tensor) -> tuple[Tensor, Tensor]:
        R = two_rate_attitudes(theta[:, 3:6], theta[:, :3], self.tau[views])
        xy = self.G.center_xy[views][None] + theta[:, None, 6:8]
        t = self.G.depth * torch.cat([xy, torch.ones_like(xy[..., :1])], -1)
        return R, t

    def score(self, theta: Tensor, views: Tensor) -> Tensor:
        R, t = self.cameras(theta, views)
        return coherence(self.G, R, t, views).mean(1)


def _lattice(radius: float, spacing: float) -> Tensor:
    """Rates on a cubic lattice in the ball of ``radius``, half-space ``x >= 0`` (Necker twins)."""
    k = math.floor(radius / spacing)
    g = torch.arange(-k, k + 1, dtype=torch.float32) * spacing
    c = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return c[(c.norm(dim=-1) <= radius) & (c[:, 0] >= 0)]


def _distinct(theta: Tensor, score: Tensor, k: int, min_dist: float) -> tuple[Tensor, Tensor]:
    order = torch.argsort(score, descending=True)
    kept: list[int] = []
    for i in order.tolist():
        if all(float((theta[i, :3] - theta[j, :3]).norm()) > min_dist for j in kept):
            kept.append(i)
            if len(kept) == k:
                break
    idx = torch.tensor(kept)
    return theta[idx], score[idx]


def _compass(fn: Callable[[Tensor], Tensor], theta: Tensor, score: Tensor, steps: Tensor, iters: int) -> tuple[Tensor, Tensor]:
    """Pattern search of every row of ``theta`` [K, D]: try +-step along each active axis, move to
    the best, halve the steps of rows that did not move."""
    K, D = theta.shape
    active = torch.nonzero(steps > 0)[:, 0]
    scale = torch.ones(K)
    for _ in range(iters):
        moves = torch.zeros(2 * len(active), D)
        for j, d in enumerate(active.tolist()):
            moves[2 * j, d], moves[2 * j + 1, d] = steps[d], -steps[d]
        cand = theta[:, None, :] + scale[:, None, None] * moves[None]  # [K, M, D]
        s = fn(cand.reshape(-1, D)).reshape(K, -1)
        best, arg = s.max(1)
        better = best > score + 1e-6
        theta = torch.where(better[:, None], cand[torch.arange(K), arg], theta)
        score = torch.where(better, best, score)
        scale = torch.where(better, scale, scale * 0.5)
    return theta, score


def search_motion(
    masks: Tensor, K: Tensor, cfg: MotionSearchConfig | None = None, log: Callable[[str], None] = lambda m: None
) -> list[MotionHypothesis]:
    """Global coarse search of the motion by silhouette coherence (see the module docstring).

    Args:
        masks: [N, H, W] silhouettes in time order; K: [N, 3, 3] at their resolution.

    Returns:
        Up to ``cfg.hypotheses`` distinct motions, best (searched views' coherence) first, each
        with per-view cameras for the joint refinement.
    """
    cfg = cfg or MotionSearchConfig()
    t_start = time.perf_counter()
    N = masks.shape[0]
    G = prepare_grid(masks, K, cfg.resolution, cfg.grid, cfg.carve_dilation_px)
    held = heldout_views(N, cfg.heldout_every)
    ref = N // 2
    if held[ref]:
        held[ref], held[ref + 1] = False, True
    P1 = _Problem(prepare_grid(masks, K, cfg.resolution, cfg.first_grid, cfg.carve_dilation_px), N, ref, held, cfg.max_views)
    P = _Problem(G, N, ref, held, cfg.max_views)

    # stage 1: every rate of the lattice on a short window
    window, spacing = min(cfg.first_window, N), math.radians(cfg.first_spacing_deg)
    c = _lattice(math.radians(cfg.max_rate_deg), spacing)
    theta = torch.cat([c, torch.zeros(len(c), 5)], 1)
    views = P1.views(window)
    score = torch.cat([P1.score(theta[i : i + 256], views) for i in range(0, len(theta), 256)])
    theta, score = _distinct(theta, score, cfg.keep, 1.5 * spacing)
    log(f"motion search: {len(c)} spin rates on {len(views)} views ({window} frames) at "
        f"{G.size[1]}x{G.size[0]}, {len(P1.G.points)} voxels: best coherence {float(score[0]):.3f} "
        f"({time.perf_counter() - t_start:.1f} s)")
    keep = cfg.keep
    px = 1.0 / float(G.K[:, 1, 1].mean())  # one search pixel, normalized image units
    while window < N:
        window, spacing, keep = min(2 * window, N), spacing / 2, max(4, keep // 2)
        views = P.views(window)
        full = window >= N
        steps = torch.tensor([spacing] * 3 + [spacing / 2 if full else 0.0] * 3 + [0.5 * px if full else 0.0] * 2)
        score = P.score(theta, views)
        theta, score = _compass(lambda th, v=views: P.score(th, v), theta, score, steps, 4 if full else 3)
        theta, score = _distinct(theta, score, keep, 0.75 * spacing)
        log(f"motion search: window {window} frames ({len(views)} views), step {math.degrees(spacing):.2f} deg/frame: "
            f"best coherence {float(score[0]):.3f} at {math.degrees(float(theta[0, :3].norm())):.2f} deg/frame "
            f"({time.perf_counter() - t_start:.1f} s)")
    # finish the best few with smaller steps on every searched view
    views = P.views(N)
    steps = torch.tensor([spacing / 2] * 3 + [spacing / 4] * 3 + [0.25 * px] * 2)
    theta, score = _compass(lambda th: P.score(th, views), theta[: 2 * cfg.hypotheses], score[: 2 * cfg.hypotheses], steps, 6)

    all_views = torch.arange(N)
    out: list[MotionHypothesis] = []
    for i in torch.argsort(score, descending=True).tolist():
        R, t = P.cameras(theta[i : i + 1], all_views)
        R, t = R[0].double().numpy(), t[0].double().numpy()
        if any(geodesic_deg(R, o.R).mean() < 10 for o in out):
            continue
        ho = _heldout_score(G, R, t, held)
        th = theta[i].double().numpy()
        params = {"spin_rad_per_frame": th[:3].tolist(), "observer_rad_per_frame": th[3:6].tolist(),
                  "center_offset": th[6:8].tolist(), "reference_view": ref, "depth": G.depth,
                  "spin_deg_per_frame": math.degrees(float(np.linalg.norm(th[:3])))}
        out.append(MotionHypothesis(R, t, "two-rate", params, float(score[i]), ho))
        if len(out) == cfg.hypotheses:
            break
    if cfg.torque_free and out:
        tf = _torque_free_polish(G, out[0], held, P.views(N), ref, log)
        if tf is not None and tf.heldout > out[0].heldout + 0.002:
            out.insert(0, tf)
            out = out[: cfg.hypotheses]
    for h in out:
        log(f"motion search: {h.model} {h.params.get('spin_deg_per_frame', 0):.2f} deg/frame, coherence "
            f"{h.score:.3f}, held-out {h.heldout:.3f}")
    log(f"motion search done in {time.perf_counter() - t_start:.1f} s")
    return out


def _heldout_score(G: CoherenceGrid, R: np.ndarray, t: np.ndarray, held: np.ndarray) -> float:
    """Coherence of the held-out views with the model's own cameras (the hull carved by the others)."""
    if not held.any():
        return float("nan")
    N = len(R)
    d = coherence(G, torch.tensor(R[None], dtype=torch.float32), torch.tensor(t[None], dtype=torch.float32),
                  torch.arange(N), torch.tensor(~held))[0]
    return float(d[torch.tensor(held)].mean())


def _torque_free_polish(G: CoherenceGrid, h: MotionHypothesis, held: np.ndarray, views: Tensor, ref: int, log) -> MotionHypothesis | None:
    """Euler's equations from the best two-rate motion: principal axes, inertia ratios and the
    initial angular velocity by compass search on the coherence of the searched views.

    Starts: the spin as the angular velocity ``a + c`` at the reference view, principal axes at
    the reference view's axes turned by a few rotations, inertia ratios on a small grid (a
    constant spin about a principal axis is torque-free for any ratios).
    """
    from scipy.spatial.transform import Rotation

    t0 = time.perf_counter()
    N = len(h.R)
    tau = np.arange(N, dtype=np.float64) - ref
    w_cam = np.asarray(h.params["spin_rad_per_frame"]) + np.asarray(h.params["observer_rad_per_frame"])
    off = np.asarray(h.params["center_offset"])
    v = views.numpy()

    def cams(x: np.ndarray, idx: np.ndarray) -> tuple[Tensor, Tensor]:
        """x [B, 10]: rotvec of R0 (3), w_body (3), log ratios (2), centre offset (2)."""
        R0 = Rotation.from_rotvec(x[:, :3]).as_matrix()
        ratios = np.exp(x[:, 6:8])
        Rs = torque_free_attitudes(R0, x[:, 3:6], ratios, tau)[:, idx]
        xy = G.center_xy[idx].double().numpy()[None] + x[:, None, 8:10]
        t = G.depth * np.concatenate([xy, np.ones_like(xy[..., :1])], -1)
        return torch.tensor(Rs, dtype=torch.float32), torch.tensor(t, dtype=torch.float32)

    def fn(x: Tensor) -> Tensor:
        R, t = cams(x.double().numpy(), v)
        return coherence(G, R, t, views).mean(1)

    starts = []
    for R0 in Rotation.from_rotvec(np.concatenate([np.zeros((1, 3)), 0.6 * np.eye(3), -0.6 * np.eye(3)])).as_matrix():
        for lr in ([0.2, 0.4], [-0.2, -0.4]):
            starts.append(np.concatenate([Rotation.from_matrix(R0).as_rotvec(), R0.T @ w_cam, lr, off]))
    x = torch.tensor(np.stack(starts), dtype=torch.float32)
    s = fn(x)
    top = torch.argsort(s, descending=True)[:3]
    rate = float(np.linalg.norm(w_cam))
    px = 1.0 / float(G.K[:, 1, 1].mean())
    steps = torch.tensor([0.1] * 3 + [0.05 * rate] * 3 + [0.1] * 2 + [0.25 * px] * 2)
    x, s = _compass(fn, x[top], s[top], steps, 4)
    b = int(torch.argmax(s))
    R, t = cams(x[b : b + 1].double().numpy(), np.arange(N))
    R, t = R[0].double().numpy(), t[0].double().numpy()
    xb = x[b].double().numpy()
    ho = _heldout_score(G, R, t, held)
    log(f"torque-free polish: coherence {float(s[b]):.3f} (spin {h.score:.3f}), held-out {ho:.3f} (spin {h.heldout:.3f}), "
        f"inertia ratios {np.round(np.exp(xb[6:8]), 3).tolist()} in {time.perf_counter() - t0:.1f} s")
    params = {"principal_axes_rotvec": xb[:3].tolist(), "angular_velocity_body_rad_per_frame": xb[3:6].tolist(),
              "inertia_ratios": np.exp(xb[6:8]).tolist(), "center_offset": xb[8:10].tolist(), "reference_view": ref,
              "spin_deg_per_frame": math.degrees(float(np.linalg.norm(xb[3:6])))}
    return MotionHypothesis(R, t, "torque-free", params, float(s[b]), ho)
