"""Coarse search: multi-start Dice fits of every view on its own, at low resolution.

Per view, ``starts`` rotations spread uniformly over SO(3) (super-Fibonacci), each placed on
the true silhouette's centroid and area, then a few Adam steps on the Dice loss. The best few
distinct minima per view (:class:`Candidates`) go on to the smooth selection
(:mod:`studio.poses.selection`): a symmetric model has several.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from studio.poses.config import SearchConfig
from studio.poses.rotations import geodesic_deg, super_fibonacci
from studio.poses.silhouettes import (
    SilhouetteRenderer,
    cosine_decay,
    dice_loss,
    mask_stats,
    pixel_scales,
    place_model,
    resize_masks,
    step_pose,
)

__all__ = ["Candidates", "coarse_search"]


@dataclass
class Candidates:
    """The best distinct local minima of the coarse search, per view.

    Attributes:
        R: [N, C, 3, 3] rotations (model -> camera), t: [N, C, 3], loss: [N, C] Dice at the
            search resolution (``inf`` pads views with fewer than C candidates).
    """

    R: np.ndarray
    t: np.ndarray
    loss: np.ndarray


def coarse_search(
    renderer: SilhouetteRenderer,
    masks: Tensor,
    K: Tensor,
    cfg: SearchConfig,
    log: Callable[[str], None] = lambda m: None,
    seed: int = 0,
) -> Candidates:
    """Multi-start Dice fits of every view at low resolution.

    Args:
        renderer: the model.
        masks: [N, H, W] true silhouettes (any resolution; resampled to ``cfg.resolution``).
        K: [N, 3, 3] intrinsics at the masks' resolution.

    Returns:
        The ``cfg.keep`` best distinct minima per view (sorted by Dice).
    """
    m, Kc, size = resize_masks(masks, K, cfg.resolution)
    N, S = m.shape[0], cfg.starts
    grid = torch.tensor(super_fibonacci(S), dtype=torch.float32)
    # a different random offset per view: starts that do not move (no overlap, no gradient)
    # must not sit at the same rotation in every view, or they look like a still trajectory
    from scipy.spatial.transform import Rotation

    offsets = torch.tensor(Rotation.random(N, random_state=seed).as_matrix(), dtype=torch.float32)
    xy, area = mask_stats(m, Kc)
    C = cfg.keep
    outR = np.tile(np.eye(3), (N, C, 1, 1))
    outt = np.zeros((N, C, 3))
    outl = np.full((N, C), np.inf)
    t0 = time.perf_counter()
    for v0 in range(0, N, cfg.views_per_batch):
        views = list(range(v0, min(N, v0 + cfg.views_per_batch)))
        vi = torch.tensor(views).repeat_interleave(S)
        R0 = (grid[None] @ offsets[views][:, None]).reshape(-1, 3, 3)
        Kb, mb = Kc[vi], m[vi]
        t_init = place_model(renderer, R0, Kb, xy[vi], area[vi], size)
        rho, s_xy, s_z = pixel_scales(Kb, t_init, renderer.radius)
        u = torch.zeros(len(vi), 3, requires_grad=True)
        w = torch.zeros(len(vi), 3, requires_grad=True)
        opt = torch.optim.Adam([u, w], lr=cfg.lr_px)
        for k in range(cfg.steps):
            for g in opt.param_groups:
                g["lr"] = cosine_decay(k, cfg.steps, cfg.lr_px)
            R, t = step_pose(R0, t_init, u, w, rho, s_xy, s_z)
            loss = dice_loss(renderer(R, t, Kb, size), mb)
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()
            opt.step()
        with torch.no_grad():
            R, t = step_pose(R0, t_init, u, w, rho, s_xy, s_z)
            loss = dice_loss(renderer(R, t, Kb, size), mb)
        R, t, loss = R.double().numpy(), t.double().numpy(), loss.double().numpy()
        for j, view in enumerate(views):
            sl = slice(j * S, (j + 1) * S)
            order = np.argsort(loss[sl])
            kept: list[int] = []
            best = loss[sl][order[0]]
            for o in order:
                if len(kept) == C or loss[sl][o] > best + max(0.02, cfg.max_excess * best):
                    break
                if all(geodesic_deg(R[sl][o], R[sl][k]) > cfg.min_separation_deg for k in kept):
                    kept.append(int(o))
            for c, o in enumerate(kept):
                outR[view, c], outt[view, c], outl[view, c] = R[sl][o], t[sl][o], loss[sl][o]
    log(f"coarse search: {N} views x {S} starts x {cfg.steps} steps at {size[1]}x{size[0]} in "
        f"{time.perf_counter() - t0:.1f} s; best Dice loss mean {np.mean(outl[:, 0]):.3f}")
    return Candidates(outR, outt, outl)
