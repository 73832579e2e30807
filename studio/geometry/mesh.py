"""Triangle-mesh operations in plain torch: normals, edge lengths, topology, uniform Laplacian.

Meshes are ``V`` [V, 3] float vertices and ``F`` [F, 3] int64 faces, counter-clockwise seen from
outside (so the right-hand-rule normal points out). Every function takes its device and dtype
from its inputs and is differentiable with respect to ``V``.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

import studio.numerics  # noqa: F401  (MKL VML set up from one thread; see the module)
from studio.geometry.sparse import SparseSum

__all__ = [
    "MeshTopology",
    "face_areas",
    "face_cross",
    "face_normals",
    "mean_edge_length",
    "signed_volume",
    "topology_key",
    "vertex_normals",
]


def _check_mesh(V: Tensor, F: Tensor) -> None:
    assert V.dim() == 2 and V.shape[1] == 3, V.shape
    assert F.dim() == 2 and F.shape[1] == 3, F.shape
    assert not F.dtype.is_floating_point, F.dtype


def _face_cross(V: Tensor, F: Tensor, topology: "MeshTopology | None" = None) -> Tensor:
    """[F, 3] ``(v1 - v0) x (v2 - v0)``: the face normal scaled by twice the face area."""
    if topology is not None:
        # the topology's corner gather: its backward is a CSR product (studio/geometry/sparse.py)
        v = topology.corners(V).reshape(-1, 3, 3)
    else:
        # index_select, not V[F]: its backward is an index_add, ~2x faster on CPU than the
        # accumulating index_put that advanced indexing falls back to.
        v = V.index_select(0, F.reshape(-1)).reshape(-1, 3, 3)
    # unbind (its backward is one stack; three selects zero-fill a [F, 3, 3] gradient each) and
    # the cross product by components: fwd + bwd 6.4 ms against 10.1 ms for select + torch.cross
    # on 82k faces (AVX2 EPYC, 2 threads)
    v0, v1, v2 = v.unbind(1)
    ax, ay, az = (v1 - v0).unbind(1)
    bx, by, bz = (v2 - v0).unbind(1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], 1)


def face_normals(V: Tensor, F: Tensor) -> Tensor:
    """Unit face normals [F, 3] (right-hand rule over F's vertex order; zero for degenerate faces).

    Args:
        V: [V, 3] vertices.
        F: [F, 3] faces.
    """
    _check_mesh(V, F)
    return torch.nn.functional.normalize(_face_cross(V, F), dim=-1, eps=1e-20)


def face_areas(V: Tensor, F: Tensor) -> Tensor:
    """[F] triangle areas."""
    _check_mesh(V, F)
    return 0.5 * _face_cross(V, F).norm(dim=-1)


def _same_faces(topology: "MeshTopology | None", V: Tensor, F: Tensor) -> "MeshTopology | None":
    if topology is not None:
        assert topology.faces.shape == F.shape and topology.num_vertices == V.shape[0], (
            topology, tuple(F.shape), tuple(V.shape))
    return topology


def face_cross(V: Tensor, F: Tensor, topology: "MeshTopology | None" = None) -> Tensor:
    """[F, 3] unnormalized face normals ``(v1 - v0) x (v2 - v0)`` (length = twice the area).

    ``topology``: the :class:`MeshTopology` of ``F`` when there is one (the training loop): the
    same values, a faster backward.
    """
    _check_mesh(V, F)
    return _face_cross(V, F, _same_faces(topology, V, F))


def vertex_normals(V: Tensor, F: Tensor, cross: Tensor | None = None, topology: "MeshTopology | None" = None) -> Tensor:
    """Area-weighted unit vertex normals [V, 3] (zero for vertices in no face).

    Each face adds its area-scaled normal (half the edge cross product) to its three vertices;
    the sum is normalized. ``cross`` [F, 3]: :func:`face_cross` of (V, F) if already computed;
    ``topology``: F's :class:`MeshTopology`, whose face-to-vertex sum replaces the index_add.
    """
    _check_mesh(V, F)
    topology = _same_faces(topology, V, F)
    fn = _face_cross(V, F, topology) if cross is None else cross  # [F, 3], |fn| = 2 * area: area weighting
    if topology is not None:
        n = topology.face_to_vertex(fn)
    else:
        # one index_add over all three corners (same sums as three passes, one kernel)
        n = torch.zeros_like(V).index_add(0, F.reshape(-1), fn.repeat_interleave(3, dim=0))
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-20)


def signed_volume(V: Tensor, F: Tensor) -> Tensor:
    """Scalar signed volume (divergence theorem): positive for a closed mesh with outward normals."""
    _check_mesh(V, F)
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return (v0 * torch.cross(v1, v2, dim=-1)).sum() / 6.0


def _unique_edges(F: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unique undirected edges of F.

    Returns:
        edges: [E, 2] int64, ``edges[:, 0] < edges[:, 1]``, sorted lexicographically.
        inverse: [3F] edge id of every half-edge ``(F[f, k], F[f, (k + 1) % 3])``, f-major.
        counts: [E] number of half-edges (faces) on each edge.
    """
    he = torch.stack([F, F.roll(-1, dims=1)], dim=-1).reshape(-1, 2)  # [3F, 2]
    lo, hi = he.min(dim=1).values, he.max(dim=1).values
    n = int(hi.max()) + 1 if he.numel() else 1
    # A scalar key per edge: 1-D unique is ~20x faster than unique(dim=0) on CPU.
    keys, inverse, counts = torch.unique(lo * n + hi, return_inverse=True, return_counts=True)
    edges = torch.stack([keys // n, keys % n], dim=1)
    return edges, inverse, counts


def mean_edge_length(V: Tensor, F: Tensor, edges: Tensor | None = None) -> Tensor:
    """Scalar mean length over the unique edges of the mesh (``edges`` [E, 2] if precomputed)."""
    _check_mesh(V, F)
    if edges is None:
        edges = _unique_edges(F)[0]
    return (V[edges[:, 0]] - V[edges[:, 1]]).norm(dim=-1).mean()


def topology_key(F: Tensor, num_vertices: int) -> str:
    """A hash of the face array and the vertex count: equal keys mean the same topology."""
    h = hashlib.sha1()
    h.update(str((int(num_vertices), tuple(F.shape))).encode())
    h.update(F.detach().to("cpu", torch.int64).contiguous().numpy().tobytes())
    return h.hexdigest()


class MeshTopology:
    """Everything about a mesh that depends on its faces only, built once per topology.

    Rebuild it when remeshing changes F; compare :attr:`key` to tell. All index tensors live on
    ``F.device``.

    Attributes:
        num_vertices: V.
        faces: [F, 3] int64.
        edges: [E, 2] unique undirected edges, ``edges[:, 0] < edges[:, 1]``.
        edge_face_counts: [E] number of faces on each edge (1: boundary, 2: interior, >2:
            non-manifold).
        face_pairs: [P, 2] the two faces on each interior (exactly two-face) edge; used by the
            normal consistency loss.
        degree: [V] number of edge neighbours of each vertex.
        key: :func:`topology_key` of (F, V).
    """

    def __init__(self, F: Tensor, num_vertices: int | None = None):
        assert F.dim() == 2 and F.shape[1] == 3, F.shape
        F = F.long()
        if num_vertices is None:
            num_vertices = int(F.max()) + 1 if F.numel() else 0
        if F.numel() and (int(F.min()) < 0 or int(F.max()) >= num_vertices):
            raise ValueError(f"face indices out of range [0, {num_vertices})")
        self.num_vertices = int(num_vertices)
        self.faces = F
        self.key = topology_key(F, self.num_vertices)

        edges, inverse, counts = _unique_edges(F)
        self.edges = edges
        self.edge_face_counts = counts

        # Face pairs: group the half-edges by edge id; edges with exactly two faces give a pair.
        order = torch.argsort(inverse, stable=True)
        face_of_he = order // 3
        starts = torch.cumsum(counts, 0) - counts  # first half-edge of each edge in `order`
        interior = counts == 2
        s = starts[interior]
        self.face_pairs = torch.stack([face_of_he[s], face_of_he[s + 1]], dim=1)

        # Directed half-edges: an oriented manifold uses each directed edge once.
        n = max(self.num_vertices, 1)
        directed = (F * n + F.roll(-1, dims=1)).reshape(-1)
        self._directed_unique = int(torch.unique(directed).numel())

        # Uniform Laplacian L = D^-1 A - I (NDS) from a symmetric neighbour list; ``laplacian(V)``
        # is one CSR product A V (``self.adjacency`` below; a gather plus an index_add before, and
        # a COO torch.sparse.mm before that, both slower on CPU); the tests compare them.
        self._nbr_src = torch.cat([edges[:, 0], edges[:, 1]])  # vertex receiving the sum
        self._nbr_dst = torch.cat([edges[:, 1], edges[:, 0]])  # neighbour contributing
        deg = torch.zeros(self.num_vertices, dtype=torch.int64, device=F.device)
        deg.index_add_(0, self._nbr_src, torch.ones_like(self._nbr_src))
        self.degree = deg
        # The same sums as fixed CSR operators (studio/geometry/sparse.py), built here once:
        # A V for the Laplacian (A symmetric), V[F] and its backward, faces onto their vertices,
        # the two faces of each interior edge.
        nv, nf = self.num_vertices, self.num_faces
        self.adjacency = SparseSum(self._nbr_src, self._nbr_dst, nv, nv, symmetric=True)
        self.corners = SparseSum.gather(F.reshape(-1), nv)
        self.face_to_vertex = SparseSum(F.reshape(-1), torch.arange(3 * nf, device=F.device) // 3, nv, nf)
        self.pair_faces = (SparseSum.gather(self.face_pairs[:, 0], nf), SparseSum.gather(self.face_pairs[:, 1], nf))
        self._sparse_cache: dict = {}

    # ------------------------------------------------------------- counts
    @property
    def device(self) -> torch.device:
        return self.faces.device

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def num_boundary_edges(self) -> int:
        return int((self.edge_face_counts == 1).sum())

    @property
    def num_nonmanifold_edges(self) -> int:
        return int((self.edge_face_counts > 2).sum())

    @property
    def euler_characteristic(self) -> int:
        """V - E + F (2 for a sphere; vertices in no face are counted)."""
        return self.num_vertices - self.num_edges + self.num_faces

    @property
    def is_watertight(self) -> bool:
        """Every edge lies on exactly two faces (closed, edge-manifold)."""
        return self.num_faces > 0 and bool((self.edge_face_counts == 2).all())

    @property
    def is_oriented(self) -> bool:
        """No directed edge repeats: neighbouring faces have consistent winding."""
        return self._directed_unique == 3 * self.num_faces

    def __repr__(self) -> str:
        return (
            f"MeshTopology(V={self.num_vertices}, F={self.num_faces}, E={self.num_edges}, "
            f"boundary={self.num_boundary_edges}, chi={self.euler_characteristic})"
        )

    def to(self, device) -> "MeshTopology":
        return MeshTopology(self.faces.to(device), self.num_vertices)

    # ---------------------------------------------------------- Laplacian
    def laplacian(self, V: Tensor) -> Tensor:
        """Uniform Laplacian ``(D^-1 A - I) V`` [V, C]: mean of the neighbours minus the vertex.

        A vertex without neighbours gets ``-V`` (its row of D^-1 A is zero), as in NDS.
        """
        assert V.dim() == 2 and V.shape[0] == self.num_vertices, (V.shape, self.num_vertices)
        s = self.adjacency(V)  # the neighbours' sum (a CSR product both ways)
        inv_deg = 1.0 / self.degree.clamp(min=1).to(V.dtype)
        return s * inv_deg[:, None] - V

    def laplacian_matrix(self, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
        """``L = D^-1 A - I`` as a sparse COO tensor [V, V] (the slow reference for :meth:`laplacian`)."""
        device = torch.device(device) if device is not None else self.device
        k = (dtype, device)
        if k not in self._sparse_cache:
            n = self.num_vertices
            src, dst = self._nbr_src.to(device), self._nbr_dst.to(device)
            inv_deg = 1.0 / self.degree.to(device).clamp(min=1).to(dtype)
            diag = torch.arange(n, device=device)
            idx = torch.stack([torch.cat([src, diag]), torch.cat([dst, diag])])
            val = torch.cat([inv_deg[src], -torch.ones(n, dtype=dtype, device=device)])
            self._sparse_cache[k] = torch.sparse_coo_tensor(idx, val, (n, n), check_invariants=False).coalesce()
        return self._sparse_cache[k]
