"""The fixed sparse operators (studio/geometry/sparse.py) against index_add and finite differences."""

import numpy as np
import pytest
import torch
import trimesh

from studio.geometry import MeshTopology, face_cross, vertex_normals
from studio.geometry.sparse import SparseSum
from studio.nds.losses import normal_consistency_loss


def _random_op(n_out=37, n_in=23, k=150, seed=0):
    g = torch.Generator().manual_seed(seed)
    pairs = torch.randperm(n_out * n_in, generator=g)[:k]  # distinct (row, col) pairs, unsorted
    return pairs // n_in, pairs % n_in, n_out, n_in


def _reference(rows, cols, n_out, x):
    return torch.zeros(n_out, *x.shape[1:], dtype=x.dtype).index_put_((rows,), x[cols], accumulate=True)


@pytest.mark.parametrize("shape", [(23,), (23, 3), (23, 2, 4)])
def test_sums_equal_an_accumulating_index_put(shape):
    rows, cols, n_out, n_in = _random_op()
    op = SparseSum(rows, cols, n_out, n_in)
    x = torch.randn(*shape, dtype=torch.float64)
    np.testing.assert_allclose(op(x).numpy(), _reference(rows, cols, n_out, x).numpy(), atol=1e-12)
    y = torch.randn(n_out, *shape[1:], dtype=torch.float64)
    np.testing.assert_allclose(op.T(y).numpy(), _reference(cols, rows, n_in, y).numpy(), atol=1e-12)


def test_the_index_add_path_gives_the_same_sums():
    """bfloat16 has no CSR product on the CPU: the fallback must agree with the CSR path."""
    rows, cols, n_out, n_in = _random_op(seed=1)
    op = SparseSum(rows, cols, n_out, n_in)
    x = torch.randn(n_in, 3).round()  # small integers: exact in bfloat16 sums of this size
    got = op(x.bfloat16()).float()
    np.testing.assert_array_equal(got.numpy(), op(x).numpy())


def test_gradients_by_finite_differences():
    rows, cols, n_out, n_in = _random_op(n_out=9, n_in=7, k=20, seed=2)
    op = SparseSum(rows, cols, n_out, n_in)
    x = torch.randn(n_in, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(op, (x,))
    assert torch.autograd.gradgradcheck(op, (x,))
    g = SparseSum.gather(torch.tensor([3, 0, 3, 6, 1]), 7)
    assert torch.autograd.gradcheck(lambda v: g(v).square(), (x,))


def test_gather_picks_rows_and_empty_operators_work():
    idx = torch.tensor([4, 4, 0, 2])
    x = torch.arange(10.0).reshape(5, 2)
    np.testing.assert_array_equal(SparseSum.gather(idx, 5)(x).numpy(), x[idx].numpy())
    empty = SparseSum(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), 3, 5)
    assert empty(x).shape == (3, 2) and not empty(x).any()


def test_mesh_terms_through_the_topology_match_trimesh_and_the_plain_path():
    m = trimesh.creation.icosphere(2)
    m.vertices += np.random.default_rng(0).normal(scale=0.02, size=m.vertices.shape)
    V = torch.tensor(m.vertices, dtype=torch.float64)
    F = torch.tensor(m.faces)
    T = MeshTopology(F, len(V))
    ref = trimesh.geometry.mean_vertex_normals(len(m.vertices), m.faces, m.face_normals * m.area_faces[:, None])
    np.testing.assert_allclose(vertex_normals(V, F, topology=T).numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(face_cross(V, F, T).numpy(), face_cross(V, F).numpy(), atol=1e-14)
    a = normal_consistency_loss(face_cross(V, F), T.face_pairs)
    b = normal_consistency_loss(face_cross(V, F, T), T)
    assert float(a) > 0 and abs(float(a) - float(b)) < 1e-14
    # the Laplacian's CSR product against the COO reference matrix
    np.testing.assert_allclose(T.laplacian(V).numpy(), (T.laplacian_matrix(torch.float64) @ V).numpy(), atol=1e-12)
    # gradients through the topology's operators, by finite differences on a small mesh
    s = trimesh.creation.icosphere(0)
    Vs = torch.tensor(s.vertices, dtype=torch.float64, requires_grad=True)
    Fs = torch.tensor(s.faces)
    Ts = MeshTopology(Fs, len(Vs))
    assert torch.autograd.gradcheck(lambda v: vertex_normals(v, Fs, topology=Ts), (Vs,))
    assert torch.autograd.gradcheck(lambda v: normal_consistency_loss(face_cross(v, Fs, Ts), Ts), (Vs,))


def test_a_topology_of_other_faces_is_refused():
    a, b = trimesh.creation.icosphere(1), trimesh.creation.icosphere(2)
    T = MeshTopology(torch.tensor(a.faces), len(a.vertices))
    with pytest.raises(AssertionError):
        face_cross(torch.tensor(b.vertices), torch.tensor(b.faces), T)
