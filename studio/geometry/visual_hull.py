"""Initial meshes: the visual hull of the masks (NDS), an inscribed sphere, or a mesh file.

NDS supplementary, Figure 1: a regular grid of points inside the bounding box is projected into
every view; a point that falls outside any image, or outside any mask, is removed; marching
cubes at level 0.5 on the occupancy grid gives the initial mesh (32^3: ~2000 triangles).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.geometry.mesh import signed_volume

__all__ = ["VisualHullError", "load_init_mesh", "sphere_mesh", "visual_hull"]

# Fewer occupied grid points than this is a speck, not a hull (a single voxel gives 8 faces).
_MIN_OCCUPIED = 8


class VisualHullError(ValueError):
    """The visual hull came out empty or degenerate: the cameras, masks and box do not agree."""


def _binarize(masks: Tensor) -> Tensor:
    """[N, H, W] bool foreground: float masks at 0.5, integer masks at half their maximum."""
    if masks.dtype == torch.bool:
        return masks
    if masks.dtype.is_floating_point:
        return masks > 0.5
    top = int(masks.max()) if masks.numel() else 0
    return masks.float() > max(top, 1) / 2


def _views_text(idx: list[int], verb: tuple[str, str], limit: int = 12) -> str:
    """'View 3 sees' / 'Views 3, 7, 12 see' (verb = singular, plural form)."""
    s = ", ".join(str(i) for i in idx[:limit])
    s += f" (and {len(idx) - limit} more)" if len(idx) > limit else ""
    return f"View {s} {verb[0]}" if len(idx) == 1 else f"Views {s} {verb[1]}"


def visual_hull(
    cameras: Cameras,
    masks: Tensor,
    bbox: Tensor,
    resolution: int = 32,
) -> tuple[Tensor, Tensor]:
    """Carve a res^3 grid with the masks and mesh the occupied region.

    Args:
        cameras: N cameras (OpenCV convention, see :mod:`studio.cameras`).
        masks: [N, H, W] foreground masks (bool, float in [0, 1], or integer 0/1 or 0/255),
            H and W equal to the cameras' image size.
        bbox: [2, 3] (min corner, max corner) of the object in world coordinates.
        resolution: grid points per axis (NDS: 32; 16 and 64 as options).

    Returns:
        V: [V, 3] float32 world vertices, on ``cameras.device``.
        F: [F, 3] int64 faces, counter-clockwise seen from outside (signed volume > 0).

    Raises:
        VisualHullError: no (or almost no) grid point survives the carving. The message names
            the likely cause and the views that carved away the most.
    """
    from skimage.measure import marching_cubes

    if masks.dim() == 4 and masks.shape[-1] == 1:
        masks = masks[..., 0]
    N, H, W = len(cameras), cameras.height, cameras.width
    assert masks.shape == (N, H, W), f"masks {tuple(masks.shape)} != cameras (N, H, W) = {(N, H, W)}"
    assert resolution >= 2, resolution
    device = cameras.device
    bbox = torch.as_tensor(bbox).detach().cpu().double()
    assert bbox.shape == (2, 3), bbox.shape
    if not bool((bbox[1] > bbox[0]).all()):
        raise VisualHullError(f"bounding box has no volume: min {bbox[0].tolist()}, max {bbox[1].tolist()}")

    fg = _binarize(masks.to(device))
    axes = [torch.linspace(float(bbox[0, i]), float(bbox[1, i]), resolution, dtype=torch.float64) for i in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)  # [P, 3], x-major
    points = grid.to(device=device, dtype=cameras.dtype)
    P = points.shape[0]

    occupied = torch.ones(P, dtype=torch.bool, device=device)
    in_front = torch.zeros(N, dtype=torch.long)  # per view: grid points with depth > 0
    in_image = torch.zeros(N, dtype=torch.long)  # ... that also project inside the image
    in_mask = torch.zeros(N, dtype=torch.long)  # ... that also land on the foreground
    for i in range(N):  # one view at a time keeps memory at O(P) for res 64 and many views
        uv, z = cameras[i].project(points)
        uv, z = uv[0], z[0]
        # Pixel (0, 0) is the centre of the top-left pixel: the image spans [-0.5, W - 0.5).
        u, v = torch.round(uv[:, 0]), torch.round(uv[:, 1])
        front = z > 0
        inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & torch.isfinite(uv).all(-1)
        keep = torch.zeros(P, dtype=torch.bool, device=device)
        ui, vi = u[inside].long(), v[inside].long()
        keep[inside] = fg[i, vi, ui]
        occupied &= keep
        in_front[i], in_image[i], in_mask[i] = int(front.sum()), int(inside.sum()), int(keep.sum())

    n_occ = int(occupied.sum())
    if n_occ < _MIN_OCCUPIED:
        raise VisualHullError(_diagnose(n_occ, P, in_front, in_image, in_mask, bbox, resolution))

    occ = occupied.reshape(resolution, resolution, resolution).cpu().numpy().astype(np.float32)
    occ = np.pad(occ, 1)  # zeros all around: the surface closes at the box
    spacing = ((bbox[1] - bbox[0]) / (resolution - 1)).numpy()
    verts, faces, _, _ = marching_cubes(occ, level=0.5, spacing=tuple(spacing))
    verts = verts - spacing  # undo the one-voxel pad
    V = torch.as_tensor(verts + bbox[0].numpy(), dtype=torch.float64)
    F = torch.as_tensor(faces.astype(np.int64))
    vol = float(signed_volume(V, F))
    if len(F) == 0 or not np.isfinite(vol) or vol == 0:
        raise VisualHullError(
            f"visual hull is degenerate ({n_occ} occupied grid points, {len(F)} faces): "
            "check the bounding box and the camera convention"
        )
    if vol < 0:  # marching cubes' winding depends on the gradient direction: make normals outward
        F = F[:, [0, 2, 1]]
    return V.to(device=device, dtype=torch.float32), F.to(device)


def _diagnose(
    n_occ: int, P: int, in_front: Tensor, in_image: Tensor, in_mask: Tensor, bbox: Tensor, resolution: int
) -> str:
    """The message of an empty hull: the likely cause and the views that carved the most."""
    N = len(in_front)
    lo, hi = [round(x, 4) for x in bbox[0].tolist()], [round(x, 4) for x in bbox[1].tolist()]
    head = (
        f"visual hull is empty: {n_occ} of {P} grid points ({resolution}^3 inside bbox min {lo}, max {hi}) "
        f"survive all {N} views."
    )
    behind = [i for i in range(N) if in_front[i] == 0]
    outside = [i for i in range(N) if in_front[i] > 0 and in_image[i] == 0]
    no_fg = [i for i in range(N) if in_image[i] > 0 and in_mask[i] == 0]
    lines = [head]
    if behind:
        lines.append(
            f"{_views_text(behind, ('has', 'have'))} the whole bounding box behind the camera: the cameras are probably "
            "in another convention (expected OpenCV world-to-camera R, t with x ~ K (R X + t), camera looking "
            "along +z; OpenGL/Blender camera-to-world poses need Cameras.from_opengl_c2w)."
        )
    if outside:
        lines.append(
            f"{_views_text(outside, ('sees', 'see'))} none of the bounding box inside their image: the box is probably "
            "in the wrong place or units, the intrinsics / image size do not match, or the cameras are in another "
            "convention (expected OpenCV world-to-camera R, t; not camera-to-world poses)."
        )
    if no_fg:
        lines.append(
            f"{_views_text(no_fg, ('sees', 'see'))} none of the bounding box inside their mask: check the bounding box, "
            "the mask polarity (foreground must be 1 / 255) and the camera convention."
        )
    if not (behind or outside or no_fg):
        # Every view alone keeps something, but not the same points: poses disagree with each other.
        frac = (in_mask.double() / P).tolist()
        worst = sorted(range(N), key=lambda i: frac[i])[: min(5, N)]
        worst_txt = ", ".join(f"{i} ({100 * frac[i]:.1f}%)" for i in worst)
        lines.append(
            "Every view keeps part of the box, but no point is kept by all of them: the cameras disagree with "
            "each other (mixed conventions, a wrong pose, masks in the wrong order) or the box is too coarse "
            f"for a thin object (try a higher resolution). Views keeping the least of the box: {worst_txt}."
        )
    return "\n".join(lines)


def sphere_mesh(bbox: Tensor, subdivisions: int = 3) -> tuple[Tensor, Tensor]:
    """Icosphere inscribed in the bounding box (radius = half its smallest side), at its centre.

    Args:
        bbox: [2, 3] (min corner, max corner).
        subdivisions: icosphere level (3: 1280 faces, 4: 5120).

    Returns:
        V [V, 3] float32 and F [F, 3] int64, outward normals, on bbox's device.
    """
    import trimesh

    device = bbox.device if isinstance(bbox, Tensor) else torch.device("cpu")
    b = torch.as_tensor(bbox).detach().cpu().double().numpy()
    assert b.shape == (2, 3), b.shape
    radius = 0.5 * float((b[1] - b[0]).min())
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    V = torch.as_tensor(m.vertices + 0.5 * (b[0] + b[1]), dtype=torch.float32, device=device)
    return V, torch.as_tensor(np.asarray(m.faces, dtype=np.int64), device=device)


def load_init_mesh(path: str | Path) -> tuple[Tensor, Tensor]:
    """Load a triangle mesh file (obj, ply, stl, glb, ...; scenes are concatenated).

    Returns:
        V [V, 3] float32 and F [F, 3] int64 (duplicate vertices merged).
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"initial mesh not found: {path}")
    m = trimesh.load(str(path), force="mesh", process=True)
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"{path} holds no triangles")
    return (
        torch.as_tensor(np.asarray(m.vertices), dtype=torch.float32),
        torch.as_tensor(np.asarray(m.faces, dtype=np.int64)),
    )
