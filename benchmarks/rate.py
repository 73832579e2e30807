"""The default preset's training rate as a user meets it: whole CLI commands, wall time.

    python benchmarks/rate.py [--scenes satellite dtu65] [--preset default] [--repeats 1] [--set KEY=VALUE ...]

rate = 200 / (t(reconstruct --iterations 230) - t(reconstruct --iterations 30)), each t the wall
time of a whole ``python -m studio reconstruct DATA --out DIR --holdout K --iterations N``
process (start-up, visual hull, remeshes, snapshots and the shader polish included; the
polish and the remesh schedule scale with the iteration count, so they count). Goals (issue
19, 2 cores): >= 15 it/s on the procedural satellite (256x256), >= 4 it/s on dtu_scan65_400.
Prints what it ran on (CPU, capability, AMX / AVX512-BF16, wait policy, the precision chosen),
and with ``--repeats`` > 1 the median of the repeats.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SCENES = {
    "satellite": (None, 6, 0.0),  # the embedded default scene (studio.data.procedural.default_scene)
    "dtu65": (DATA / "dtu_scan65_400", 8, 0.375),
}


def in_child(code: str) -> str:
    """The last line a fresh ``python -c code`` prints: asks torch-loading questions (the machine,
    the embedded scene's path) without loading torch here, where spinning OpenMP threads of an
    idle parent would slow the timed children (measured: the satellite's t(230) 43 s -> 89 s)."""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"python -c {code!r} failed:\n{p.stderr[-2000:]}")
    return p.stdout.strip().splitlines()[-1]


def machine_line() -> str:
    return in_child("from studio.precision import machine_line; print(machine_line())")


def default_scene_path() -> Path:
    """The embedded satellite scene (rendered and cached on first use)."""
    return Path(in_child("from studio.data.default_scene import default_scene; print(default_scene())"))


def timed_run(data: Path, out: Path, iterations: int, holdout: int, pixel_offset: float, preset: str, sets: list[str]) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "studio", "reconstruct", str(data), "--out", str(out), "--holdout", str(holdout),
           "--pixel-offset", str(pixel_offset), "--iterations", str(iterations), "--preset", preset]
    if sets:
        cmd += ["--set", *sets]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return wall, p.stdout


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", nargs="+", default=["satellite", "dtu65"])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    # This process must not load torch (see in_child).
    sys.path.insert(0, str(ROOT))
    import studio

    os.environ["OMP_WAIT_POLICY"] = studio.spin_if_idle()  # the children inherit it, as a user's shell would pass it
    print(f"machine: {machine_line()}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            data, holdout, offset = SCENES[name]
            if data is None:
                data = default_scene_path()
            elif not data.exists():
                print(f"{name}: skipped ({data} not found)")
                continue
            rates, t30s, t230s, first = [], [], [], ""
            for r in range(args.repeats):
                t30, _ = timed_run(data, Path(tmp) / f"{name}30_{r}", 30, holdout, offset, args.preset, args.set)
                t230, out = timed_run(data, Path(tmp) / f"{name}230_{r}", 230, holdout, offset, args.preset, args.set)
                first = first or out.splitlines()[0]
                t30s.append(t30)
                t230s.append(t230)
                rates.append(200 / (t230 - t30))
                print(f"{name} repeat {r}: t(30) {t30:.1f} s, t(230) {t230:.1f} s, rate {rates[-1]:.2f} it/s", flush=True)
            m = re.search(r"precision \w+", first)
            rows.append((name, statistics.median(t30s), statistics.median(t230s), statistics.median(rates), m.group(0) if m else "?"))
    print(f"\n{'scene':>10} {'preset':>10} {'t(30) s':>8} {'t(230) s':>9} {'it/s':>6}  shader")
    for name, t30, t230, rate, prec in rows:
        print(f"{name:>10} {args.preset:>10} {t30:>8.1f} {t230:>9.1f} {rate:>6.2f}  {prec}")


if __name__ == "__main__":
    main()
