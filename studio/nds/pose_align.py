"""Test-time camera alignment: a held-out view's camera fitted to its photo through the frozen model.

A reconstruction from recovered cameras (COLMAP, the silhouette solver) lives in their frame:
its held-out cameras carry the recovery's error (DTU 65 from COLMAP: 0.36 deg, several pixels),
so a held-out PSNR with them scores the camera error as much as the reconstruction. Methods that
recover or refine cameras (BARF, NeRF--, NoPe-NeRF, CF-3DGS) therefore score held-out views
after a *test-time pose optimization*: the model frozen, each held-out camera alone optimized so
that the render matches the photo. :func:`align_camera` does that for a mesh + neural shader
(:class:`~studio.nds.snapshot.RenderSnapshot`): a 6-DOF correction that turns the object about its
own centre (the normalized origin) and shifts it, ``R' = Exp(w) R``, ``t' = t + tau``
(:func:`about_object`), optimized by Adam on the antialiased
silhouette's squared error and the shaded pixels' squared error, coarse to fine (half resolution
first). Turning about the object's centre rather than the camera's keeps the six parameters
apart: a turn about the camera's centre and a sideways shift move a distant object's image
alike, and Adam crawls along that valley (measured: 1.27 px -> 0.21 px about the camera, see the
test). Only the camera moves: no appearance or geometry is fitted to the held-out photo.

Used by ``studio evaluate --align-poses`` (the ``*_aligned`` keys of ``metrics.json``) and
``benchmarks/poses_colmap.py --align``; score calibrated and recovered runs with the same
protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as Fnn
from torch import Tensor

from studio.cameras import Cameras
from studio.geometry import vertex_normals
from studio.nds.camera_refine import to_world
from studio.nds.shader import shade
from studio.nds.snapshot import RenderSnapshot
from studio.normalization import HEADLIGHT
from studio.poses.rotations import geodesic_deg, so3_exp
from studio.render import antialias, face_neighbors, rasterize

__all__ = ["AlignConfig", "about_object", "align_camera", "camera_change"]


@dataclass(frozen=True)
class AlignConfig:
    """Settings of the test-time camera alignment (:func:`align_camera`)."""

    steps: int = 120
    """Adam steps in all (the first ``coarse_fraction`` of them at half resolution)."""
    coarse_fraction: float = 0.5
    """Fraction of the steps at half resolution (a wider basin for errors of several pixels)."""
    lr: float = 2e-3
    """Adam's learning rate (radians, normalized units), cosine-decayed to a tenth."""
    mask_weight: float = 2.0
    """Weight of the silhouette's squared error (the training objective's mask weight)."""
    pixel_fraction: float = 0.5
    """Fraction of the covered pixels inside the true mask shaded per step, drawn at random."""
    seed: int = 0


def about_object(cam: Cameras, delta: Tensor) -> Cameras:
    """Cameras with corrections ``delta`` [N, 6] (w, tau) that turn the world about its origin
    (in camera axes) and shift it: ``x_cam' = Exp(w) R x + t + tau``. Differentiable in ``delta``."""
    assert delta.shape == (len(cam), 6), (delta.shape, len(cam))
    return Cameras(cam.K, so3_exp(delta[:, :3].to(cam.R.dtype)) @ cam.R, cam.t + delta[:, 3:].to(cam.t.dtype), cam.width, cam.height)


def _pyramid_level(cam: Cameras, image: Tensor, mask: Tensor, factor: int) -> tuple[Cameras, Tensor, Tensor]:
    """The camera, photo [H, W, 3] and mask [H, W] at 1/``factor`` resolution (box-filtered;
    pixel centres at integers, so ``c' = (c + 0.5) / f - 0.5``)."""
    if factor == 1:
        return cam, image, mask
    H, W = image.shape[0] // factor, image.shape[1] // factor
    img = Fnn.avg_pool2d(image[: H * factor, : W * factor].permute(2, 0, 1)[None], factor)[0].permute(1, 2, 0)
    m = Fnn.avg_pool2d(mask[: H * factor, : W * factor][None, None].float(), factor)[0, 0]
    K = cam.K.clone()
    K[:, :2, :2] /= factor
    K[:, :2, 2] = (K[:, :2, 2] + 0.5) / factor - 0.5
    return Cameras(K, cam.R, cam.t, W, H), img, m


