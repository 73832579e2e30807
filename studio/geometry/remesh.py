"""Isotropic remeshing (Botsch & Kobbelt 2004, through pymeshlab) with a guard against bad
results, and quadric decimation of large meshes (:func:`decimate`).

NDS remeshes to half the mean edge length at iterations 500, 1000 and 1500. A remesh that
returns a tangled mesh or NaNs is unrecoverable (NDS reports it as a failure mode), so
:func:`safe_remesh` checks every result with :func:`check_remesh` and falls back to coarser
targets, then to the old mesh.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from torch import Tensor

__all__ = ["check_remesh", "decimate", "drop_unused_vertices", "init_pymeshlab", "isotropic_remesh", "safe_remesh"]


def init_pymeshlab() -> None:
    """Create pymeshlab's global plugin manager on the calling (main) thread.

    Call it once from the main thread of a program that remeshes on another thread (the
    studio): when the plugin manager is first built on a worker thread, its destructor corrupts
    the heap at interpreter exit ("malloc_consolidate(): unaligned fastbin chunk detected",
    exit status 134). Building it on the main thread first avoids that.
    """
    try:
        import pymeshlab
    except ImportError:
        return
    pymeshlab.MeshSet()


def _to_numpy(V, F) -> tuple[np.ndarray, np.ndarray]:
    V = V.detach().cpu().double().numpy() if isinstance(V, Tensor) else np.asarray(V, dtype=np.float64)
    F = F.detach().cpu().numpy() if isinstance(F, Tensor) else np.asarray(F)
    assert V.ndim == 2 and V.shape[1] == 3, V.shape
    assert F.ndim == 2 and F.shape[1] == 3, F.shape
    return V, F.astype(np.int64)


def _like(V_ref, F_ref, V: np.ndarray, F: np.ndarray):
    """Return (V, F) in the container type of the inputs (torch keeps device and dtype)."""
    if isinstance(V_ref, Tensor):
        V = torch.as_tensor(V, dtype=V_ref.dtype, device=V_ref.device)
    if isinstance(F_ref, Tensor):
        F = torch.as_tensor(F, dtype=torch.int64, device=F_ref.device)
    return V, F


def _absolute(x: float):
    """pymeshlab's absolute-length parameter: ``PureValue`` (2023.12+), ``AbsoluteValue`` before."""
    import pymeshlab

    cls = getattr(pymeshlab, "PureValue", None) or getattr(pymeshlab, "AbsoluteValue")
    return cls(x)


def decimate(V, F, max_faces: int, aggressiveness: float = 7.0):
    """At most about ``max_faces`` faces by quadric edge collapse (Garland & Heckbert 1997, through
    ``fast_simplification``); meshes already small enough come back unchanged.

    Marching cubes at sub-pixel voxels gives millions of faces, most on smooth surfaces that a
    few hundred thousand describe as well; the collapse keeps the quadric error (distance to the
    original planes) small, so thin sheets survive. ``fast_simplification`` collapses ~300k faces
    a second on one core, ~7x pymeshlab's ``meshing_decimation_quadric_edge_collapse``
    (measured on a 494k-face marching-cubes mesh). Winding is kept; vertices no face uses are
    dropped. V [V, 3], F [F, 3] (numpy or torch; returned in the same type).
    """
    Vn, Fn = _to_numpy(V, F)
    if max_faces <= 0 or len(Fn) <= max_faces:
        return V, F
    import fast_simplification

    V2, F2 = fast_simplification.simplify(Vn, Fn.astype(np.int32), target_reduction=1.0 - max_faces / len(Fn),
                                          agg=aggressiveness)
    V2, F2 = drop_unused_vertices(np.asarray(V2), np.asarray(F2, dtype=np.int64).reshape(-1, 3))
    return _like(V, F, V2, F2)


