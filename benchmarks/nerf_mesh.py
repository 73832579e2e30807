"""The mesh of a trained radiance field, extracted again with the current code: stage times,
face counts and held-out scores.

    python benchmarks/nerf_mesh.py RUN --out COPY [--set mesh.max_lattice=1024 mesh.max_faces=0 ...] [--no-evaluate]

``RUN`` is a NeRF run folder (``reconstruct --method nerf``); its ``session.pt`` holds the field.
``COPY`` receives a copy of the run folder with the new ``mesh.ply`` (and, unless
``--no-evaluate``, ``metrics.json`` from ``studio.evaluation.evaluate_run``, the code of
``python -m studio evaluate``: ``mesh_iou`` is the ray-cast silhouettes of that mesh). The
overrides apply to the run's own config. Prints what it ran on, the time of each stage of
``studio.nerf.mesh.extract_mesh`` (timed one by one, in its order) and of the whole extraction.
"""

from __future__ import annotations

import os
import sys

# the package, not benchmarks/studio.py, must answer `import studio`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()  # as `python -m studio reconstruct` does

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def _timed_stages(session) -> dict[str, float]:
    """Each stage of ``extract_mesh`` on its own, with the session's field and settings."""
    import numpy as np
    import torch
    from skimage.measure import marching_cubes

    import studio.nerf.mesh as M
    from studio.geometry import decimate

    cfg, T = session.config.mesh, {}

    def timed(name, f, *a, **k):
        t = time.perf_counter()
        r = f(*a, **k)
        T[name] = time.perf_counter() - t
        return r

    voxel = M.lattice_voxel(cfg, session.grid, session.pixel_footprint)
    vol, lo = timed("density volume", M.density_volume, session.field, session.grid, voxel)
    n = len(session.cameras)
    views = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, max(1, cfg.threshold_views)))})
    mx = timed("ray maxima", M.ray_maxima, vol, lo, voxel, session.grid, session.cameras, views)
    tau, _ = timed("level", M.choose_level, mx, session.masks[views].reshape(len(views), -1))
    padded = np.pad(vol.cpu().numpy(), 1)
    padded[timed("cavities", M._cavities, padded, tau)] = 2 * tau
    verts, faces, _, _ = timed("marching cubes", marching_cubes, padded, level=tau, spacing=(voxel,) * 3)
    V, F = timed("decimation", decimate, verts.astype(np.float32), faces.astype(np.int64), cfg.max_faces)
    labels = torch.as_tensor(timed("components", M._components, F, len(V)))
    timed("visible components", M.seen_pixels, torch.as_tensor(V), torch.as_tensor(F), labels, int(labels.max()) + 1,
          session.cameras, session.masks)
    print(f"lattice {tuple(vol.shape)} (voxel {voxel:.5g}), marching cubes {len(faces)} faces, decimated {len(F)}")
    return T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-evaluate", action="store_true")
    ap.add_argument("--stages", action="store_true", help="also time each stage on its own (a second extraction)")
    args = ap.parse_args()

    from studio.config import apply_overrides
    from studio.data import load_dataset
    from studio.evaluation import evaluate_run
    from studio.nerf import NerfSession
    from studio.nerf.config import nerf_config_from_dict, nerf_config_to_dict
    from studio.precision import cpu_description
    from studio.runio import atomic_write_bytes, load_session_state, save_mesh

    print(f"machine: {cpu_description()}")
    d = json.loads((args.run / "config.json").read_text())
    if d.get("method") != "nerf":
        raise SystemExit(f"{args.run / 'config.json'}: not a NeRF run (method {d.get('method')!r})")
    cfg = nerf_config_from_dict(d["recon"])
    apply_overrides(cfg, list(args.set))
    r = d["run"]
    ds = load_dataset(r["data"], downscale=r.get("downscale", 1.0), holdout=r["holdout"],
                      pixel_offset=r.get("pixel_offset", 0.0))
    session = NerfSession.from_dataset(ds, cfg)
    session.load_state_dict(load_session_state(args.run, "cpu"))
    session.config = cfg  # the overrides, over the state's own config
    t = time.perf_counter()
    V, F = session.mesh_world()
    total = time.perf_counter() - t
    shutil.copytree(args.run, args.out, dirs_exist_ok=True)
    save_mesh(args.out / "mesh.ply", V, F)
    d["recon"], d["mesh"] = nerf_config_to_dict(cfg), {**session.mesh_info, "iteration": session.iteration}
    atomic_write_bytes(args.out / "config.json", json.dumps(d, indent=2).encode())
    info = session.mesh_info
    print(f"extract_mesh: {total:.1f} s; {len(F)} faces (marching cubes {info['faces_marching_cubes']}), "
          f"level {info['threshold']:.4g}, training-mask IoU {info['train_iou']:.5f}, "
          f"{info['components_dropped']} of {info['components']} components dropped")
    if args.stages:
        for name, s in _timed_stages(session).items():
            print(f"  {name:<20} {s:8.2f} s")
    if not args.no_evaluate:
        m = evaluate_run(args.out)
        print("held out: " + ", ".join(f"{k} {m[k]:.4f}" for k in ("iou", "mesh_iou", "psnr", "ssim") if k in m))


if __name__ == "__main__":
    main()
