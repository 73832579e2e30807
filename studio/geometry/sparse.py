"""Fixed sparse 0/1 operators: the mesh-side sums of every iteration without scatter-adds.

A mesh's corners, edge neighbours and face pairs are fixed between remeshes, yet every
iteration sums rows over them: a face normal onto its three vertices, a vertex's neighbours for
the Laplacian, and the backward of every gather (``V[F]``'s gradient is a sum over the corners
of each vertex). ``index_add`` does those sums with a scatter-add that the CPU runs nearly
serially: 3.5 ms for 246k rows of 3 on 2 cores, against 0.5-0.6 ms for the same sum as a CSR
sparse-matrix product (measured on the AVX2 EPYC; 1.7 ms against 8.1 ms on one thread).
:class:`SparseSum` builds the CSR matrix once per topology and uses it in both directions.

Devices or dtypes without CSR products (MPS, half precision on CPU) take the ``index_add`` path;
both give the same sums up to float rounding (the tests compare them).
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

__all__ = ["SparseSum"]

_CSR_DTYPES = (torch.float32, torch.float64)


class SparseSum:
    """``y = M x`` for a fixed 0/1 matrix ``M`` [n_out, n_in] given by its nonzeros:
    ``y[rows[k]] += x[cols[k]]`` for every k. Differentiable in ``x`` (the backward is
    ``M^T g``); ``M`` itself has no gradient.

    Args:
        rows: [K] int, in [0, n_out).
        cols: [K] int, in [0, n_in). Each (row, col) pair at most once.
        n_out, n_in: the matrix shape.
        symmetric: ``M^T = M`` (then :attr:`T` is this operator itself).
    """

    def __init__(self, rows: Tensor, cols: Tensor, n_out: int, n_in: int, symmetric: bool = False) -> None:
        assert rows.dim() == 1 and rows.shape == cols.shape, (rows.shape, cols.shape)
        self.rows, self.cols = rows.long(), cols.long()
        self.shape = (int(n_out), int(n_in))
        k = self.rows.shape[0]
        ar = torch.arange(k, device=self.rows.device)
        # a pure gather (one nonzero per output row, in order) runs forward as index_select
        self._gather = k == self.shape[0] and bool((self.rows == ar).all())
        self._csr: dict = {}
        self._transpose: SparseSum | None = self if symmetric else None

    @classmethod
    def gather(cls, index: Tensor, n_in: int) -> "SparseSum":
        """``x[index]``: [K] rows picked from [n_in, ...] (its backward sums them back)."""
        index = index.long()
        return cls(torch.arange(index.shape[0], device=index.device), index, index.shape[0], n_in)

    @property
    def T(self) -> "SparseSum":
        """The transpose ``M^T`` (built once; e.g. a gather's transpose sums rows into their index)."""
        if self._transpose is None:
            t = SparseSum(self.cols, self.rows, self.shape[1], self.shape[0])
            t._transpose = self
            self._transpose = t
        return self._transpose

    @property
    def nnz(self) -> int:
        return int(self.rows.shape[0])

    def __call__(self, x: Tensor) -> Tensor:
        """[n_in, ...] -> [n_out, ...]."""
        assert x.shape[0] == self.shape[1], (x.shape, self.shape)
        return _SparseSumFunction.apply(x, self)

    def __repr__(self) -> str:
        return f"SparseSum({self.shape[0]}x{self.shape[1]}, nnz={self.nnz})"

    # ------------------------------------------------------------------ no autograd
    def apply(self, x: Tensor) -> Tensor:
        """``M x`` without building a graph (the forward and, through :attr:`T`, the backward)."""
        if self._gather:
            return x.index_select(0, self.cols.to(x.device))
        shape = (self.shape[0], *x.shape[1:])
        x2 = x.reshape(x.shape[0], -1)
        if self.nnz and x2.shape[1] and x.device.type in ("cpu", "cuda") and x.dtype in _CSR_DTYPES:
            return (self._matrix(x.dtype, x.device) @ x2.contiguous()).reshape(shape)
        out = x2.new_zeros(self.shape[0], x2.shape[1])
        out.index_add_(0, self.rows.to(x.device), x2.index_select(0, self.cols.to(x.device)))
        return out.reshape(shape)

    def _matrix(self, dtype: torch.dtype, device: torch.device) -> Tensor:
        key = (dtype, device)
        m = self._csr.get(key)
        if m is None:
            rows, cols = self.rows.to(device), self.cols.to(device)
            order = torch.argsort(rows * max(self.shape[1], 1) + cols)  # by row, then column
            rows, cols = rows[order], cols[order]
            crow = torch.zeros(self.shape[0] + 1, dtype=torch.int64, device=device)
            crow[1:] = torch.bincount(rows, minlength=self.shape[0]).cumsum(0)
            with warnings.catch_warnings():  # "Sparse CSR tensor support is in beta state"
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
                m = torch.sparse_csr_tensor(crow, cols, torch.ones(len(cols), dtype=dtype, device=device),
                                            size=self.shape, check_invariants=False)
            self._csr[key] = m
        return m


class _SparseSumFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, op: SparseSum) -> Tensor:
        ctx.op = op
        return op.apply(x)

    @staticmethod
    def backward(ctx, g: Tensor):
        # through __call__, so that a double backward (gradcheck's gradgradcheck) still works
        return ctx.op.T(g), None