def drop_unused_vertices(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V [V', 3], F [F, 3]) without the vertices no face uses, faces renumbered, order kept."""
    used = np.zeros(len(V), dtype=bool)
    used[F.reshape(-1)] = True
    return V[used], (np.cumsum(used) - 1)[F]


def isotropic_remesh(V, F, target_edge_length: float, iterations: int = 5, feature_angle: float = 60.0, check_surface_distance: bool = False):
    """Remesh to edges of about ``target_edge_length`` (pymeshlab ``meshing_isotropic_explicit_remeshing``).

    Split / collapse / flip / tangential smoothing, with reprojection onto the input surface.

    Args:
        V: [V, 3] vertices (numpy or torch).
        F: [F, 3] faces.
        target_edge_length: absolute length in world units.
        iterations: remeshing passes (5, like NDS's Botsch-Kobbelt call).
        feature_angle: dihedral angle (degrees) above which an edge is kept as a crease. MeshLab's
            30 would freeze the 45-degree steps of a marching-cubes hull; 60 lets them smooth.
        check_surface_distance: MeshLab's ``checksurfdist`` (its default: on), which tests every
            collapse and flip against the input surface. Off, as in Botsch & Kobbelt and NDS's
            remesher: the reprojection keeps the vertices on the input surface either way
            (measured on the satellite's 32k-face mesh: distances ~1e-16 both ways, the same
            face count to 0.01 %), and it costs a third of the time (3.0 s -> 2.0 s).

    Returns:
        (V, F) of the same container type as the inputs (torch: same device, V's dtype, F int64).
    """
    import pymeshlab

    if not (np.isfinite(target_edge_length) and target_edge_length > 0):
        raise ValueError(f"target edge length must be positive, got {target_edge_length}")
    Vn, Fn = _to_numpy(V, F)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=Vn, face_matrix=Fn.astype(np.int32)))
    ms.meshing_isotropic_explicit_remeshing(
        iterations=int(iterations),
        targetlen=_absolute(float(target_edge_length)),  # world units, not % of the bbox
        featuredeg=float(feature_angle),
        checksurfdist=bool(check_surface_distance),
    )
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return _like(V, F, np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64))


def _mesh_stats(V: np.ndarray, F: np.ndarray):
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    area2 = np.linalg.norm(cr, axis=1)  # twice the face areas
    vol = float(np.einsum("ij,ij->", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])) / 6.0)
    return cr, area2, vol


def _edge_counts(F: np.ndarray, n: int) -> tuple[np.ndarray, int]:
    """Faces per undirected edge, and the number of distinct directed edges."""
    he = np.stack([F, np.roll(F, -1, axis=1)], -1).reshape(-1, 2)
    key = he.min(1) * n + he.max(1)
    _, counts = np.unique(key, return_counts=True)
    return counts, len(np.unique(he[:, 0] * n + he[:, 1]))


def _invalid(Vn: np.ndarray, Fn: np.ndarray) -> str | None:
    """Why a mesh V [V, 3], F [F, 3] is no mesh at all (empty, non-finite, bad indices), or None."""
    if len(Vn) == 0 or len(Fn) == 0:
        return "empty mesh"
    if not np.isfinite(Vn).all():
        return f"{int((~np.isfinite(Vn).all(1)).sum())} non-finite vertices"
    if Fn.min() < 0 or Fn.max() >= len(Vn):
        return "face indices out of range"
    return None


def _area_change(a2_o: np.ndarray, a2_n: np.ndarray, min_area_ratio: float, max_area_ratio: float) -> str | None:
    """Why the total area (from doubled face areas [F_old], [F_new]) changed too much, or None."""
    area_o, area_n = 0.5 * a2_o.sum(), 0.5 * a2_n.sum()
    if area_o > 0:
        ratio = area_n / area_o
        if ratio < min_area_ratio:
            return f"area shrank to {100 * ratio:.1f}% of the old mesh"
        if ratio > max_area_ratio:
            return f"area grew to {100 * ratio:.0f}% of the old mesh (tangled?)"
    return None