def _objective(
    snap: RenderSnapshot, cam: Cameras, image: Tensor, mask: Tensor, light: tuple[str, Tensor] | None, cfg: AlignConfig,
    fraction: float, generator: torch.Generator, vn: Tensor, near: Tensor, far: Tensor,
) -> Tensor:
    """Silhouette + shading squared error of one normalized-space camera against its photo
    (``fraction`` of the shaded pixels, drawn by ``generator``; ``light``: ("world", [3]) or
    ("camera", [3]) for a shader with a light input)."""
    V, F = snap.vertices, snap.faces
    H, W = image.shape[:2]
    pos = cam.project_clip(V, near, far)
    frags = rasterize(pos, F, (H, W), cull_backfaces=False)
    cover = antialias(frags.mask.to(V.dtype)[..., None], frags, pos, F, snap.neighbors)[0, ..., 0]
    loss = cfg.mask_weight * ((cover - mask) ** 2).mean()
    inside = (mask.reshape(-1)[frags.pix] > 0.5).nonzero()[:, 0]
    if len(inside):
        sub = inside
        if fraction < 1:
            keep = torch.rand(len(inside), generator=generator, device=inside.device) < fraction
            sub = inside[keep] if keep.any() else inside
        bary = frags.pix_bary[sub]
        faces = F[frags.pix_face[sub]]
        attr = torch.cat([V, vn], -1)
        g = (bary[..., None] * attr[faces]).sum(1)
        p, n = g[:, :3], g[:, 3:]
        vd = Fnn.normalize(cam.centers[0] - p, dim=-1)
        ld = None
        if light is not None:  # a world light stays put; a camera light turns with the corrected camera
            d = light[1] if light[0] == "world" else cam.R[0].T @ light[1]
            ld = Fnn.normalize(d.reshape(1, 3), dim=-1).expand_as(vd)
        rgb = shade(snap.shader, p, n, vd, snap.precision, light_dir=ld).float()
        loss = loss + ((rgb - image.reshape(-1, 3)[frags.pix[sub]]) ** 2).mean()
    return loss


def align_camera(
    snap: RenderSnapshot,
    camera: Cameras,  # 1 camera, world units
    image: Tensor,  # [H, W, 3] photo in [0, 1] (background arbitrary: only pixels inside ``mask`` are shaded)
    mask: Tensor,  # [H, W] true silhouette
    light_dir: Tensor | None = None,  # [3] towards the light, world axes (a shader with light_input)
    cfg: AlignConfig | None = None,
) -> tuple[Cameras, dict]:
    """The camera moved (6 DOF) so that the frozen mesh + shader best render the photo.

    Returns:
        the aligned camera (world units, detached) and {"rotation_deg", "translation",
        "loss_start", "loss_end"}: the correction's angle, its camera-centre shift (world units),
        and the full-resolution objective before and after.
    """
    cfg = cfg or AlignConfig()
    assert len(camera) == 1, len(camera)
    dev = snap.vertices.device
    cam_n = snap.norm.cameras(camera.to(dev, torch.float32))
    image = torch.as_tensor(image, dtype=torch.float32, device=dev)
    mask = torch.as_tensor(mask, device=dev).float()
    F = snap.faces
    if snap.neighbors is None:
        snap.neighbors = face_neighbors(F)
    if snap.shader is None:
        raise ValueError("camera alignment needs the run's shader (shader.pt)")
    light = None
    if snap.shader.config.light_input:  # as RenderSnapshot.render lights a view
        if light_dir is not None:
            light = ("world", torch.as_tensor(light_dir, dtype=torch.float32, device=dev).reshape(3))
        else:
            light = ("camera", (snap.light_camera if snap.light_camera is not None else torch.tensor(HEADLIGHT)).float().to(dev))
    with torch.no_grad():
        vn = vertex_normals(snap.vertices, F)
        near, far = cam_n.near_far(torch.stack([snap.vertices.min(0).values, snap.vertices.max(0).values]), margin=0.2)
    delta = torch.zeros(1, 6, device=dev, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=cfg.lr)
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)
    coarse = _pyramid_level(cam_n, image, mask, 2)
    fine = (cam_n, image, mask)
    n_coarse = round(cfg.steps * cfg.coarse_fraction)

    def objective(level, d, fraction=cfg.pixel_fraction):
        c, img, m = level
        return _objective(snap, about_object(c, d), img, m, light, cfg, fraction, gen, vn, near, far)

    with torch.no_grad():
        start = float(objective(fine, delta, 1.0))
    for it in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / max(cfg.steps, 1))))
        loss = objective(coarse if it < n_coarse else fine, delta)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if not torch.isfinite(delta.grad).all():
            break
        opt.step()
    with torch.no_grad():
        end = float(objective(fine, delta, 1.0))
        if not math.isfinite(end) or end > start:  # never worse than the given camera
            delta.zero_()
            end = start
        aligned_n = about_object(cam_n, delta.detach())
    aligned = to_world(aligned_n, snap.norm)
    rot, shift = camera_change(camera, aligned)
    return aligned, {"rotation_deg": rot, "translation": shift, "loss_start": start, "loss_end": end}


def camera_change(a: Cameras, b: Cameras) -> tuple[float, float]:
    """(angle in degrees between the two cameras' orientations, distance between their centres)
    of two single cameras."""
    angle = geodesic_deg(a.R[0].double().cpu().numpy(), b.R[0].double().cpu().numpy())
    return float(angle), float((a.centers[0].double().cpu() - b.centers[0].double().cpu()).norm())
