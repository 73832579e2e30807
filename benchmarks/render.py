"""Rasterizer speed: forward + backward of a mask + G-buffer pass, median of repeated runs.

    python benchmarks/render.py [--repeats 7] [--device cpu]

Workload per run (what one NDS iteration does with the rasterizer): project a sphere to clip
space, rasterize with back-face culling, interpolate world positions and vertex normals,
antialias the coverage mask, an MSE mask loss plus a dummy loss on the G-buffers, backward to
the vertex positions. Targets (issue 2, 2-core CPU): 2k faces at 256x256 <= 0.05 s,
82k faces at 512x512 <= 0.25 s.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see studio/__init__.py
import sys  # noqa: E402

# the package, not benchmarks/studio.py, must answer `import studio`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import argparse
import statistics
import time

import torch
import trimesh

from studio.cameras import Cameras, intrinsics_from_fov
from studio.render import antialias, face_neighbors, interpolate_packed, rasterize


def sphere(faces: int):
    if faces > 50000:
        m = trimesh.creation.icosphere(6, radius=0.8)  # 81,920 faces
    else:
        m = trimesh.creation.uv_sphere(radius=0.8, count=[24, 24])  # 2,112 faces
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.int64)


def run_once(V, F, nbrs, cams, res, target):
    V = V.clone().requires_grad_(True)
    n, f = cams.near_far(torch.tensor([[-1.0] * 3, [1.0] * 3]))
    pos = cams.project_clip(V, n, f)
    frags = rasterize(pos, F, res, cull_backfaces=True)
    gb = interpolate_packed(torch.cat([V, V], -1), frags, F)  # positions + normals stand-in
    mask = antialias(frags.mask.to(V.dtype)[..., None], frags, pos, F, nbrs)[..., 0]
    loss = ((mask - target) ** 2).mean() + gb.square().mean()
    loss.backward()
    return frags


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    dev = torch.device(args.device)
    from studio.precision import cpu_description

    print(f"machine: {cpu_description()}; device {dev}")
    print(f"{'faces':>7} {'res':>8} {'covered px':>11} {'fwd+bwd s (median)':>19} {'min s':>7} {'target s':>9}")
    targets = {(2112, 256): 0.05, (81920, 512): 0.25}
    for nf in (2112, 81920):
        V, F = sphere(nf)
        V, F = V.to(dev), F.to(dev)
        nbrs = face_neighbors(F)
        for r in (256, 512):
            K = intrinsics_from_fov(40, r, r)
            cams = Cameras.look_at(torch.tensor([[0.3, -2.6, 0.8]]), torch.zeros(3), torch.tensor([0, 0, 1.0]), K, r, r).to(dev)
            target = torch.zeros(1, r, r, device=dev)
            target[:, r // 4 : 3 * r // 4, r // 4 : 3 * r // 4] = 1
            run_once(V, F, nbrs, cams, (r, r), target)  # warm-up
            ts = []
            for _ in range(args.repeats):
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                frags = run_once(V, F, nbrs, cams, (r, r), target)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                ts.append(time.perf_counter() - t0)
            tgt = targets.get((F.shape[0], r))
            print(
                f"{F.shape[0]:>7} {r:>4}x{r:<3} {int(frags.mask.sum()):>11} {statistics.median(ts):>19.4f} "
                f"{min(ts):>7.4f} {'' if tgt is None else f'{tgt:.2f}':>9}"
            )


if __name__ == "__main__":
    main()
