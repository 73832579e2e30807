"""``studio batch`` scaling on this machine: the same catalogue with one task at a time using
every core (``--cpus-per-task <cores>``) and with one task per core (``--cpus-per-task 1``);
wall time (Ray's start-up included) and runs per hour.

Each batch runs inside a loopback-only network namespace (``unshare -n``, root), as the tests
do, so that Ray listens on nothing but 127.0.0.1. The catalogue: ``--runs`` entries that all
point at the embedded satellite scene (symlinks), ``--preset fast --iterations N``.

    python benchmarks/batch_scaling.py [--runs 4] [--iterations 200]
"""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common


def run_batch(catalogue: Path, out: Path, cpus: int, iterations: int, env: dict) -> tuple[float, int, str]:
    args = [sys.executable, "-m", "studio", "batch", str(catalogue), "--out", str(out), "--preset", "fast",
            "--iterations", str(iterations), "--holdout", "6", "--samples", "20000", "--cpus-per-task", str(cpus)]
    cmd = ["unshare", "-n", "sh", "-c", "ip link set lo up && exec " + " ".join(f"'{a}'" for a in args)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, r.returncode, r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-300:]


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=200)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    machine = common.machine()
    print(common.machine_text(machine))
    scene = common.default_scene_path()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cat = tmp / "catalogue"
        cat.mkdir()
        for k in range(args.runs):
            (cat / f"satellite{k}").symlink_to(scene, target_is_directory=True)
        token = tmp / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        env = dict(os.environ, RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0")
        env.pop("RAY_ADDRESS", None)
        env.pop("OMP_WAIT_POLICY", None)
        print(f"{args.runs} runs of the satellite scene, preset fast, {args.iterations} iterations, {cores} cores")
        for cpus in (cores, 1):
            wall, rc, last = run_batch(cat, tmp / f"out{cpus}", cpus, args.iterations, env)
            rows.append({"cpus_per_task": cpus, "concurrent": cores // cpus, "wall_s": wall,
                         "runs_per_hour": 3600 * args.runs / wall, "rc": rc, "last_line": last})
            print(f"--cpus-per-task {cpus}: {wall:.1f} s, rc {rc}: {last}", flush=True)
    common.print_table(rows, ["cpus_per_task", "concurrent", "wall_s", "runs_per_hour", "rc"],
                       ["`--cpus-per-task`", "concurrent tasks", "wall time s", "runs per hour", "rc"], digits=1)
    summary = [common.case(f"`studio batch`, {args.runs} satellite runs (`fast`, {args.iterations} it.), `--cpus-per-task {r['cpus_per_task']}`",
                           f"{r['wall_s']:.1f} s, {r['runs_per_hour']:.1f} runs/h" + ("" if r["rc"] == 0 else f" (rc {r['rc']})"))
               for r in rows]
    common.write_result("batch_scaling", rows, machine, summary, args=args)


if __name__ == "__main__":
    main()
