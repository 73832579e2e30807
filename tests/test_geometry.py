"""Mesh ops against independent references: trimesh, hand computations, analytic silhouettes."""

from __future__ import annotations

import glob
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from studio.cameras import Cameras, decompose_projection, intrinsics_from_fov
from studio.geometry import (
    MeshTopology,
    VisualHullError,
    check_remesh,
    decimate,
    face_normals,
    isotropic_remesh,
    load_init_mesh,
    mean_edge_length,
    safe_remesh,
    signed_volume,
    sphere_mesh,
    vertex_normals,
    visual_hull,
)
from studio.geometry import remesh as remesh_mod

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _bumpy_sphere(subdivisions: int = 2, seed: int = 0) -> trimesh.Trimesh:
    """An icosphere with radially jittered vertices: irregular face areas and angles."""
    m = trimesh.creation.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    v = m.vertices * (1 + 0.15 * rng.random((len(m.vertices), 1)))
    return trimesh.Trimesh(v, m.faces, process=False)


def _torch(m: trimesh.Trimesh, dtype=torch.float64):
    return torch.tensor(m.vertices, dtype=dtype), torch.tensor(m.faces, dtype=torch.int64)


def _grid_mesh(n: int, h: float):
    """(n+1) x (n+1) planar grid, spacing h, each square split along its (+1, +1) diagonal."""
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    V = np.concatenate([ij * h, np.zeros((len(ij), 1))], 1)
    idx = lambda i, j: i * (n + 1) + j  # noqa: E731
    F = []
    for i in range(n):
        for j in range(n):
            F += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    return torch.tensor(V), torch.tensor(F, dtype=torch.int64)


# ---------------------------------------------------------------- normals
def test_face_normals_match_trimesh():
    m = _bumpy_sphere()
    V, F = _torch(m)
    np.testing.assert_allclose(face_normals(V, F).numpy(), m.face_normals, atol=1e-10)


def test_vertex_normals_are_area_weighted_like_trimesh():
    m = _bumpy_sphere()
    V, F = _torch(m)
    ref = trimesh.geometry.mean_vertex_normals(len(m.vertices), m.faces, m.face_normals * m.area_faces[:, None])
    np.testing.assert_allclose(vertex_normals(V, F).numpy(), ref, atol=1e-10)
    # On the regular icosahedron every weighting gives the radial direction (trimesh: angle-weighted).
    ico = trimesh.creation.icosphere(0)
    Vi, Fi = _torch(ico)
    np.testing.assert_allclose(vertex_normals(Vi, Fi).numpy(), ico.vertex_normals, atol=1e-10)
    assert float(signed_volume(Vi, Fi)) == pytest.approx(ico.volume, rel=1e-10)


def test_vertex_normals_gradcheck_and_dtype():
    m = _bumpy_sphere(0)
    V, F = _torch(m)
    V.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: vertex_normals(v, F), (V,))
    assert torch.autograd.gradcheck(lambda v: face_normals(v, F), (V,))
    assert vertex_normals(V.detach().float(), F).dtype == torch.float32


# --------------------------------------------------------------- topology
def test_icosphere_topology():
    m = trimesh.creation.icosphere(3)
    V, F = _torch(m)
    T = MeshTopology(F, len(V))
    assert T.num_edges == 3 * T.num_faces // 2 == len(m.edges_unique)
    assert T.euler_characteristic == 2
    assert T.is_watertight and T.is_oriented and T.num_boundary_edges == 0
    assert {tuple(e) for e in T.edges.tolist()} == {tuple(sorted(e)) for e in m.edges_unique.tolist()}
    # one face pair per interior edge, and the two faces really share exactly that edge
    assert T.face_pairs.shape == (T.num_edges, 2)
    fa, fb = F[T.face_pairs[:, 0]], F[T.face_pairs[:, 1]]
    shared = (fa[:, :, None] == fb[:, None, :]).sum((1, 2))
    assert bool((shared == 2).all()) and bool((T.face_pairs[:, 0] != T.face_pairs[:, 1]).all())
    assert {tuple(sorted(p)) for p in T.face_pairs.tolist()} == {tuple(sorted(p)) for p in m.face_adjacency.tolist()}


