"""A tiny synthetic capture for tests and benchmarks of the studio: a sphere seen by a ring.

Rendered with :mod:`studio.render` (no files needed): ``n_views`` cameras on two rings around
a sphere of radius 0.5 at the origin, images coloured by the surface normal (so the shader
has something view-independent to learn), exact masks from the rasterizer.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from studio.cameras import Cameras, intrinsics_from_fov
from studio.data import Dataset
from studio.geometry import vertex_normals
from studio.render import interpolate, rasterize


def sphere_dataset(
    n_views: int = 8,
    size: int = 48,
    radius: float = 0.5,
    distance: float = 2.2,
    holdout: int = 0,
    root: str | Path | None = None,
) -> Dataset:
    """A sphere capture as an in-memory :class:`Dataset` (world units: the sphere's).

    Args:
        n_views: cameras, alternating between rings at +-25 deg elevation.
        size: image width and height in pixels.
        radius: sphere radius.
        distance: camera distance from the centre.
        holdout: hold out every k-th view (``dataset.heldout``) when >= 2.
        root: when given, ``gt_mesh.ply`` (the sphere) is written there and referenced.
    """
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    V = torch.as_tensor(sphere.vertices, dtype=torch.float32)
    F = torch.as_tensor(np.asarray(sphere.faces), dtype=torch.int64)
    eyes = []
    for i in range(n_views):
        az = 2 * math.pi * i / n_views
        el = math.radians(25 if i % 2 == 0 else -25)
        eyes.append([distance * math.cos(el) * math.cos(az), distance * math.cos(el) * math.sin(az), distance * math.sin(el)])
    K = intrinsics_from_fov(40.0, size, size)
    cams = Cameras.look_at(torch.tensor(eyes), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]), K, size, size)
    near, far = cams.near_far(torch.tensor([[-radius] * 3, [radius] * 3]))
    frags = rasterize(cams.project_clip(V, near, far), F, (size, size))
    n = torch.nn.functional.normalize(interpolate(vertex_normals(V, F), frags, F), dim=-1)
    mask = frags.mask.float()
    images = ((0.5 + 0.5 * n) * mask[..., None]).clamp(0, 1)
    bbox = torch.tensor([[-1.2 * radius] * 3, [1.2 * radius] * 3])
    gt_mesh = None
    if root is not None:
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        gt_mesh = root / "gt_mesh.ply"
        sphere.export(gt_mesh)
    ds = Dataset(
        images=images, masks=mask, cameras=cams, bbox=bbox, names=[f"{i:03d}" for i in range(n_views)],
        format="synthetic", root=Path(root) if root is not None else Path("."), bbox_source="synthetic", gt_mesh=gt_mesh,
    )
    if holdout:
        train, held = ds.split_holdout(holdout)
        train.heldout = held
        return train
    return ds
