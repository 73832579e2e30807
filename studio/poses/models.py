"""The object model: measured from the silhouettes at the start, refitted to the cameras later.

Initial models (no mesh from the user): a box or ellipsoid from the silhouettes' second moments
(:func:`box_from_silhouettes`, :func:`initial_model`) or LEO's two-part model, a bus box and a
slab for the wings (:func:`parts_from_silhouettes`). The refit of the alternation:
:func:`soft_visual_hull`, a visual hull that tolerates pose errors.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["box_from_silhouettes", "initial_model", "parts_from_silhouettes", "soft_visual_hull"]


# ============================================================================= initial models
def box_from_silhouettes(masks: Tensor, K: Tensor) -> np.ndarray:
    """Semi-axes (a >= b >= c) of an ellipsoid whose silhouettes match the masks' second moments.

    Under (weak-perspective) projection a solid ellipsoid with semi-axes A >= B >= C gives a
    filled ellipse whose covariance has eigenvalues e1 >= e2 with ``4 e1 in [B^2, A^2]`` and
    ``4 e2 in [C^2, B^2]`` (Cauchy interlacing), so over many views A^2 ~ max 4 e1, C^2 ~ min
    4 e2 and B^2 lies between max 4 e2 and min 4 e1. The common depth is the unknown scale
    (the gauge): the result is in units of the mean depth and is rescaled by the caller.

    Args:
        masks: [N, H, W] silhouettes; K: [N, 3, 3].

    Returns:
        [3] semi-axes, descending.
    """
    N, H, W = masks.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    m = masks.double()
    e = []
    for i in range(N):
        x = (u - float(K[i, 0, 2])) / float(K[i, 0, 0])
        y = (v - float(K[i, 1, 2])) / float(K[i, 1, 1])
        a = m[i].sum()
        mx, my = (m[i] * x).sum() / a, (m[i] * y).sum() / a
        cxx = (m[i] * (x - mx) ** 2).sum() / a
        cyy = (m[i] * (y - my) ** 2).sum() / a
        cxy = (m[i] * (x - mx) * (y - my)).sum() / a
        e.append(np.linalg.eigvalsh(np.array([[cxx, cxy], [cxy, cyy]]))[::-1] * 4)
    e = np.array(e)
    A2, C2 = e[:, 0].max(), e[:, 1].min()
    lo, hi = e[:, 1].max(), e[:, 0].min()
    B2 = math.sqrt(lo * hi) if lo <= hi else 0.5 * (lo + hi)
    B2 = min(max(B2, C2), A2)
    return np.sqrt(np.array([A2, B2, C2]))


def _profiles(masks: Tensor, K: Tensor, bins: int = 48) -> list[tuple[float, np.ndarray]]:
    """Per view: the half length ``h`` of the silhouette along its major axis and its width
    profile across that axis ([bins] widths over ``s`` in [-h, h]), in units of the depth."""
    out = []
    for i in range(masks.shape[0]):
        m = masks[i].double().numpy() > 0.5
        v, u = np.nonzero(m)
        if len(u) < 4:
            out.append((0.0, np.zeros(bins)))
            continue
        x = (u - float(K[i, 0, 2])) / float(K[i, 0, 0])
        y = (v - float(K[i, 1, 2])) / float(K[i, 1, 1])
        p = np.stack([x, y], 1)
        p = p - p.mean(0)
        e1 = np.linalg.eigh(p.T @ p)[1][:, -1]
        sv = p @ e1
        lo, hi = np.percentile(sv, [0.5, 99.5])
        c = 0.5 * (lo + hi)
        h = 0.5 * (hi - lo)
        if h <= 0:
            out.append((0.0, np.zeros(bins)))
            continue
        counts, _ = np.histogram(sv, bins=bins, range=(c - h, c + h))
        px_area = 1.0 / (float(K[i, 0, 0]) * float(K[i, 1, 1]))
        out.append((h, counts * px_area / (2 * h / bins)))
    return out


def parts_from_silhouettes(masks: Tensor, K: Tensor) -> tuple[np.ndarray, np.ndarray, str] | None:
    """A LEO-style two-part model (a bus box and one thin slab for the wings) measured from the
    silhouettes, or None when they show no wings.

    Per view the width profile across the silhouette's major axis is measured at the centre
    (bus) and on the outer parts (wings). Over the sequence: the half span is the largest half
    length; the wing width the largest outer width (wings face-on); the bus size the central
    width in the view where the outer width is smallest (wings edge-on) and its length the run
    of that view's profile above the wings' edge-on width. "Wings" means: edge-on they are
    under 60% of the bus's width and face-on more than 2.5x their edge-on width.

    Returns:
        (V [V, 3], F [F, 3], description) in units of the mean depth, long axis along y, slab
        normal along x; or None.
    """
    import trimesh

    prof = _profiles(masks, K)
    hs = np.array([p[0] for p in prof])
    if hs.max() <= 0:
        return None
    L = float(hs.max())
    long_views = np.nonzero(hs >= 0.85 * L)[0]
    n = len(prof[0][1])
    s = (np.arange(n) + 0.5) / n * 2 - 1  # bin centres in [-1, 1]
    outer = (np.abs(s) > 0.4) & (np.abs(s) < 0.85)
    centre = np.abs(s) < 0.12
    O = np.array([np.median(prof[i][1][outer]) for i in range(len(prof))])
    C = np.array([np.median(prof[i][1][centre]) for i in range(len(prof))])
    j = long_views[np.argmin(O[long_views])]  # wings most nearly edge-on, long axis across the view
    wing_w, wing_t, bus_w = float(O[long_views].max()), float(O[j]), float(C[j])
    if not (wing_t < 0.6 * bus_w and wing_w > 2.5 * max(wing_t, 1e-9)):
        return None
    above = prof[j][1] > 0.5 * (bus_w + wing_t)
    bus_l = float(np.clip(above.sum() / n * 2 * hs[j], 0.5 * bus_w, L))
    t = max(wing_t, 0.02 * L)
    parts = [trimesh.creation.box((bus_w, bus_l, bus_w)), trimesh.creation.box((t, 2 * L, wing_w))]
    m = trimesh.util.concatenate(parts)
    desc = (f"bus {bus_w:.3g} x {bus_l:.3g} x {bus_w:.3g} + wings {t:.2g} x {2 * L:.3g} x {wing_w:.3g} "
            "(units of the mean depth)")
    return np.asarray(m.vertices), np.asarray(m.faces), desc


def _box_mesh(half: np.ndarray, shape: str) -> tuple[Tensor, Tensor]:
    import trimesh

    if shape == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=3)
        V = np.asarray(m.vertices) * half
    elif shape == "box":
        m = trimesh.creation.box(extents=2 * half).subdivide()
        V = np.asarray(m.vertices)
    else:
        raise ValueError(f"unknown init shape {shape!r}; choose box or ellipsoid")
    return torch.tensor(V, dtype=torch.float32), torch.tensor(np.asarray(m.faces), dtype=torch.int64)


def initial_model(masks: Tensor, K: Tensor, shape: str) -> tuple[Tensor, Tensor, np.ndarray]:
    """A box or ellipsoid fitted to the silhouettes, scaled to a bounding radius of 1.

    A box with the same silhouette moments as an ellipsoid of semi-axes A has half sides
    ``A sqrt(3) / 2`` (face-on: variance a^2 / 3 of a rectangle against A^2 / 4 of an ellipse).

    Returns:
        V [V, 3], F [F, 3] and the half extents [3] (before the sides are refined).
    """
    axes = box_from_silhouettes(masks, K)
    half = axes * (math.sqrt(3) / 2 if shape == "box" else 1.0)
    half = np.maximum(half, 0.05 * half.max())  # a flat silhouette set must not give a flat model
    half = half / np.linalg.norm(half) if shape == "box" else half / half.max()
    V, F = _box_mesh(half, shape)
    return V, F, half


# ================================================================================= model refit
def soft_visual_hull(
    R: Tensor,
    t: Tensor,
    K: Tensor,
    masks: Tensor,
    extent: float,
    resolution: int = 80,
    dilation_px: float = 1.5,
    outlier_views: float = 0.05,
    max_faces: int = 3000,
) -> tuple[Tensor, Tensor]:
    """A visual hull that tolerates pose errors: the model refit of the alternation.

    A grid point inside ``[-extent, extent]^3`` survives when, in all but
    ``floor(outlier_views * N)`` views, it projects within ``dilation_px`` pixels of the mask.
    The tolerance is raised to half a grid cell in each view so that structures thinner than a
    cell (a 4 cm solar panel) keep a layer of points. Marching cubes, then components under 1 %
    of the volume are dropped and the mesh is decimated (quadric edge collapse) to ``max_faces``.

    Args:
        R, t, K: [N, 3, 3], [N, 3], [N, 3, 3] cameras (model frame, pixels of ``masks``).
        masks: [N, H, W] silhouettes.

    Returns:
        V [V, 3] float32, F [F, 3] int64, outward (counter-clockwise) faces.

    Raises:
        ValueError: nothing survives (the cameras disagree).
    """
    import trimesh
    from scipy.ndimage import distance_transform_edt
    from skimage.measure import marching_cubes

    N, H, W = masks.shape
    fg = masks.cpu().numpy() > 0.5
    dist = torch.from_numpy(np.stack([distance_transform_edt(~f) for f in fg]).astype(np.float32))  # [N, H, W]
    ax = torch.linspace(-extent, extent, resolution)
    pts = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    cell = 2 * extent / (resolution - 1)
    misses = torch.zeros(len(pts), dtype=torch.int32)
    for i in range(N):
        Xc = pts @ R[i].T.float() + t[i].float()
        z = Xc[:, 2]
        uv = (Xc @ K[i].T.float())[:, :2] / z.clamp(min=1e-9)[:, None]
        u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
        inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = torch.full((len(pts),), float("inf"))
        d[inside] = dist[i, v[inside], u[inside]]
        tol = max(dilation_px, 0.5 * cell * float(K[i, 1, 1]) / float(t[i, 2]))
        misses += (d > tol).int()
    occ = (misses <= int(outlier_views * N)).reshape(resolution, resolution, resolution)
    if int(occ.sum()) < 8:
        raise ValueError("the refitted visual hull is empty: the recovered cameras disagree with each other")
    grid = np.pad(occ.numpy().astype(np.float32), 1)
    Vm, Fm, _, _ = marching_cubes(grid, level=0.5, spacing=(cell, cell, cell))
    Vm = Vm - cell - extent
    mesh = trimesh.Trimesh(Vm, Fm, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's centre of mass of flat bits
            vols = np.array([abs(p.volume) for p in parts])
        mesh = trimesh.util.concatenate([p for p, v in zip(parts, vols) if v >= 0.01 * vols.sum()])
    if len(mesh.faces) > max_faces:
        # fast_simplification's quadric collapse (studio.geometry.decimate): pymeshlab's, called
        # from the studio's pose thread, corrupted the heap (an abort at interpreter exit)
        from studio.geometry import decimate

        Vd, Fd = decimate(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int64), int(max_faces))
        mesh = trimesh.Trimesh(Vd, Fd, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32), torch.tensor(np.asarray(mesh.faces), dtype=torch.int64)
