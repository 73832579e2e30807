"""Camera recovery from silhouettes (issue 6): pose errors and the reconstruction they allow.

    python benchmarks/poses.py [--scenes satellite hubble hubble-tf cylinder] [--models auto motion candidates box hand] [--views 60]
                               [--resolution 256] [--seed 0] [--preset default]
                               [--max-resolution N] [--rounds N] [--steps N] [--starts N]
                               [--recon-preset fast] [--recon-iterations N] [--no-recon]
                               [--threads 1] [--out DIR] [--json FILE]

For each scene (the procedural satellite; Hubble from ../shared/data, skipped when absent;
``hubble-tf``: Hubble in a torque-free tumble, ``--trajectory torque-free``; ``cylinder``: a
satellite of our own, a cylindrical bus with a one-sided solar array and a dish, built from
trimesh primitives) a tumbling sequence is rendered by ``studio synth`` (truth in
``poses.json``). The cameras are then recovered from the silhouettes alone (``python -m studio
poses``) with

- ``auto``: the default: both the model-free motion search (silhouette coherence) and the
  per-view candidates of the model measured from the silhouettes (a bus box plus a slab for the
  wings when the silhouettes show wings), the one with the better held-out coherence kept,
- ``motion``: the motion search alone (``MotionSearchConfig(paths="motion")``),
- ``candidates``: the per-view candidate path alone (the pipeline before the motion search),
- ``box``: a box fitted to the silhouettes' second moments (``init_shape=box``), or
- ``hand``: a hand-built, box-like model, as the LEO study made in Blender "based on the
  structure observed in the images": a bus box plus one thin slab for the solar wings (sizes
  eyeballed from the renders, 5-25 % off), in a frame of its own (randomly rotated).

Reported: mean geodesic rotation error and mean absolute Euler error per axis (degrees), camera
centre error (% of the mean camera distance), after a similarity alignment (the gauge), and
time. With reconstruction on (default), NDS is run (same preset and iterations) on the true
and on the recovered cameras, and the Chamfer distances to the true mesh are compared (the
recovered reconstruction is mapped into the truth's frame by the alignment).

Goals: rotation <= 2 deg mean geodesic, translation <= 2 % (LEO: < 10 deg, < 5 %), Chamfer
from recovered cameras within 20 % of the one from true cameras.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see studio/__init__.py
import sys  # noqa: E402

# the package, not benchmarks/studio.py, must answer `import studio`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def cylinder_satellite(path: Path) -> Path:
    """A satellite shape of our own: a cylindrical bus (r 0.6, 2.0 long), one solar array on one
    side only (a 3.2 x 1.0 plate on a boom), a dish on the other end (trimesh primitives)."""
    T = trimesh.transformations
    parts = [
        trimesh.creation.cylinder(radius=0.6, height=2.0, sections=32),
        trimesh.creation.box((0.1, 0.1, 0.8), transform=T.translation_matrix([0.0, 0.0, 0.0]) @ T.rotation_matrix(np.pi / 2, [0, 1, 0])),
        trimesh.creation.box((0.6, 0.08, 0.08), transform=T.translation_matrix([0.85, 0.0, 0.3])),
        trimesh.creation.box((3.2, 0.04, 1.0), transform=T.translation_matrix([2.75, 0.0, 0.3])),
        trimesh.creation.cone(radius=0.5, height=0.35, sections=32, transform=T.translation_matrix([0.0, 0.0, 1.0])),
    ]
    trimesh.util.concatenate(parts).export(path)
    return path


def scene_dir(name: str, views: int, resolution: int, seed: int) -> Path | None:
    from studio.data.default_scene import default_cache_dir
    from studio.data.synth import SynthConfig, synthesize

    out = default_cache_dir().parent / f"poses-{name}-{views}-{resolution}-s{seed}"
    if (out / "poses.json").exists():
        return out
    if name == "satellite":
        cfg = SynthConfig(procedural="satellite", out=out, views=views, resolution=resolution, seed=seed)
    elif name == "hubble":
        glb = DATA / "hubble" / "hubble.glb"
        if not glb.exists():
            return None
        cfg = SynthConfig(mesh=glb, out=out, views=views, resolution=resolution, seed=seed)
    elif name == "hubble-tf":
        glb = DATA / "hubble" / "hubble.glb"
        if not glb.exists():
            return None
        cfg = SynthConfig(mesh=glb, out=out, views=views, resolution=resolution, seed=seed, trajectory="torque-free")
    elif name == "cylinder":
        out.mkdir(parents=True, exist_ok=True)
        cfg = SynthConfig(mesh=cylinder_satellite(out / "cylinder_satellite.ply"), out=out, views=views,
                          resolution=resolution, seed=seed)
    else:
        raise SystemExit(f"unknown scene {name!r}: satellite, hubble, hubble-tf or cylinder")
    synthesize(cfg)
    return out


def hand_model(name: str, path: Path) -> Path:
    """The LEO-style hand-built model: boxes only, rough sizes, an arbitrary frame of its own.

    Satellite (truth: 1.2 x 1.2 x 1.6 m bus, two 2.2 x 1.1 m wings spanning 6.4 m, a dish):
    a 1.4 m cube and a 6.0 x 1.0 m slab. Hubble (truth in the model's units: a tube of radius
    1 and length 5.4, two 1.5 x 5.6 wings beside it, antenna masts): a 2.2 x 2.2 x 5.0 box and
    a 5.6 x 5.2 slab through it.
    """
    if name == "satellite":
        parts = [trimesh.creation.box((1.4, 1.4, 1.4)), trimesh.creation.box((0.08, 6.0, 1.0))]
    else:
        parts = [trimesh.creation.box((2.2, 2.2, 5.0)), trimesh.creation.box((5.6, 5.2, 0.1))]
    m = trimesh.util.concatenate(parts)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(7).random(3))
    m.apply_transform(rot)
    m.export(path)
    return path


def recover_paths(root: Path, paths: str, args, out: Path) -> dict:
    """One recovery path alone (``motion`` or ``candidates``): the pipeline called directly."""
    from studio.poses import PosesConfig, evaluate_poses, recover_poses, write_dataset
    from studio.poses.coherence import MotionSearchConfig
    from studio.poses.views import load_views

    cli_cfg = PosesConfig(root, out=out, fov=25.0, preset=args.preset, starts=args.starts, steps=args.steps,
                          rounds=args.rounds, max_resolution=args.max_resolution)
    t0 = time.perf_counter()
    seq = load_views(root)
    K, _ = cli_cfg.intrinsics(seq)
    res = recover_poses(seq.masks, torch.tensor(K, dtype=torch.float32), cli_cfg.fit_config(), log=print,
                        motion=MotionSearchConfig(paths=paths))
    seconds = time.perf_counter() - t0
    write_dataset(out, seq, res)
    return {"views": len(seq), "image_size": [seq.width, seq.height], "errors": evaluate_poses(res, seq.truth),
            "dice_loss": {"mean": float(res.dice.mean())}, "evidence": res.evidence, "wall_seconds": seconds,
            "stages": res.stages}


def recover(root: Path, name: str, model: str, args, out: Path) -> dict:
    from studio.poses import PosesConfig

    if model in ("motion", "candidates"):
        return recover_paths(root, model, args, out)
    out.parent.mkdir(parents=True, exist_ok=True)
    init = hand_model(name, out.parent / f"{out.name}_hand.ply") if model == "hand" else None
    cfg = PosesConfig(root, out=out, init_mesh=init, init_shape="box" if model == "box" else None, fov=25.0,
                      preset=args.preset, starts=args.starts,
                      steps=args.steps, rounds=args.rounds, max_resolution=args.max_resolution, threads=args.threads)
    t0 = time.perf_counter()
    cfg.run()
    rep = json.loads((out / "pose_report.json").read_text())
    ev = next((st for st in rep.get("stages", []) if st.get("stage") == "evidence"), None)
    if ev is not None:  # which recovery the held-out coherence kept (the report's stages say)
        rep["evidence"] = {"chosen": "motion" if ev["motion"] >= ev["candidates"] else "candidates",
                           "motion": ev["motion"], "candidates": ev["candidates"]}
    rep["wall_seconds"] = time.perf_counter() - t0
    return rep


def reconstruct(data: Path, gt_path: Path, args, sim: dict | None) -> tuple[float, float]:
    """Chamfer (relative to the gt diagonal) of an NDS run on ``data``, in the truth's frame."""
    from studio.data import load_dataset
    from studio.metrics import surface_metrics
    from studio.nds.config import preset, scale_iterations
    from studio.overrides import with_settings
    from studio.nds.session import ReconstructionSession
    from studio.trainer import Trainer

    ds = load_dataset(data)
    cfg = preset(args.recon_preset)
    if args.recon_iterations:
        cfg = scale_iterations(cfg, args.recon_iterations)
    cfg = with_settings(cfg, {"polish.steps": 0})  # only the surface is compared
    t0 = time.perf_counter()
    session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    Trainer(session).run()
    V, F = session.mesh_world()
    V = V.astype(np.float64)
    if sim is not None:
        V = sim["scale"] * V @ np.asarray(sim["rotation"]).T + np.asarray(sim["translation"])
    gt = trimesh.load(gt_path, force="mesh", process=False)
    m = surface_metrics(V, F, np.asarray(gt.vertices), np.asarray(gt.faces), 50_000)
    return m["chamfer_rel"], time.perf_counter() - t0