def _flipped_faces(
    Vo: np.ndarray, Fo: np.ndarray, Vn: np.ndarray, Fn: np.ndarray, cr_o: np.ndarray, a2_o: np.ndarray,
    cr_n: np.ndarray, a2_n: np.ndarray, degenerate: np.ndarray, diag: float, max_flipped: float,
) -> int:
    """New faces whose normal opposes the old surface's (0 when no old face has an area).

    A face is suspect when its normal opposes those of the 4 nearest old faces (by centroid);
    more than ``max_flipped`` suspects are confirmed one by one against the closest old triangle.
    ``cr_*`` [F, 3] are the faces' cross products, ``a2_*`` [F] their norms.
    """
    from scipy.spatial import cKDTree

    good_o = a2_o > 1e-12 * diag**2
    if not good_o.any():
        return 0
    n_o = cr_o[good_o] / a2_o[good_o, None]
    c_o = Vo[Fo[good_o]].mean(1)
    keep = ~degenerate
    n_n = cr_n[keep] / a2_n[keep, None]
    c_n = Vn[Fn[keep]].mean(1)
    k = min(4, len(c_o))
    _, idx = cKDTree(c_o).query(c_n, k=k)
    idx = idx.reshape(len(c_n), k)
    dots = np.einsum("fkj,fj->fk", n_o[idx], n_n)
    suspect = np.nonzero(dots.max(1) < 0)[0]
    if len(suspect) > max_flipped:
        # Near a sheet thinner than the old faces (a solar array at the coarse stages) the
        # nearest old centroids can all lie on the far side; confirm each suspect against
        # the old triangle closest to it, which lies on its own side (a real fold fails both).
        import trimesh

        old = trimesh.Trimesh(Vo[Fo[good_o]].reshape(-1, 3), np.arange(3 * int(good_o.sum())).reshape(-1, 3), process=False)
        _, _, tri = trimesh.proximity.closest_point(old, c_n[suspect])
        suspect = suspect[(n_o[tri] * n_n[suspect]).sum(1) < 0]
    return len(suspect)


def _closed_change(
    Vo: np.ndarray, Fo: np.ndarray, Vn: np.ndarray, Fn: np.ndarray, vol_o: float, vol_n: float, diag: float
) -> str | None:
    """For a closed (watertight, consistently oriented) old mesh: why the new one lost that or its
    volume (sign flipped, or changed more than 2x), or None."""
    counts_o, directed_o = _edge_counts(Fo, max(len(Vo), 1))
    closed_o = len(Fo) > 0 and (counts_o == 2).all() and directed_o == 3 * len(Fo)
    if not closed_o:
        return None
    if abs(vol_o) > 1e-6 * diag**3:
        if np.sign(vol_n) != np.sign(vol_o):
            return f"signed volume changed sign ({vol_o:.4g} -> {vol_n:.4g}): faces inverted"
        vratio = vol_n / vol_o
        if not 0.5 <= vratio <= 2.0:
            return f"volume changed to {100 * vratio:.0f}% of the old mesh"
    counts_n, directed_n = _edge_counts(Fn, len(Vn))
    if not (counts_n == 2).all():
        return (
            f"no longer watertight ({int((counts_n == 1).sum())} boundary, "
            f"{int((counts_n > 2).sum())} non-manifold edges)"
        )
    if directed_n != 3 * len(Fn):
        return "no longer consistently oriented"
    return None