def test_open_and_inconsistent_topology():
    n = 4
    V, F = _grid_mesh(n, 1.0)
    T = MeshTopology(F)
    # hand count: 4n boundary edges, 3n^2 + 2n edges in all, chi = 1 for a disc
    assert T.num_boundary_edges == 4 * n
    assert T.num_edges == 3 * n * n + 2 * n
    assert T.euler_characteristic == 1
    assert not T.is_watertight and T.is_oriented
    assert len(T.face_pairs) == T.num_edges - 4 * n
    F2 = F.clone()
    F2[0] = F2[0, [0, 2, 1]]  # one face wound the other way
    assert not MeshTopology(F2).is_oriented
    assert MeshTopology(F2).key != T.key and MeshTopology(F.clone()).key == T.key


def test_mean_edge_length_matches_trimesh():
    m = _bumpy_sphere()
    V, F = _torch(m)
    assert float(mean_edge_length(V, F)) == pytest.approx(m.edges_unique_length.mean(), rel=1e-12)


# -------------------------------------------------------------- Laplacian
def test_laplacian_of_grid_by_hand():
    n, h = 6, 0.1
    V, F = _grid_mesh(n, h)
    T = MeshTopology(F, len(V))
    x = V[:, 0]
    # z = x^2: an interior vertex has neighbours at dx = +1, -1, 0, 0, +1, -1 (grid units), so
    # mean(z_nbr) - z = h^2 * (1 + 1 + 0 + 0 + 1 + 1) / 6 = 2 h^2 / 3; x and y are affine -> 0.
    P = torch.stack([x, V[:, 1], x**2], 1)
    L = T.laplacian(P)
    i = torch.arange(len(V))
    interior = ((i // (n + 1)) % n != 0) & ((i % (n + 1)) % n != 0)
    assert torch.allclose(L[interior, :2], torch.zeros(1, dtype=V.dtype), atol=1e-12)
    assert torch.allclose(L[interior, 2], torch.full((1,), 2 * h * h / 3, dtype=V.dtype), atol=1e-12)
    # Corner (0, 0): neighbours (1, 0), (1, 1), (0, 1) -> mean of x^2 = (h^2 + h^2 + 0) / 3.
    assert int(T.degree[0]) == 3
    assert float(L[0, 2]) == pytest.approx(2 * h * h / 3)
    assert float(L[0, 0]) == pytest.approx(2 * h / 3)


def test_laplacian_fast_matches_sparse_and_dense_reference():
    m = _bumpy_sphere()
    V, F = _torch(m)
    T = MeshTopology(F, len(V))
    # dense D^-1 A - I from trimesh's edge list
    A = np.zeros((len(V), len(V)))
    e = m.edges_unique
    A[e[:, 0], e[:, 1]] = A[e[:, 1], e[:, 0]] = 1
    Ld = A / A.sum(1, keepdims=True) - np.eye(len(V))
    ref = Ld @ m.vertices
    np.testing.assert_allclose(T.laplacian(V).numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(torch.sparse.mm(T.laplacian_matrix(torch.float64), V).numpy(), ref, atol=1e-12)
    # gradients with a random cotangent
    g = torch.randn_like(V)
    V1 = V.clone().requires_grad_(True)
    (T.laplacian(V1) * g).sum().backward()
    np.testing.assert_allclose(V1.grad.numpy(), Ld.T @ g.numpy(), atol=1e-12)
    # on a (convex) icosphere the Laplacian points inwards
    Vs, Fs = _torch(trimesh.creation.icosphere(2))
    assert bool(((MeshTopology(Fs, len(Vs)).laplacian(Vs) * Vs).sum(1) < 0).all())


# ------------------------------------------------------------ visual hull
def _sphere_views(n: int = 12, dist: float = 3.0, radius: float = 0.6, size: int = 64):
    """n cameras on a Fibonacci sphere looking at the origin, and exact silhouettes of a ball."""
    i = np.arange(n) + 0.5
    phi, th = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    eye = dist * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], -1)
    up = np.where(np.abs(eye[:, 2:3]) > 0.9 * dist, [[0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0]])
    K = intrinsics_from_fov(40, size, size)
    cams = Cameras.look_at(
        torch.tensor(eye, dtype=torch.float32), torch.zeros(3), torch.tensor(up, dtype=torch.float32), K, size, size
    )
    d = cams.pixel_rays().double()  # [N, H, W, 3]
    c = cams.centers.double()[:, None, None]
    b = (c * d).sum(-1)
    masks = b * b - ((c * c).sum(-1) - radius**2) >= 0  # the ray meets the ball (it lies in front)
    return cams, masks


BBOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def test_visual_hull_of_a_sphere():
    r, res = 0.6, 32
    cams, masks = _sphere_views(radius=r)
    V, F = visual_hull(cams, masks, BBOX, res)
    voxel = 2.0 / (res - 1)
    assert V.dtype == torch.float32 and F.dtype == torch.int64
    T = MeshTopology(F, len(V))
    assert T.is_watertight and T.is_oriented and T.euler_characteristic == 2
    assert float(signed_volume(V.double(), F)) > 0  # outward normals
    rad = V.norm(dim=1)
    assert float(rad.min()) > r - voxel and float(rad.max()) < r + 2 * voxel
    # it contains the ball (shrunk by one voxel for the marching-cubes chamfer)
    hull = trimesh.Trimesh(V.numpy(), F.numpy(), process=False)
    dirs = trimesh.creation.icosphere(2).vertices
    assert hull.contains(dirs * (r - voxel)).all()
    assert not hull.contains(dirs * (r + 3 * voxel)).any()
    assert 1000 < len(F) < 6000


def test_visual_hull_float_and_uint8_masks_agree():
    cams, masks = _sphere_views(n=6)
    V1, F1 = visual_hull(cams, masks, BBOX, 16)
    V2, F2 = visual_hull(cams, masks.to(torch.uint8) * 255, BBOX, 16)
    V3, F3 = visual_hull(cams, masks.float(), BBOX, 16)
    assert torch.equal(F1, F2) and torch.equal(F1, F3) and torch.equal(V1, V2) and torch.equal(V1, V3)


def test_visual_hull_errors_name_views_and_causes():
    cams, masks = _sphere_views(n=12)
    # Negated translation: cameras sit on the far side, the object is behind all of them.
    flipped = Cameras(cams.K, cams.R, -cams.t, cams.width, cams.height)
    with pytest.raises(VisualHullError, match=r"(?s)Views 0, 1, 2.*behind the camera.*convention"):
        visual_hull(flipped, masks, BBOX)
    with pytest.raises(VisualHullError, match=r"(?s)bbox min \[9\.0.*none of the bounding box inside their image"):
        visual_hull(cams, masks, BBOX + 10)
    # One view with an empty mask is named alone.
    m = masks.clone()
    m[3] = False
    with pytest.raises(VisualHullError, match=r"View 3 sees none of the bounding box inside their mask"):
        visual_hull(cams, m, BBOX)
    assert issubclass(VisualHullError, ValueError)


def test_visual_hull_error_when_views_disagree():
    # Two opposite cameras that each keep the left half of their image: disjoint half-spaces.
    K = intrinsics_from_fov(40, 32, 32)
    eye = torch.tensor([[3.0, 0, 0], [-3.0, 0, 0]])
    cams = Cameras.look_at(eye, torch.zeros(3), torch.tensor([0.0, 0, 1]), K, 32, 32)
    masks = torch.zeros(2, 32, 32, dtype=torch.bool)
    masks[:, :, :16] = True
    with pytest.raises(VisualHullError, match=r"(?s)disagree.*Views keeping the least of the box: [01] \("):
        visual_hull(cams, masks, BBOX, 16)


@pytest.mark.skipif(not (DATA / "dtu_scan65_400").exists(), reason="shared DTU data (../shared/data) not present")
def test_visual_hull_dtu_scan65():
    from skimage.io import imread

    d = DATA / "dtu_scan65_400"
    c = np.load(d / "cameras_sphere.npz")
    files = sorted(glob.glob(str(d / "mask" / "*.png")))
    Ks, Rs, ts = zip(*[decompose_projection(c[f"world_mat_{i}"] @ c[f"scale_mat_{i}"]) for i in range(len(files))])
    m = np.stack([imread(f) for f in files])
    m = m[..., 0] if m.ndim == 4 else m
    cams = Cameras(np.stack(Ks), np.stack(Rs), np.stack(ts), m.shape[2], m.shape[1])
    V, F = visual_hull(cams, torch.as_tensor(m), BBOX, 32)
    assert 1000 < len(F) < 8000  # NDS: "~2000 triangles" (the box here is the unit sphere's)
    T = MeshTopology(F, len(V))
    assert T.is_watertight and float(signed_volume(V.double(), F)) > 0


def test_sphere_mesh_and_load(tmp_path):
    bbox = torch.tensor([[0.0, 1.0, 2.0], [2.0, 4.0, 3.0]])
    V, F = sphere_mesh(bbox, 2)
    assert torch.allclose((V - torch.tensor([1.0, 2.5, 2.5])).norm(dim=1), torch.tensor(0.5), atol=1e-5)
    assert MeshTopology(F, len(V)).is_watertight and float(signed_volume(V.double(), F)) > 0
    path = tmp_path / "s.obj"
    trimesh.Trimesh(V.numpy(), F.numpy()).export(path)
    V2, F2 = load_init_mesh(path)
    assert V2.shape == V.shape and F2.shape == F.shape and F2.dtype == torch.int64
    assert torch.allclose(V2, V, atol=1e-5)
    with pytest.raises(FileNotFoundError):
        load_init_mesh(tmp_path / "missing.obj")


# --------------------------------------------------------------- remeshing
def test_isotropic_remesh_halves_edges_and_stays_closed():
    m = trimesh.creation.icosphere(3)
    V, F = _torch(m, torch.float32)
    mel = float(mean_edge_length(V, F))
    V2, F2 = isotropic_remesh(V, F, mel / 2)
    assert isinstance(V2, torch.Tensor) and V2.dtype == torch.float32 and F2.dtype == torch.int64
    assert float(mean_edge_length(V2, F2)) == pytest.approx(mel / 2, rel=0.25)
    T = MeshTopology(F2, len(V2))
    assert T.is_watertight and T.is_oriented and T.euler_characteristic == 2
    assert check_remesh(V, F, V2, F2) is None
    assert float(V2.norm(dim=1).min()) > 0.97 and float(V2.norm(dim=1).max()) < 1.01
    Vn, Fn = isotropic_remesh(m.vertices, m.faces, mel / 2)  # numpy in, numpy out
    assert isinstance(Vn, np.ndarray) and Fn.shape[1] == 3


def test_check_remesh_rejects_broken_meshes():
    m = trimesh.creation.icosphere(3)
    V, F = _torch(m)
    assert check_remesh(V, F, V, F) is None
    Vnan = V.clone()
    Vnan[5, 1] = float("nan")
    assert "non-finite" in check_remesh(V, F, Vnan, F)
    Fflip = F.clone()
    Fflip[::2] = Fflip[::2, [0, 2, 1]]
    assert "flipped" in check_remesh(V, F, V, Fflip)
    assert "degenerate" in check_remesh(V, F, torch.zeros_like(V), F)  # collapsed to a point
    assert "area shrank" in check_remesh(V, F, 0.5 * V, F)
    assert "flipped" in check_remesh(V, F, V, F[:, [0, 2, 1]])  # every face inverted
    assert "empty" in check_remesh(V, F, V[:0], F[:0])
    assert "watertight" in check_remesh(V, F, V, F[1:])
    # a thin sheet (a flat box) does not count as flipped: normals agree with a nearby old face
    box = trimesh.creation.box((1.0, 1.0, 0.01)).subdivide().subdivide()
    Vb, Fb = _torch(box)
    V2, F2 = isotropic_remesh(Vb, Fb, 0.1)
    assert check_remesh(Vb, Fb, V2, F2) is None


def test_safe_remesh_falls_back(monkeypatch):
    m = trimesh.creation.icosphere(2)
    V, F = _torch(m, torch.float32)
    mel = float(mean_edge_length(V, F))
    logs = []
    V2, F2, ok, msg = safe_remesh(V, F, mel / 2, log=logs.append)
    assert ok and len(F2) > len(F) and "remeshed" in msg and logs[-1] == msg

    real = remesh_mod.isotropic_remesh
    calls = []

    def broken_first(Vx, Fx, target, iterations=5):
        calls.append(target)
        Vr, Fr = real(Vx, Fx, target, iterations=iterations)
        if len(calls) == 1:
            Vr = Vr.copy()
            Vr[0] = np.nan
        return Vr, Fr

    monkeypatch.setattr(remesh_mod, "isotropic_remesh", broken_first)
    V3, F3, ok, msg = safe_remesh(V, F, mel / 2, log=logs.append)
    assert ok and calls == pytest.approx([mel / 2, 0.75 * mel]) and "non-finite" in msg
    assert isinstance(V3, torch.Tensor) and check_remesh(V, F, V3, F3) is None

    def always_raises(*a, **k):
        raise RuntimeError("pymeshlab failed")

    monkeypatch.setattr(remesh_mod, "isotropic_remesh", always_raises)
    V4, F4, ok, msg = safe_remesh(V, F, mel / 2, log=logs.append)
    assert not ok and V4 is V and F4 is F and "kept the old mesh" in msg and msg.count("pymeshlab failed") == 3


def test_safe_remesh_caps_face_count():
    m = trimesh.creation.icosphere(1)
    V, F = _torch(m, torch.float32)
    logs = []
    V2, F2, ok, _ = safe_remesh(V, F, 1e-4, log=logs.append, max_faces=3000)
    assert ok and len(F2) < 6000 and "max_faces" in logs[0]
    assert math.isfinite(float(V2.sum()))


# --------------------------------------------------------------- decimation
def _sphere_and_plate(n: int = 160) -> tuple[np.ndarray, np.ndarray, float]:
    """Marching cubes of a sphere of radius 0.6 and a plate 0.03 thick (~2 voxels) beside it."""
    from skimage.measure import marching_cubes

    x = np.linspace(-1, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    sphere = np.sqrt(X**2 + Y**2 + Z**2) - 0.6
    plate = np.maximum(np.abs(Z) - 0.015, np.maximum(np.abs(X - 0.8) - 0.15, np.abs(Y) - 0.3))
    h = 2 / (n - 1)
    V, F, _, _ = marching_cubes(np.minimum(sphere, plate), 0.0, spacing=(h,) * 3)
    return V - 1, F, h


def test_decimation_keeps_the_surface_its_thin_parts_and_its_winding():
    V, F, h = _sphere_and_plate()
    full = trimesh.Trimesh(V, F, process=False)
    assert len(F) > 80_000 and full.volume > 0
    V2, F2 = decimate(V, F, 20_000)
    assert isinstance(V2, np.ndarray) and F2.dtype == np.int64
    assert 18_000 <= len(F2) <= 20_000
    assert np.isin(np.arange(len(V2)), F2).all()  # no vertex without a face
    small = trimesh.Trimesh(V2, F2)  # merges nothing: closed and outward as marching cubes gave it
    assert small.is_watertight and small.is_winding_consistent
    assert small.volume == pytest.approx(full.volume, rel=0.01)
    # Both ways within a fraction of a voxel (trimesh's closest points, not the decimator's error).
    far = max(float(np.abs(trimesh.proximity.closest_point(small, full.sample(5000, seed=1))[1]).max()),
              float(np.abs(trimesh.proximity.closest_point(full, small.sample(5000, seed=2))[1]).max()))
    assert far < 0.5 * h, (far, h)
    # The plate (two voxels thick) is still there: rays through it hit the decimated mesh.
    o = np.stack([np.linspace(0.7, 0.9, 9), np.zeros(9), np.full(9, 1.0)], 1)
    hits = trimesh.ray.ray_triangle.RayMeshIntersector(small).intersects_any(o, np.tile([0.0, 0, -1], (9, 1)))
    assert hits.all()


def test_decimation_leaves_small_meshes_and_keeps_the_container_type():
    m = trimesh.creation.icosphere(2)
    V, F = _torch(m, torch.float32)
    assert decimate(V, F, 10_000) == (V, F)  # already small: the same objects
    assert decimate(V, F, 0)[0] is V  # 0: no limit
    V2, F2 = decimate(V, F, 100)
    assert isinstance(V2, torch.Tensor) and V2.dtype == torch.float32 and F2.dtype == torch.int64
    assert 80 <= len(F2) <= 100 and MeshTopology(F2, len(V2)).is_watertight