def lscpu_model() -> str:
    """``lscpu``'s model name and family (the machine's timings depend on them)."""
    import subprocess

    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return "lscpu unavailable"
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    return ", ".join(f"{k} {fields[k].strip()}" for k in ("Model name", "CPU family", "Model") if k in fields)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["satellite", "hubble", "hubble-tf", "cylinder"],
                    choices=["satellite", "hubble", "hubble-tf", "cylinder"])
    ap.add_argument("--models", nargs="+", default=["auto", "hand"], choices=["auto", "motion", "candidates", "box", "hand"])
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0, help="trajectory seed of the synthetic sequence")
    ap.add_argument("--preset", default="default", choices=["default", "fast"])
    ap.add_argument("--max-resolution", type=int, default=None, help="largest image height of the pose refinement")
    ap.add_argument("--rounds", type=int, default=None, help="model refit / camera refit alternations")
    ap.add_argument("--steps", type=int, default=None, help="Adam steps per refinement stage")
    ap.add_argument("--starts", type=int, default=None, help="rotations per view in the coarse search")
    ap.add_argument("--recon-preset", default="fast", help="NDS preset of the reconstruction comparison")
    ap.add_argument("--recon-iterations", type=int, default=None)
    ap.add_argument("--no-recon", action="store_true", help="skip the reconstruction comparison")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 is fastest on a busy 2-core machine)")
    ap.add_argument("--out", type=Path, default=Path("runs/poses-benchmark"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from studio.precision import cpu_description

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {cpu_description()}", flush=True)
    print(f"CPU: {lscpu_model()}; torch CPU capability {torch.backends.cpu.get_cpu_capability()}, "
          f"{torch.get_num_threads()} threads", flush=True)

    rows = []
    for name in args.scenes:
        root = scene_dir(name, args.views, args.resolution, args.seed)
        if root is None:
            print(f"{name}: skipped ({DATA / 'hubble' / 'hubble.glb'} not found)")
            continue
        chamfer_true = None
        if not args.no_recon:
            chamfer_true, t_rec = reconstruct(root, root / "gt_mesh.ply", args, None)
            print(f"{name}: NDS ({args.recon_preset}) on the true cameras: Chamfer {100 * chamfer_true:.3f} % in {t_rec:.0f} s", flush=True)
        for model in args.models:
            out = args.out / f"{name}-{model}"
            rep = recover(root, name, model, args, out)
            e = rep["errors"]
            row = dict(scene=name, model=model, views=rep["views"], resolution=rep["image_size"][1],
                       rot_geodesic=e["rotation_error_deg"]["mean_geodesic"], rot_euler=e["rotation_error_deg"]["mean_abs_euler_xyz"],
                       trans_pct=e["translation_error_pct"]["mean"], dice=rep["dice_loss"]["mean"], seconds=rep["wall_seconds"],
                       chamfer_true=chamfer_true, chamfer_recovered=None, evidence=rep.get("evidence", {}))
            if not args.no_recon:
                row["chamfer_recovered"], _ = reconstruct(out, root / "gt_mesh.ply", args, e["alignment"])
            rows.append(row)
            print(f"{name} / {model}: rotation {row['rot_geodesic']:.2f} deg, translation {row['trans_pct']:.2f} %, "
                  f"{row['seconds']:.0f} s", flush=True)

    print()
    print(f"{'scene':>10} {'model':>5} {'views':>5} {'res':>4} {'rot geo':>8} {'euler x/y/z (deg)':>18} {'trans %':>8} "
          f"{'Dice':>6} {'held-out':>8} {'kept':>10} {'time s':>7} {'Chamfer% true':>13} {'recovered':>9} {'ratio':>6}  goal (2deg/2%/1.2)  LEO (10deg/5%)")
    for r in rows:
        ex = "/".join(f"{x:.2f}" for x in r["rot_euler"])
        ct, cr = r["chamfer_true"], r["chamfer_recovered"]
        ratio = cr / ct if ct and cr else None
        goal = r["rot_geodesic"] <= 2 and r["trans_pct"] <= 2 and (ratio is None or ratio <= 1.2)
        leo = max(r["rot_euler"]) < 10 and r["trans_pct"] < 5
        print(f"{r['scene']:>10} {r['model']:>5} {r['views']:>5} {r['resolution']:>4} {r['rot_geodesic']:>8.2f} {ex:>18} "
              f"{r['trans_pct']:>8.2f} {r['dice']:>6.3f} {r['evidence'].get('final', float('nan')):>8.3f} "
              f"{r['evidence'].get('chosen', ''):>10} {r['seconds']:>7.0f} "
              f"{'' if ct is None else f'{100 * ct:.3f}':>13} {'' if cr is None else f'{100 * cr:.3f}':>9} "
              f"{'' if ratio is None else f'{ratio:.2f}':>6}  {'yes' if goal else 'no':>18}  {'yes' if leo else 'no':>14}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
