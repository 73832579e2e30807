"""``studio batch`` scaling on this machine: the same catalogue with one task at a time using
every core (``--cpus-per-task <cores>``) and with one task per core (``--cpus-per-task 1``);
wall time (Ray's start-up included) and runs per hour.

Each batch runs inside a loopback-only network namespace (``unshare -n``, root), as the tests
do, so that Ray listens on nothing but 127.0.0.1. The catalogue: ``--runs`` entries that all
point at the embedded satellite scene (symlinks), ``--preset fast --iterations N``.

    python benchmarks/batch_scaling.py [--runs 4] [--iterations 200]
"""

from __future__ import annotations

import argparse
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rate import default_scene_path, machine_line  # noqa: E402


def run_batch(catalogue: Path, out: Path, cpus: int, iterations: int, env: dict) -> tuple[float, int, str]:
    args = [sys.executable, "-m", "studio", "batch", str(catalogue), "--out", str(out), "--preset", "fast",
            "--iterations", str(iterations), "--holdout", "6", "--samples", "20000", "--cpus-per-task", str(cpus)]
    cmd = ["unshare", "-n", "sh", "-c", "ip link set lo up && exec " + " ".join(f"'{a}'" for a in args)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, r.returncode, r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-300:]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=200)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    print(f"machine: {machine_line()}")
    scene = default_scene_path()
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
        print(f"{'cpus/task':>9} {'concurrent':>10} {'wall s':>8} {'runs/hour':>9}  rc  last line")
        for cpus in (cores, 1):
            wall, rc, last = run_batch(cat, tmp / f"out{cpus}", cpus, args.iterations, env)
            print(f"{cpus:>9} {cores // cpus:>10} {wall:>8.1f} {3600 * args.runs / wall:>9.1f}  {rc:>2}  {last}")


if __name__ == "__main__":
    main()
