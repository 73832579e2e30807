"""The volumetric (NeRF) baseline against the mesh method on LEO's split (issue 18).

    python benchmarks/nerf.py [--scenes satellite hubble] [--iterations N] [--holdout 6]
                              [--compare-mesh] [--repeats R] [--cli] [--out DIR] [--set KEY=VALUE ...]

Scenes: the procedural satellite (the embedded default scene) and the Hubble model of
``../shared/data/hubble`` (rendered once by ``studio synth``, as ``benchmarks/leo.py`` does;
skipped when absent): 60 views of 256x256 in a tumble, every 6th held out (50 train, 10 scored).
For each scene it fits ``studio.nerf`` (its default preset unless ``--iterations`` / ``--set``)
and reports, over the held-out views, the scores of ``studio.evaluation.scored_views`` (the
mesh method's own: ``iou`` of the opacity > 1/2 mask, ``psnr`` and ``ssim`` inside the true
mask, LEO's whole-frame ``ssim_full``), the IoU of the marching-cubes mesh rasterized with
``studio.nds.snapshot.RenderSnapshot`` (mode "mask", the same ray-cast silhouette for both
methods), and the wall time: data loading, fit, marching cubes and the run folder (as the
command ``reconstruct DATA --out DIR --holdout 6 --method nerf`` does). ``--cli`` times that
command itself in a child process instead (it needs the CLI's ``--method nerf``).
``--compare-mesh`` also fits the mesh method's default preset in the same process (its
``ssim`` is the goal the NeRF's must reach). Goals (2 cores, AVX2): ssim >= the mesh default's,
mask IoU >= 0.95 (opacity and mesh), the whole command <= 600 s. With ``--repeats`` > 1 the
table shows medians.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the package, not benchmarks/studio.py

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()  # as `python -m studio reconstruct` does

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KEYS = ("iou", "mesh_iou", "psnr", "ssim", "ssim_full", "seconds")


def scene_dir(name: str) -> Path | None:
    from studio.data.default_scene import default_cache_dir, default_scene
    from studio.data.synth import SynthConfig, synthesize

    if name == "satellite":
        return default_scene()
    if name == "hubble":
        glb = DATA / "hubble" / "hubble.glb"
        if not glb.exists():
            return None
        out = default_cache_dir().parent / "hubble-60-256"
        if not (out / "poses.json").exists():
            synthesize(SynthConfig(mesh=glb, out=out, views=60, resolution=256, trajectory="tumble", seed=0))
        return out
    return Path(name)


def score(snap, V, F, norm, ds) -> dict:
    from studio.evaluation import METRIC_KEYS, mesh_iou, scored_views

    per = [m for _, m in scored_views(snap, ds.heldout)]
    res = {k: float(np.mean([p[k] for p in per])) for k in METRIC_KEYS}
    res["mesh_iou"] = mesh_iou(V, F, norm, ds.heldout)  # studio.evaluation.mesh_iou, as evaluate scores it
    res["faces"] = int(len(F))
    return res


def run_nerf(root: Path, holdout: int, iterations: int | None, sets: list[str], out: Path) -> dict:
    """Load, fit, mesh and save as the command does; time it; score the held-out views."""
    t0 = time.perf_counter()
    from studio.overrides import apply_overrides
    from studio.data import load_dataset
    from studio.nerf import NerfSession, nerf_preset, save_nerf_run
    from studio.runfolder import RunInfo

    ds = load_dataset(root, holdout=holdout)
    cfg = nerf_preset("default")
    if iterations:
        cfg.optim.iterations = iterations
    apply_overrides(cfg, sets)
    session = NerfSession.from_dataset(ds, cfg, log=lambda m: print(f"    {m}", flush=True))

    def progress(r):
        if r.iteration % 500 == 0:
            print(f"    [{r.iteration}/{cfg.optim.iterations}] {time.perf_counter() - t0:.0f} s, train PSNR {r.losses['psnr']:.2f}, "
                  f"{r.losses['samples']:.1f} samples/ray", flush=True)

    session.run(callback=progress)
    fit = time.perf_counter() - t0
    save_nerf_run(session, out, RunInfo(str(root), holdout=holdout))
    wall = time.perf_counter() - t0
    V, F = session.mesh_world()
    res = score(session.snapshot(), V, F, session.norm, ds)
    res.update(seconds=wall, fit_seconds=fit, iterations=cfg.optim.iterations, threshold=session.mesh_info.get("threshold"))
    return res


def run_cli(root: Path, holdout: int, iterations: int | None, sets: list[str], out: Path) -> dict:
    """The whole ``python -m studio reconstruct ... --method nerf`` command, timed, then scored."""
    from studio.data import load_dataset
    from studio.nerf import load_nerf_run

    cmd = [sys.executable, "-m", "studio", "reconstruct", str(root), "--out", str(out), "--holdout", str(holdout), "--method", "nerf"]
    if iterations:
        cmd += ["--iterations", str(iterations)]
    if sets:
        cmd += ["--set", *sets]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    import trimesh

    snap, config = load_nerf_run(out)
    m = trimesh.load(out / "mesh.ply", force="mesh", process=False)
    ds = load_dataset(root, holdout=holdout)
    res = score(snap, np.asarray(m.vertices, np.float32), np.asarray(m.faces), snap.norm, ds)
    res.update(seconds=wall, iterations=config.get("iteration"), threshold=(config.get("mesh") or {}).get("threshold"))
    return res


def run_mesh(root: Path, holdout: int) -> dict:
    from studio.nds.config import preset
    from studio.data import load_dataset
    from studio.evaluation import fit_and_score, mesh_iou

    t0 = time.perf_counter()
    ds = load_dataset(root, holdout=holdout)
    session, res = fit_and_score(ds, preset("default"), log_every=0)
    V, F = session.mesh_world()
    res["mesh_iou"] = mesh_iou(V, F, session.norm, ds.heldout)
    res["seconds"] = time.perf_counter() - t0
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["satellite", "hubble"])
    ap.add_argument("--iterations", type=int, default=None, help="override the NeRF preset's iteration count")
    ap.add_argument("--holdout", type=int, default=6, help="every k-th view held out (60 views: 10)")
    ap.add_argument("--compare-mesh", action="store_true", help="also fit the mesh method's default preset")
    ap.add_argument("--cli", action="store_true", help="time the CLI command (reconstruct --method nerf) in a child process")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="keep the run folders here")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="NerfConfig fields, e.g. optim.rays=8192")
    args = ap.parse_args()

    from studio.precision import machine_line

    print(f"machine: {machine_line()}")
    print("iou: opacity > 1/2 (NeRF) or rasterized mesh (mesh method); mesh_iou: the marching-cubes / final mesh rasterized;"
          " psnr, ssim: inside the true mask; ssim_full: LEO's whole-frame SSIM")
    head = f"{'scene':>10} {'method':>12} " + " ".join(f"{k:>9}" for k in KEYS)
    print(head, flush=True)
    rows = []
    for name in args.scenes:
        root = scene_dir(name)
        if root is None:
            print(f"{name:>10}: skipped ({DATA / 'hubble' / 'hubble.glb'} not found)")
            continue
        jobs = [("nerf", None)] + ([("mesh", None)] if args.compare_mesh else [])
        for method, _ in jobs:
            reps = []
            for r in range(args.repeats):
                with tempfile.TemporaryDirectory() as tmp:
                    out = (args.out / f"{name}_{method}_{r}") if args.out else Path(tmp) / "run"
                    if method == "mesh":
                        reps.append(run_mesh(root, args.holdout))
                    elif args.cli:
                        reps.append(run_cli(root, args.holdout, args.iterations, args.set, out))
                    else:
                        reps.append(run_nerf(root, args.holdout, args.iterations, args.set, out))
            med = {k: statistics.median([float(x[k]) for x in reps]) for k in KEYS if all(k in x for x in reps)}
            med.update(scene=name, method=method, repeats=len(reps), runs=reps)
            rows.append(med)
            print(f"{name:>10} {method:>12} " + " ".join(f"{med.get(k, float('nan')):>9.4f}" if k != "seconds"
                                                      else f"{med.get(k, float('nan')):>9.0f}" for k in KEYS), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
