"""Small synthetic scenes rendered by the project's own rasterizer from known cameras."""

from __future__ import annotations

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
import trimesh

from studio.cameras import Cameras, intrinsics_from_fov
from studio.geometry import vertex_normals
from studio.render import antialias, face_neighbors, interpolate, rasterize


def dented_sphere(subdivisions: int = 4) -> trimesh.Trimesh:
    """A sphere of radius 0.6 with a shallow dent and a bump: a visual hull cannot see the dent."""
    m = trimesh.creation.icosphere(subdivisions, radius=0.6)
    v = m.vertices.copy()
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    dent = np.exp(-np.sum((d - np.array([0, 0, 1.0])) ** 2, 1) / 0.15)
    bump = np.exp(-np.sum((d - np.array([1.0, 0, 0])) ** 2, 1) / 0.1)
    v = v * (1 - 0.25 * dent + 0.15 * bump)[:, None]
    return trimesh.Trimesh(v, m.faces, process=False)


def ring_cameras(n: int, size: int, distance: float = 2.6, fov: float = 40.0) -> Cameras:
    """n cameras on two rings around the origin, z up."""
    eyes = []
    for i in range(n):
        a = 2 * math.pi * i / n
        el = 0.5 if i % 2 else -0.35
        eyes.append([distance * math.cos(a) * math.cos(el), distance * math.sin(a) * math.cos(el), distance * math.sin(el)])
    K = intrinsics_from_fov(fov, size, size)
    return Cameras.look_at(torch.tensor(eyes), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]), K, size, size)


def render_truth(mesh: trimesh.Trimesh, cams: Cameras, lights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Images [N, H, W, 3] (Lambert x a positional albedo pattern) and antialiased masks [N, H, W].

    ``lights``: [N, 3] unit directions towards each view's light (world axes); default one
    fixed light for all views."""
    V = torch.tensor(mesh.vertices, dtype=torch.float32)
    F = torch.tensor(mesh.faces, dtype=torch.int64)
    near, far = cams.near_far(torch.tensor([[-1.0] * 3, [1.0] * 3]))
    pos = cams.project_clip(V, near, far)
    frags = rasterize(pos, F, (cams.height, cams.width))
    n = vertex_normals(V, F)
    albedo = 0.55 + 0.35 * torch.sin(4 * V)  # [V, 3]
    if lights is None:
        lights = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8]), dim=0).expand(len(cams), 3)
    shade = 0.25 + 0.75 * (n @ lights.T).clamp(min=0)  # [V, N]
    img = interpolate(albedo[None] * shade.T[:, :, None], frags, F)  # per-view attributes [N, V, 3]
    mask = antialias(frags.mask.float()[..., None], frags, pos, F, face_neighbors(F))[..., 0]
    return img.clamp(0, 1), mask.clamp(0, 1)


def write_nds(root: Path, images: torch.Tensor, masks: torch.Tensor, cams: Cameras, bbox=None) -> Path:
    """Write the NDS layout: views/NNN.png (RGBA) + NNN_k/_r/_t.txt, bbox.txt."""
    views = Path(root) / "views"
    views.mkdir(parents=True, exist_ok=True)
    for i in range(len(cams)):
        m = (masks[i].numpy() > 0.5).astype(np.float32)
        rgba = np.concatenate([images[i].numpy() * m[..., None], m[..., None]], -1)
        iio.imwrite(views / f"{i:03d}.png", (rgba * 255 + 0.5).astype(np.uint8))
        np.savetxt(views / f"{i:03d}_k.txt", cams.K[i].numpy())
        np.savetxt(views / f"{i:03d}_r.txt", cams.R[i].numpy())
        np.savetxt(views / f"{i:03d}_t.txt", cams.t[i].numpy())
    if bbox is None:
        bbox = np.array([[-0.85] * 3, [0.85] * 3])
    np.savetxt(Path(root) / "bbox.txt", np.asarray(bbox))
    return Path(root)


def make_scene(root: Path, n_views: int = 12, size: int = 64) -> tuple[Path, trimesh.Trimesh]:
    mesh = dented_sphere()
    cams = ring_cameras(n_views, size)
    img, mask = render_truth(mesh, cams)
    write_nds(root, img, mask, cams)
    mesh.export(Path(root) / "gt_mesh.ply")
    return Path(root), mesh


def cli(*args: str) -> int:
    """``python -m studio ARGS`` in this process; its exit code."""
    import pytest

    from studio.cli import main

    with pytest.raises(SystemExit) as e:
        main(list(args))
    return int(e.value.code)