def check_remesh(
    V_old,
    F_old,
    V_new,
    F_new,
    max_bad_fraction: float = 0.01,
    min_area_ratio: float = 0.5,
    max_area_ratio: float = 2.0,
) -> str | None:
    """Why a remeshed surface must be rejected, or None when it is fine.

    Rejected when: empty; non-finite vertices; face indices out of range; more than
    ``max_bad_fraction`` of its faces degenerate (zero area); area below ``min_area_ratio`` or
    above ``max_area_ratio`` of the old one (collapsed or crumpled); more than
    ``max_bad_fraction`` of its faces flipped (normal opposite to all of the 4 nearest old
    faces' normals and to that of the closest old triangle, which tolerates thin sheets). For a
    closed (watertight, consistently oriented) input also: signed volume changed sign or by more than 2x, or the result is no
    longer closed.

    Args:
        V_old, F_old: [V, 3], [F, 3] the mesh before remeshing (numpy or torch).
        V_new, F_new: the remeshed mesh.
    """
    Vo, Fo = _to_numpy(V_old, F_old)
    Vn, Fn = _to_numpy(V_new, F_new)
    reason = _invalid(Vn, Fn)
    if reason is not None:
        return reason
    cr_o, a2_o, vol_o = _mesh_stats(Vo, Fo)
    cr_n, a2_n, vol_n = _mesh_stats(Vn, Fn)
    diag = float(np.linalg.norm(Vo.max(0) - Vo.min(0))) if len(Vo) else 1.0
    degenerate = a2_n <= 1e-12 * diag**2
    if degenerate.mean() > max_bad_fraction:
        return f"{int(degenerate.sum())} of {len(Fn)} faces degenerate (zero area)"
    reason = _area_change(a2_o, a2_n, min_area_ratio, max_area_ratio)
    if reason is not None:
        return reason
    flipped = _flipped_faces(Vo, Fo, Vn, Fn, cr_o, a2_o, cr_n, a2_n, degenerate, diag, max_bad_fraction * len(Fn))
    if flipped > max_bad_fraction * len(Fn):
        return f"{int(flipped)} of {len(Fn)} faces flipped against the old surface"
    return _closed_change(Vo, Fo, Vn, Fn, vol_o, vol_n, diag)


def safe_remesh(
    V,
    F,
    target_edge_length: float,
    log: Callable[[str], None] = print,
    iterations: int = 5,
    fallbacks: tuple[float, ...] = (1.5, 2.0),
    max_faces: int | None = 2_000_000,
):
    """Remesh with :func:`isotropic_remesh`, checked by :func:`check_remesh`, falling back safely.

    Tries ``target_edge_length``, then ``fallbacks`` times it (coarser, safer), then keeps the old
    mesh. A target that would give more than ``max_faces`` triangles (estimated from the area
    for equilateral triangles) is raised to fit first.

    Returns:
        (V, F, accepted, message): the new mesh and True, or the input mesh and False; the
        message says what happened (it is also passed to ``log``).
    """
    Vn, Fn = _to_numpy(V, F)
    target = float(target_edge_length)
    if max_faces is not None and len(Fn):
        area = 0.5 * _mesh_stats(Vn, Fn)[1].sum()
        est = area / (np.sqrt(3) / 4 * target**2)
        if est > max_faces:
            new_target = float(np.sqrt(area / (np.sqrt(3) / 4 * max_faces)))
            log(f"remesh: target edge {target:.4g} would give ~{est:.3g} faces; using {new_target:.4g} (max_faces={max_faces})")
            target = new_target
    reasons = []
    for j, factor in enumerate((1.0,) + tuple(fallbacks)):
        t = target * factor
        try:
            V2, F2 = isotropic_remesh(Vn, Fn, t, iterations=iterations)
            reason = check_remesh(Vn, Fn, V2, F2)
        except Exception as e:  # pymeshlab raises on non-manifold input and the like
            V2 = F2 = None
            reason = f"{type(e).__name__}: {e}"
        if reason is None:
            mel = float(np.linalg.norm(V2[F2[:, 0]] - V2[F2[:, 1]], axis=1).mean())
            msg = f"remeshed {len(Fn)} -> {len(F2)} faces (target edge {t:.4g}, mean edge {mel:.4g})"
            if j > 0:
                msg += f"; the finer targets were rejected: {'; '.join(reasons)}"
            log(msg)
            V2, F2 = _like(V, F, V2, F2)
            return V2, F2, True, msg
        reasons.append(f"target {t:.4g}: {reason}")
        log(f"remesh rejected at target edge {t:.4g}: {reason}")
    msg = f"remeshing rejected ({'; '.join(reasons)}); kept the old mesh ({len(Fn)} faces)"
    log(msg)
    return V, F, False, msg
