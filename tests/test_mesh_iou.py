"""``studio.evaluation.mesh_iou`` (a NeRF run's marching-cubes mesh scored by its silhouettes)
against silhouettes ray cast with trimesh, an independent reference."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from scene_utils import dented_sphere, ring_cameras
from studio.evaluation import mesh_iou
from studio.metrics import mask_iou
from studio.normalization import Normalization


class _Views:
    def __init__(self, cameras, masks):
        self.cameras, self.masks = cameras, masks

    def __len__(self) -> int:
        return len(self.masks)


def _ray_cast_masks(mesh: trimesh.Trimesh, cams, size: int) -> torch.Tensor:
    """[N, size, size] float: 1 where the pixel centre's ray meets the mesh."""
    rays = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    y, x = np.mgrid[0:size, 0:size]
    pix = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], 0).astype(np.float64)  # pixel centres at integers
    out = []
    for i in range(len(cams.K)):
        K, R, t = (cams.K[i].double().numpy(), cams.R[i].double().numpy(), cams.t[i].double().numpy())
        d = (R.T @ np.linalg.solve(K, pix)).T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(-R.T @ t, d.shape)
        out.append(rays.intersects_any(o, d).reshape(size, size))
    return torch.tensor(np.stack(out), dtype=torch.float32)


def test_mesh_iou_agrees_with_ray_cast_silhouettes():
    size = 40
    mesh = dented_sphere(3)
    cams = ring_cameras(3, size)
    norm = Normalization(torch.tensor([0.1, -0.2, 0.05]), 1.7)  # world != normalized: mesh_iou must convert
    world = trimesh.Trimesh(mesh.vertices * 1.7 + np.array([0.1, -0.2, 0.05]), mesh.faces, process=False)
    cams_world = ring_cameras(3, size)
    # cameras that look at the world-unit mesh: move them with the normalization
    cams_world.t[:] = (cams.t * 1.7 - (cams.R @ torch.tensor([0.1, -0.2, 0.05])))
    truth = _ray_cast_masks(world, cams_world, size)
    assert 0.15 < float(truth.mean()) < 0.7
    views = _Views(cams_world, truth)
    assert mesh_iou(world.vertices, world.faces, norm, views) > 0.97
    smaller = trimesh.Trimesh((world.vertices - world.vertices.mean(0)) * 0.75 + world.vertices.mean(0), mesh.faces, process=False)
    expected = np.mean([mask_iou(m.numpy() > 0.5, t.numpy() > 0.5) for m, t in zip(_ray_cast_masks(smaller, cams_world, size), truth)])
    assert expected < 0.8
    assert abs(mesh_iou(smaller.vertices, smaller.faces, norm, views) - expected) < 0.03
    assert mesh_iou(np.zeros((0, 3)), np.zeros((0, 3), np.int64), norm, views) == 0.0
