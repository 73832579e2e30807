"""Joint refinement: all cameras at once, coarse to fine, under a constant-velocity prior.

The Dice (or Tversky) loss of every view plus penalties on the second differences of the
rotation increments (log-map) and of the translations (:func:`refine_poses`); optionally with
the model: a box's three side lengths, or per-vertex offsets under a Laplacian penalty.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

import torch
from torch import Tensor

from studio.poses.config import RefineConfig, SmoothConfig
from studio.poses.rotations import so3_log
from studio.poses.silhouettes import (
    SilhouetteRenderer,
    cosine_decay,
    dice_loss,
    pixel_scales,
    resize_masks,
    step_pose,
    tversky_loss,
)

__all__ = ["refine_poses"]


def _trajectory_prior(R: Tensor, t: Tensor, zbar: float) -> tuple[Tensor, Tensor]:
    """Mean squared second differences of the rotation increments (rad^2) and translations (/ depth^2)."""
    if R.shape[0] < 3:
        z = R.new_zeros(())
        return z, z
    w = so3_log(R[1:] @ R[:-1].transpose(1, 2))
    acc_r = (w[1:] - w[:-1]).square().sum(-1).mean()
    acc_t = (t[2:] - 2 * t[1:-1] + t[:-2]).square().sum(-1).mean() / zbar**2
    return acc_r, acc_t


@dataclass
class _Shape:
    """The model's free parameters in a refinement: none, a box's log axis scales [3], or vertex
    offsets [V, 3] (with the mesh's Laplacian and mean edge length for their penalty)."""

    V0: Tensor  # [V, 3] the model's vertices
    log_s: Tensor | None = None
    offs: Tensor | None = None
    topo: object = None  # studio.geometry.MeshTopology (imported only when deforming)
    edge: float = 0.0

    def vertices(self) -> Tensor | None:
        """[V, 3] the model with its parameters applied; None for a fixed model."""
        if self.log_s is not None:
            return self.V0 * torch.exp(self.log_s - self.log_s.mean())
        if self.offs is not None:
            return self.V0 + self.offs
        return None


def _free_shape(renderer: SilhouetteRenderer, shape: str) -> _Shape:
    """The parameters that ``shape`` ("fixed", "scale", "deform") frees on the renderer's model."""
    V0 = renderer.V
    if shape == "scale":
        return _Shape(V0, log_s=torch.zeros(3, requires_grad=True))
    if shape != "deform":
        return _Shape(V0)
    from studio.geometry import MeshTopology, mean_edge_length

    offs = torch.zeros_like(V0, requires_grad=True)
    return _Shape(V0, offs=offs, topo=MeshTopology(renderer.F, V0.shape[0]), edge=float(mean_edge_length(V0, renderer.F)))


def _descend(
    renderer: SilhouetteRenderer, model: _Shape, m: Tensor, Kr: Tensor, size: tuple[int, int], R: Tensor, t: Tensor,
    scales: tuple, zbar: float, cfg: RefineConfig, smooth: SmoothConfig, loss_fn: Callable, gen: torch.Generator,
    progress: Callable[[Tensor, Tensor], None] | None,
) -> tuple[Tensor, Tensor]:
    """One stage's Adam steps (cosine decay) from cameras R [N, 3, 3], t [N, 3] against masks ``m``
    [N, h, w] at ``size``; the pose steps u, w [N, 3] found (the model's parameters move in place)."""
    N = R.shape[0]
    u = torch.zeros(N, 3, requires_grad=True)
    w = torch.zeros(N, 3, requires_grad=True)
    groups = [{"params": [u, w], "lr": cfg.lr_px, "base": cfg.lr_px}]
    if model.log_s is not None:
        groups.append({"params": [model.log_s], "lr": cfg.lr_shape, "base": cfg.lr_shape})
    if model.offs is not None:  # in pixels of the stage, like the cameras
        px = float((zbar / Kr[:, 1, 1]).mean())
        groups.append({"params": [model.offs], "lr": cfg.lr_px * px, "base": cfg.lr_px * px})
    opt = torch.optim.Adam(groups)
    for k in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = cosine_decay(k, cfg.steps, g["base"])
        Rk, tk = step_pose(R, t, u, w, *scales)
        idx = torch.arange(N) if not cfg.batch_views or cfg.batch_views >= N else torch.randperm(N, generator=gen)[: cfg.batch_views]
        loss = loss_fn(renderer(Rk[idx], tk[idx], Kr[idx], size, model.vertices()), m[idx]).mean()
        if smooth.enabled:
            acc_r, acc_t = _trajectory_prior(Rk, tk, zbar)
            loss = loss + smooth.rotation_weight * acc_r + smooth.translation_weight * acc_t
        if model.offs is not None:
            loss = loss + cfg.deform_laplacian * model.topo.laplacian(model.offs).square().sum(-1).mean() / model.edge**2
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if progress is not None and (k + 1) % max(1, cfg.steps // 5) == 0:
            progress(Rk.detach(), tk.detach())
    return u, w


def _settle(
    renderer: SilhouetteRenderer, model: _Shape, m: Tensor, Kr: Tensor, size: tuple[int, int], R: Tensor, t: Tensor,
    u: Tensor, w: Tensor, scales: tuple, zbar: float, loss_fn: Callable,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A stage's end: the cameras R, t stepped by u, w and re-orthonormalized, the per-view loss [N]
    and the mean squared rotation acceleration."""
    N = R.shape[0]
    with torch.no_grad():
        R, t = step_pose(R, t, u, w, *scales)
        # re-orthonormalize (exp keeps R a rotation up to round-off that accumulates over stages)
        U, _, Vh = torch.linalg.svd(R)
        R = U @ Vh
        V = model.vertices()
        dice = torch.cat([loss_fn(renderer(R[i : i + 16], t[i : i + 16], Kr[i : i + 16], size, V), m[i : i + 16])
                          for i in range(0, N, 16)])
        acc_r, _ = _trajectory_prior(R, t, zbar)
    return R, t, dice, acc_r


def refine_poses(
    renderer: SilhouetteRenderer,
    masks: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    cfg: RefineConfig,
    smooth: SmoothConfig,
    resolutions: Sequence[int],
    shape: Literal["fixed", "scale", "deform"] = "fixed",
    fp_weight: float = 0.5,
    seed: int = 0,
    log: Callable[[str], None] = lambda m: None,
    progress: Callable[[Tensor, Tensor], None] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """All cameras at once: silhouette loss + constant-velocity prior, coarse to fine.

    ``progress(R, t)``, when given, sees the current cameras (model frame) a few times per stage.

    Args:
        renderer: the model.
        masks: [N, H, W] full-resolution silhouettes; K: [N, 3, 3] at that resolution.
        R, t: [N, 3, 3], [N, 3] initial cameras (model frame).
        resolutions: image heights of the stages.
        shape: keep the model (``fixed``), fit its three axis scales (``scale``: a box's side
            lengths) or per-vertex offsets (``deform``, with a Laplacian penalty on the offsets,
            so the rest shape is the model's and sharp plates stay sharp).
        fp_weight: Tversky weight of false-positive pixels (0.5: the Dice loss). A visual hull
            is a superset of the object, thickest where no view saw it edge-on: a lower weight
            stops that excess from pulling the cameras.

    Returns:
        R, t, the per-view loss [N] at the last stage, and the fitted vertices [V, 3] (None
        when ``shape="fixed"``).
    """
    N = R.shape[0]
    R, t = R.detach().float().clone(), t.detach().float().clone()
    gen = torch.Generator().manual_seed(seed)
    model = _free_shape(renderer, shape)
    loss_fn = dice_loss if fp_weight == 0.5 else (lambda p, g: tversky_loss(p, g, fp_weight))
    dice = torch.ones(N)
    for res in resolutions:
        m, Kr, size = resize_masks(masks, K, res)
        scales = pixel_scales(Kr, t, renderer.radius)  # rho, s_xy, s_z
        zbar = float(t[:, 2].mean())
        t0 = time.perf_counter()
        u, w = _descend(renderer, model, m, Kr, size, R, t, scales, zbar, cfg, smooth, loss_fn, gen, progress)
        R, t, dice, acc_r = _settle(renderer, model, m, Kr, size, R, t, u, w, scales, zbar, loss_fn)
        log(f"refine at {size[1]}x{size[0]}{'' if shape == 'fixed' else ' (' + shape + ')'}: "
            f"{'Dice' if fp_weight == 0.5 else 'Tversky'} loss {float(dice.mean()):.4f}, rotation acceleration "
            f"{math.degrees(math.sqrt(float(acc_r))):.2f} deg rms, {cfg.steps} steps in {time.perf_counter() - t0:.1f} s")
    V = model.vertices()
    return R, t, dice, None if V is None else V.detach()
