"""Late-training NeRF iterations, timed stage by stage, against another checkout's code.

    python benchmarks/nerf_steps.py RUN [--baseline CHECKOUT] [--steps 64] [--repeats 3]

``RUN`` is a finished NeRF run folder (``reconstruct DATA --out RUN --method nerf``): its
trained field and occupancy grid are loaded into a fresh ``NerfSession`` on the run's dataset
(its split), put at iteration ``optim.iterations - steps - 24`` (the late phase: few samples per
ray, the occupancy updates due every 16 iterations), stepped 8 times to warm up and then
``--steps`` times under the session's profiler. With ``--baseline`` (a checkout of another commit, e.g. ``git worktree add
/tmp/base HEAD~3``) the same is done with that code in its own process, the two alternating
``--repeats`` times so that a drifting machine moves both alike. Prints the medians of each stage's
mean per iteration, their ratio, and what it ran on. A fresh Adam state in both: the step's
cost, not the run's trajectory.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, sys
sys.path.insert(0, {root!r})
import studio
studio.spin_if_idle()
from studio.data import load_dataset
from studio.nerf import NerfSession
from studio.nerf.config import nerf_config_from_dict
from studio.nerf.run import load_nerf_run
from studio.precision import cpu_description
run, steps = {run!r}, {steps!r}
info = json.loads(open(run + "/config.json").read())
snap, _ = load_nerf_run(run)
cfg = nerf_config_from_dict(info["recon"])
ds = load_dataset(info["run"]["data"], downscale=info["run"].get("downscale", 1), holdout=info["run"].get("holdout") or 0,
                  pixel_offset=info["run"].get("pixel_offset", 0.0))
s = NerfSession.from_dataset(ds, cfg, log=lambda m: None, profile=True)
s.field.load_state_dict(snap.field.state_dict())
s.grid = snap.grid
s.iteration = cfg.optim.iterations - steps - 24
for _ in range(8):  # warm up (the rays-per-batch estimate, the allocator)
    s.step()
s.profiler.reset()
for _ in range(steps):
    s.step()
print(json.dumps({{"machine": cpu_description(), "stages": {{r["stage"]: r["total_s"] / steps * 1e3 for r in s.profiler.rows()}}}}))
'''


def child(root: Path, run: str, steps: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD.format(root=str(root), run=run, steps=steps)],
                         capture_output=True, text=True, env=os.environ.copy())
    if out.returncode != 0:
        raise SystemExit(f"{root}: the child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a finished NeRF run folder")
    ap.add_argument("--baseline", default=None, help="another checkout of the project, timed alternately")
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    roots = {"this": ROOT} | ({"baseline": Path(args.baseline).resolve()} if args.baseline else {})
    results: dict[str, list[dict]] = {k: [] for k in roots}
    for _ in range(args.repeats):
        for name, root in roots.items():
            results[name].append(child(root, str(Path(args.run).resolve()), args.steps))
    print(results["this"][0]["machine"])
    stages = list(results["this"][0]["stages"])
    med = {k: {st: statistics.median(r["stages"].get(st, 0.0) for r in v) for st in stages} for k, v in results.items()}
    head = f"| {'stage (ms per iteration)':40s} | {'this':>8s} |" + (f" {'baseline':>8s} | ratio |" if args.baseline else "")
    print(f"{args.steps} late iterations of {args.run}, medians of {args.repeats}")
    print(head)
    print("|" + "-" * 42 + "|" + "-" * 10 + "|" + ("-" * 10 + "|-------|" if args.baseline else ""))
    for st in stages:
        name = "  " * st.count("/") + st.rsplit("/", 1)[-1]
        row = f"| {name:40s} | {med['this'][st]:8.1f} |"
        if args.baseline:
            b = med["baseline"][st]
            row += f" {b:8.1f} | {b / med['this'][st] if med['this'][st] else float('nan'):5.2f} |"
        print(row)


if __name__ == "__main__":
    main()
