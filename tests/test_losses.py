"""Tests of the NDS loss terms against hand-computed values on tiny meshes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from studio.geometry.mesh import MeshTopology
from studio.nds.losses import (
    LossWeights,
    laplacian_loss,
    mask_loss,
    normal_consistency_loss,
    sample_subset,
    shading_loss,
)

# A corner tetrahedron and its 6 unique edges (every vertex pair).
TET_V = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]
TET_EDGES = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
TET_FACES = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]


def _lap(V, faces, n: int | None = None):
    """The product's Laplacian term (``laplacian_loss`` on the faces' ``MeshTopology``)."""
    V = V if isinstance(V, torch.Tensor) else torch.tensor(V)
    return laplacian_loss(V, MeshTopology(torch.tensor(faces), V.shape[0] if n is None else n))


def _square(h: float):
    """Unit square split along 0-2, vertex 2 lifted by h: faces (0,1,2), (0,2,3)."""
    V = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, h), (0.0, 1.0, 0.0)]
    faces = [(0, 1, 2), (0, 2, 3)]
    edges = [(0, 1), (1, 2), (0, 2), (2, 3), (0, 3)]
    return V, faces, edges


def _hand_laplacian(V, edges) -> float:
    """mean_i ||mean(neighbours of i) - v_i||^2 in plain Python."""
    nbrs = {i: [] for i in range(len(V))}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    total = 0.0
    for i, v in enumerate(V):
        if nbrs[i]:
            mean = [sum(V[j][k] for j in nbrs[i]) / len(nbrs[i]) for k in range(3)]
        else:
            mean = [0.0, 0.0, 0.0]
        total += sum((mean[k] - v[k]) ** 2 for k in range(3))
    return total / len(V)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


# ----------------------------------------------------------------------------------------------
# Laplacian


def test_laplacian_tetrahedron_by_hand():
    # Each vertex's neighbours are the 3 others: (L V)_i = (S - v_i)/3 - v_i with S = (1,1,1).
    # v0: (1/3, 1/3, 1/3) -> 1/3; v1..v3: e.g. (-1, 1/3, 1/3) -> 11/9. Mean (1/3 + 3*11/9)/4 = 1.
    expected = (1 / 3 + 3 * (1 + 2 / 9)) / 4
    assert expected == pytest.approx(1.0)
    assert _hand_laplacian(TET_V, TET_EDGES) == pytest.approx(expected)
    got = _lap(TET_V, TET_FACES)
    assert got.shape == () and got.item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("h", [0.0, 0.5, -1.25])
def test_laplacian_displaced_square_by_hand(h):
    V, faces, edges = _square(h)
    # Degrees: v0 3 (1,2,3), v1 2 (0,2), v2 3 (0,1,3), v3 2 (0,2).
    # v0: mean(v1,v2,v3) - v0 = (2/3, 2/3, h/3); v1: mean(v0,v2) - v1 = (-1/2, 1/2, h/2);
    # v2: mean(v0,v1,v3) - v2 = (-2/3, -2/3, -h); v3: mean(v0,v2) - v3 = (1/2, -1/2, h/2).
    expected = (
        (4 / 9 + 4 / 9 + h * h / 9) + (1 / 4 + 1 / 4 + h * h / 4)
        + (4 / 9 + 4 / 9 + h * h) + (1 / 4 + 1 / 4 + h * h / 4)
    ) / 4
    assert _hand_laplacian(V, edges) == pytest.approx(expected)
    got = _lap(V, faces)
    assert got.item() == pytest.approx(expected, rel=1e-6)


def test_laplacian_matches_dense_reference_on_a_grid_with_gradients():
    # A 5x4 grid of vertices, two triangles per cell, random heights.
    nx, ny = 5, 4
    idx = lambda i, j: j * nx + i  # noqa: E731
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            faces += [(idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)),
                      (idx(i, j), idx(i + 1, j + 1), idx(i, j + 1))]
    edges = sorted({tuple(sorted((f[a], f[b]))) for f in faces for a, b in ((0, 1), (1, 2), (2, 0))})
    g = torch.Generator().manual_seed(0)
    V = torch.randn(nx * ny, 3, generator=g, dtype=torch.float64, requires_grad=True)
    E = torch.tensor(edges)

    # Slow reference: dense L = D^-1 A - I.
    N = V.shape[0]
    A = torch.zeros(N, N, dtype=torch.float64)
    A[E[:, 0], E[:, 1]] = 1
    A[E[:, 1], E[:, 0]] = 1
    L = A / A.sum(1, keepdim=True) - torch.eye(N, dtype=torch.float64)
    ref = (L @ V).square().sum(1).mean()
    topo = MeshTopology(torch.tensor(faces), N)
    got = laplacian_loss(V, topo)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, ref)
    (g_got,) = torch.autograd.grad(got, V)
    (g_ref,) = torch.autograd.grad(ref, V)
    torch.testing.assert_close(g_got, g_ref)
    assert torch.autograd.gradcheck(lambda v: laplacian_loss(v, topo), (V,))


def test_laplacian_isolated_vertex_follows_nds():
    # Vertex 4 is in no edge: (L V)_4 = -v_4 (PyTorch3D / NDS convention).
    V = TET_V + [(2.0, 0.0, 0.0)]
    got = _lap(V, TET_FACES, n=5).item()
    expected = (4 * 1.0 + 4.0) / 5
    assert _hand_laplacian(V, TET_EDGES) == pytest.approx(expected)
    assert got == pytest.approx(expected, rel=1e-6)


def test_laplacian_translation_invariance_and_hexagon_by_hand():
    V = torch.tensor(TET_V)
    torch.testing.assert_close(_lap(V + torch.tensor([3.0, -2.0, 7.0]), TET_FACES), _lap(V, TET_FACES))
    # A hexagon around a centre: the centre's Laplacian is 0, the rim's is not.
    rim = [(math.cos(k * math.pi / 3), math.sin(k * math.pi / 3), 0.0) for k in range(6)]
    Vh = [(0.0, 0.0, 0.0)] + rim
    edges = [(0, k) for k in range(1, 7)] + [(k, k % 6 + 1) for k in range(1, 7)]
    got = _lap(Vh, [(0, k, k % 6 + 1) for k in range(1, 7)]).item()
    assert got == pytest.approx(_hand_laplacian(Vh, edges), rel=1e-6)


# ----------------------------------------------------------------------------------------------
# Normal consistency


@pytest.mark.parametrize("h", [0.0, 0.5, 2.0])
def test_normal_consistency_displaced_square_by_hand(h):
    V, faces, _ = _square(h)
    normals = [_cross(_sub(V[b], V[a]), _sub(V[c], V[a])) for a, b, c in faces]
    # n0 = (0, -h, 1), n1 = (-h, 0, 1): cos = 1 / (1 + h^2), loss = (h^2 / (1 + h^2))^2.
    assert normals == [(0.0, -h, 1.0), (-h, 0.0, 1.0)]
    expected = (h * h / (1 + h * h)) ** 2
    got = normal_consistency_loss(torch.tensor(normals), torch.tensor([[0, 1]]))
    assert got.shape == () and got.item() == pytest.approx(expected, abs=1e-7)


def test_normal_consistency_regular_tetrahedron_by_hand():
    # Regular tetrahedron: the normal of the face opposite v_i is -v_i / |v_i|; any two face
    # normals have cos = -1/3, so every pair gives (1 + 1/3)^2 = 16/9. Unnormalized on purpose.
    verts = [(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)]
    normals = torch.tensor([[-2.5 * c for c in v] for v in verts], dtype=torch.float64)
    pairs = torch.tensor([(a, b) for a in range(4) for b in range(a + 1, 4)])
    got = normal_consistency_loss(normals, pairs)
    assert got.dtype == torch.float64
    assert got.item() == pytest.approx(16 / 9, rel=1e-12)


def test_normal_consistency_gradient_through_vertices():
    V = torch.tensor(_square(0.5)[0], dtype=torch.float64, requires_grad=True)
    F = torch.tensor(_square(0.5)[1])

    def loss(v):
        n = torch.linalg.cross(v[F[:, 1]] - v[F[:, 0]], v[F[:, 2]] - v[F[:, 0]], dim=1)
        return normal_consistency_loss(n, torch.tensor([[0, 1]]))

    assert torch.autograd.gradcheck(loss, (V,))
    (g,) = torch.autograd.grad(loss(V), V)
    assert g[2, 2] > 0  # lowering the lifted vertex flattens the pair


# ----------------------------------------------------------------------------------------------
# Image terms


def test_mask_loss_matches_numpy():
    rng = np.random.default_rng(0)
    pred = rng.random((2, 5, 7)).astype(np.float32)
    gt = rng.random((2, 5, 7)) > 0.5
    got = mask_loss(torch.from_numpy(pred), torch.from_numpy(gt))
    assert got.shape == () and got.dtype == torch.float32
    assert got.item() == pytest.approx(float(np.mean((pred - gt.astype(np.float32)) ** 2)), rel=1e-6)


def test_shading_loss_matches_numpy():
    rng = np.random.default_rng(1)
    pred, gt = rng.random((50, 3)), rng.random((50, 3))
    got = shading_loss(torch.from_numpy(pred), torch.from_numpy(gt))
    assert got.dtype == torch.float64
    assert got.item() == pytest.approx(float(np.mean(np.abs(pred - gt))), rel=1e-12)
    l2 = shading_loss(torch.from_numpy(pred), torch.from_numpy(gt), "l2")  # the polish's default
    assert l2.item() == pytest.approx(float(np.mean((pred - gt) ** 2)), rel=1e-12)
    with pytest.raises(ValueError, match="'l3'"):
        shading_loss(torch.from_numpy(pred), torch.from_numpy(gt), "l3")


def test_sample_subset_fraction_cap_and_validity():
    n = 1000
    idx = sample_subset(n, 0.75, 0, torch.Generator().manual_seed(3))
    assert idx.dtype == torch.int64 and idx.numel() == 750
    assert int(idx.min()) >= 0 and int(idx.max()) < n
    assert idx.unique().numel() == idx.numel()  # without replacement
    assert bool((idx[1:] > idx[:-1]).all())  # sorted
    # Seeded generators reproduce; different seeds differ; the cap limits the count.
    assert torch.equal(idx, sample_subset(n, 0.75, 0, torch.Generator().manual_seed(3)))
    assert not torch.equal(idx, sample_subset(n, 0.75, 0, torch.Generator().manual_seed(4)))
    assert sample_subset(n, 0.75, 100, torch.Generator().manual_seed(3)).numel() == 100
    # Usable for gathering the candidates (packed pixel indices) of a [B, H, W, C] image.
    cand = (torch.rand(2, 16, 20) > 0.4).reshape(-1).nonzero()[:, 0]
    pick = cand[sample_subset(len(cand), 0.5, 0, torch.Generator().manual_seed(0))]
    assert bool((pick[1:] > pick[:-1]).all()) and pick.numel() == int(0.5 * len(cand))


def test_sample_subset_edge_cases():
    assert sample_subset(0, 0.75).numel() == 0
    assert sample_subset(1, 0.1).tolist() == [0]  # at least one
    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    assert sample_subset(5, 1.0, 0, g).tolist() == [0, 1, 2, 3, 4]  # all, in order
    assert sample_subset(4, 0.9, 8, g).numel() == 3
    g2 = torch.Generator().manual_seed(0)
    assert sample_subset(4, 1.0, 8, g2).numel() == 4 and sample_subset(1, 0.3, 0, g2).tolist() == [0]
    assert torch.equal(g2.get_state(), state)  # every candidate taken: no draw, generator untouched
    assert not torch.equal(g.get_state(), state)  # a real draw advanced it
    assert sample_subset(5, 0.5, 10, g).numel() == 2
    with pytest.raises(ValueError, match="fraction"):
        sample_subset(5, 0.0)


def test_loss_weights_defaults():
    w = LossWeights()
    assert (w.mask, w.shading, w.laplacian, w.normal, w.shading_fraction) == (2.0, 1.0, 40.0, 0.1, 0.75)


def test_edge_length_loss_by_hand():
    from studio.nds.losses import edge_length_loss

    V = torch.tensor([[0.0, 0, 0], [3.0, 0, 0], [0, 4.0, 0]], dtype=torch.float64, requires_grad=True)
    E = torch.tensor([[0, 1], [1, 2], [0, 2]])
    loss = edge_length_loss(V, E)
    assert float(loss) == pytest.approx((9 + 25 + 16) / 3)
    assert torch.autograd.gradcheck(lambda v: edge_length_loss(v, E), (V,))
