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
import common  # noqa: E402  (the repository root on sys.path)
import torch  # noqa: E402
import trimesh  # noqa: E402

from studio.cameras import Cameras, intrinsics_from_fov  # noqa: E402
from studio.render import antialias, face_neighbors, interpolate_packed, rasterize  # noqa: E402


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
    ap = common.parser(__doc__)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    dev = torch.device(args.device)
    machine = common.machine()
    print(f"{common.machine_text(machine)}; device {dev}")
    targets = {(2112, 256): 0.05, (81920, 512): 0.25}
    sync = torch.cuda.synchronize if dev.type == "cuda" else None
    rows = []
    for nf in (2112, 81920):
        V, F = sphere(nf)
        V, F = V.to(dev), F.to(dev)
        nbrs = face_neighbors(F)
        for r in (256, 512):
            K = intrinsics_from_fov(40, r, r)
            cams = Cameras.look_at(torch.tensor([[0.3, -2.6, 0.8]]), torch.zeros(3), torch.tensor([0, 0, 1.0]), K, r, r).to(dev)
            target = torch.zeros(1, r, r, device=dev)
            target[:, r // 4 : 3 * r // 4, r // 4 : 3 * r // 4] = 1
            frags = run_once(V, F, nbrs, cams, (r, r), target)
            t = common.spread(common.repeat(lambda: run_once(V, F, nbrs, cams, (r, r), target), args.repeats, warmup=0, sync=sync))  # warmed up by the call above
            rows.append({"faces": int(F.shape[0]), "resolution": f"{r}x{r}", "covered_px": int(frags.mask.sum()),
                         "median_s": t["median"], "min_s": t["min"], "max_s": t["max"], "target_s": targets.get((F.shape[0], r)),
                         "device": str(dev), "wait_policy": os.environ.get("OMP_WAIT_POLICY")})
            print(f"{F.shape[0]} faces {r}x{r}: {t['median']:.4f} s median", flush=True)
    common.print_table(rows, ["faces", "resolution", "covered_px", "median_s", "min_s", "max_s", "target_s"],
                       ["faces", "resolution", "covered px", "fwd+bwd s (median)", "min s", "max s", "target s"], digits=4)
    summary = [common.case(f"rasterize + interpolate + antialias, forward + backward, {r['faces']:,} faces at {r['resolution']}"
                           f" ({r['wait_policy']})", f"{r['median_s']:.3f} s (median of {args.repeats})",
                           f"<= {r['target_s']} s" if r["target_s"] else "") for r in rows]
    common.write_result("render", rows, machine, summary, args=args)

if __name__ == "__main__":
    main()
