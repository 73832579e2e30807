"""Shader polish: after the last NDS iteration, the shader alone on the frozen final mesh.

NDS trains the shader on one view per iteration, at the step size of the whole run, and keeps
its last iterate: a noisy shader that underfits even its training views, whose held-out PSNR
moves from one iteration to the next with the views it saw last. The polish caches the G-buffer samples (position, normal, view direction, light, true
colour) of every training view once, then trains the shader on batches drawn across all views
with a step size that decays to zero (cosine): no rasterization, less gradient noise, a
converged end. The mesh is not touched. Not part of NDS; ``PolishConfig.steps = 0`` turns it off.

Its length is ``steps``, or with ``epochs`` > 0 that many passes over the cached samples.
What it buys, measured: README, "Performance" (the lever table).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.geometry import vertex_normals
from studio.render import interpolate_packed, rasterize


@dataclass(frozen=True)
class PolishConfig:
    """Shader polish after the last iteration (not in NDS; see ``studio/nds/polish.py``)."""

    steps: int = 1000
    """Shader steps on the frozen final mesh (0: keep NDS's last-iterate shader); with
    ``epochs`` > 0 the count follows from the samples instead."""
    lr: float = 1e-3
    """Initial Adam step size; it decays to 0 over the steps (half a cosine)."""
    batch: int = 16384
    """Samples per step, drawn across all training views."""
    max_samples: int = 4_000_000
    """Most G-buffer samples cached (a random subset beyond; ~60 bytes each)."""
    epochs: float = 0.0
    """When > 0, the polish's length in passes over the cached samples instead of ``steps``:
    ``ceil(epochs * samples / batch)`` steps, fixed once the samples are cached. A polish sized
    by the data: a 50-view 256x256 satellite (0.25M samples) needs far fewer steps than DTU at
    400x300 (1.7M), which ``steps`` alone would give both (``steps`` still says whether there is
    a polish at all: 0 turns it off)."""
    loss: Literal["l1", "l2"] = "l2"
    """Colour loss of the polish: "l2" (mean squared error) fits the conditional mean that PSNR
    scores; "l1" is the NDS training loss. dtu_scan65_400, same pre-polish state, 1000 steps:
    held-out PSNR 24.88 (l1) / 25.38 (l2), SSIM 0.900 / 0.893."""


@torch.no_grad()
def gbuffer_samples(
    vertices: Tensor,  # [V, 3] normalized space
    faces: Tensor,  # [F, 3]
    cameras: Cameras,  # N cameras, normalized space
    images: Tensor,  # [N, H, W, 3] true colours
    masks: Tensor,  # [N, H, W] true masks
    near: Tensor,  # [N]
    far: Tensor,  # [N]
    light_dirs: Tensor | None = None,  # [N, 3] unit, world axes
    cull_backfaces: bool = True,
    max_samples: int = 4_000_000,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """What the shader sees and should output at every pixel covered by both the mesh and the
    true mask, over all views: {"position", "normal" (interpolated vertex normal, not
    renormalized, as in training), "view_dir", "color", and "light_dir" with lights}, each
    [S, 3] on the vertices' device, and "view", "pixel" ([S] int64: view index, row-major
    pixel index y * W + x) saying where each sample came from."""
    N, H, W = masks.shape
    vn = vertex_normals(vertices, faces)
    attrs = torch.cat([vertices, vn], -1)
    keys = ("position", "normal", "view_dir", "color", "view", "pixel") + (("light_dir",) if light_dirs is not None else ())
    out: dict[str, list[Tensor]] = {k: [] for k in keys}
    for i in range(N):
        cam = cameras[i : i + 1]
        frags = rasterize(cam.project_clip(vertices, near[i : i + 1], far[i : i + 1]), faces, (H, W), cull_backfaces=cull_backfaces)
        if not len(frags.pix):
            continue
        keep = (masks[i].reshape(-1)[frags.pix] > 0.5).nonzero()[:, 0]
        if not len(keep):
            continue
        g = interpolate_packed(attrs, frags, faces)[keep]
        out["position"].append(g[:, :3])
        out["normal"].append(g[:, 3:])
        out["view_dir"].append(torch.nn.functional.normalize(cam.centers[0] - g[:, :3], dim=-1))
        out["color"].append(images[i].reshape(-1, 3)[frags.pix[keep]])
        out["view"].append(torch.full((len(keep),), i, dtype=torch.int64, device=keep.device))
        out["pixel"].append(frags.pix[keep] % (H * W))
        if light_dirs is not None:
            out["light_dir"].append(light_dirs[i].expand(len(keep), 3))
    dev = vertices.device
    res = {k: torch.cat(v) if v else (torch.zeros(0, dtype=torch.int64, device=dev) if k in ("view", "pixel") else
                                      torch.zeros(0, 3, device=dev)) for k, v in out.items()}
    S = res["position"].shape[0]
    if S > max_samples:
        pick = torch.randperm(S, generator=generator)[:max_samples].to(dev)
        res = {k: v[pick] for k, v in res.items()}
    return res


def polish_step_count(config: PolishConfig, samples: int) -> int:
    """Steps of a polish over ``samples`` cached samples: ``steps``, or ``ceil(epochs * samples /
    batch)`` when ``epochs`` > 0; 0 when ``steps`` is 0 (no polish)."""
    if config.steps <= 0:
        return 0
    if config.epochs > 0:
        return max(1, math.ceil(config.epochs * samples / max(1, config.batch)))
    return int(config.steps)


def cosine_lr(lr: float, step: int, steps: int) -> float:
    """Step size of polish step ``step`` (1-based) of ``steps``: lr at the start, 0 at the end."""
    return lr * 0.5 * (1.0 + math.cos(math.pi * min(step, steps) / max(steps, 1)))
