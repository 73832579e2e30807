"""The mesh-side terms of an iteration: CSR operators against index_add, in one process.

    python benchmarks/mesh_ops.py [--faces 20480 81920 327680] [--repeats 30]

Forward + backward of what every iteration computes on the mesh (face normals ``V[F]``, the
area-weighted vertex normals, the uniform Laplacian term, the normal-consistency term), once
through the ``MeshTopology``'s fixed CSR operators (``studio/geometry/sparse.py``, what the
session uses) and once through the plain gather / ``index_add`` path (``topology=None``, what it
used before), alternating the two every repeat so that a drifting machine moves both alike.
The meshes are icospheres with their vertices shuffled (a remeshed mesh's vertex order is not
spatially coherent either). Prints the medians, their ratio, and what it ran on.
"""

from __future__ import annotations

import os

import sys  # noqa: E402

# the package, not benchmarks/studio.py, must answer `import studio`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()

import argparse
import statistics
import time

import torch
import trimesh

from studio.geometry import MeshTopology, face_cross, vertex_normals
from studio.nds.losses import laplacian_loss, normal_consistency_loss
from studio.precision import cpu_description


def shuffled_sphere(faces: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    sub = {20480: 5, 81920: 6, 327680: 7}.get(faces)
    if sub is None:
        raise SystemExit(f"--faces takes 20480, 81920 or 327680 (icosphere subdivisions 5-7), not {faces}")
    m = trimesh.creation.icosphere(sub)
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(len(m.vertices), generator=g)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(len(perm))
    V = torch.tensor(m.vertices, dtype=torch.float32)[perm]
    F = inv[torch.tensor(m.faces)]
    return V, F


def terms(V: torch.Tensor, F: torch.Tensor, topo: MeshTopology, csr: bool) -> torch.Tensor:
    t = topo if csr else None
    fc = face_cross(V, F, t)
    vn = vertex_normals(V, F, fc, t)
    if csr:
        lap = laplacian_loss(V, topo)
        nc = normal_consistency_loss(fc, topo)
    else:  # the neighbour sum as a gather and an index_add (the Laplacian before the CSR operator)
        s = torch.zeros_like(V).index_add(0, topo._nbr_src, V.index_select(0, topo._nbr_dst))
        lap = (s / topo.degree.clamp(min=1).to(V.dtype)[:, None] - V).square().sum(-1).mean()
        nc = normal_consistency_loss(fc, topo.face_pairs)
    return vn.sum() + 40 * lap + 0.1 * nc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, nargs="+", default=[20480, 81920])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    print(f"machine: {cpu_description()}")
    print(f"{'faces':>8} {'index_add ms':>13} {'CSR ms':>8} {'ratio':>6}")
    for nf in args.faces:
        V0, F = shuffled_sphere(nf)
        topo = MeshTopology(F, len(V0))
        times = {True: [], False: []}
        for i in range(args.repeats + 3):
            for csr in ((True, False) if i % 2 else (False, True)):
                V = V0.clone().requires_grad_()
                t0 = time.perf_counter()
                terms(V, F, topo, csr).backward()
                if i >= 3:  # warm-up: the first calls build the CSR matrices
                    times[csr].append(time.perf_counter() - t0)
        a, b = statistics.median(times[False]), statistics.median(times[True])
        print(f"{nf:>8} {a * 1e3:>13.2f} {b * 1e3:>8.2f} {a / b:>6.2f}")


if __name__ == "__main__":
    main()
