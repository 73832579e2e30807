"""The mesh of a trained radiance field, extracted again with the current code: stage times,
face counts and held-out scores.

    python benchmarks/nerf_mesh.py RUN --out COPY [--set mesh.max_lattice=1024 mesh.max_faces=0 ...] [--no-evaluate]

``RUN`` is a NeRF run folder (``reconstruct --method nerf``); its ``session.pt`` holds the field.
``COPY`` receives the run folder as ``save_nerf_run`` writes it (without ``session.pt``) with the
new ``mesh.ply``, and unless ``--no-evaluate`` ``metrics.json`` from
``studio.evaluation.evaluate_run``, the code of ``python -m studio evaluate`` (``mesh_iou``: the
ray-cast silhouettes of that mesh). The overrides apply to the run's own config. Prints what it
ran on and the profiler's table of ``studio.nerf.mesh.extract_mesh``'s stages.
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
from pathlib import Path  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-evaluate", action="store_true")
    args = ap.parse_args()

    from studio.overrides import apply_overrides
    from studio.data import load_dataset
    from studio.evaluation import evaluate_run
    from studio.nerf import NerfSession
    from studio.nerf.config import nerf_config_from_dict
    from studio.nerf.run import save_nerf_run
    from studio.precision import cpu_description
    from studio.runfolder import RunInfo, load_session_state

    print(f"machine: {cpu_description()}")
    d = json.loads((args.run / "config.json").read_text())
    if d.get("method") != "nerf":
        raise SystemExit(f"{args.run / 'config.json'}: not a NeRF run (method {d.get('method')!r})")
    cfg = nerf_config_from_dict(d["recon"])
    apply_overrides(cfg, list(args.set))
    info = RunInfo.from_dict(d["run"])
    ds = load_dataset(info.data, downscale=info.downscale, holdout=info.holdout, pixel_offset=info.pixel_offset)
    session = NerfSession.from_dataset(ds, cfg, profile=True)
    session.load_state_dict(load_session_state(args.run, "cpu"))
    save_nerf_run(session, args.out, info, state=False)  # extracts the mesh (timed by the session's profiler)
    m = session.mesh_info
    print(f"{len(session.faces)} faces (marching cubes {m['faces_marching_cubes']}), level {m['threshold']:.4g}, "
          f"training-mask IoU {m['train_iou']:.5f}, {m['components_dropped']} of {m['components']} components dropped")
    print(session.profiler.table())
    if not args.no_evaluate:
        r = evaluate_run(args.out)
        print("held out: " + ", ".join(f"{k} {r[k]:.4f}" for k in ("iou", "mesh_iou", "psnr", "ssim") if k in r))


if __name__ == "__main__":
    main()
