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

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common
from common import DATA, ROOT, default_scene_path  # noqa: F401  (default_scene_path: other scripts import it from here)

SCENES = {
    "satellite": (None, 6, 0.0),  # the embedded default scene (studio.data.procedural.default_scene)
    "dtu65": (DATA / "dtu_scan65_400", 8, 0.375),
}
GOALS = {"satellite": ">= 15 it/s", "dtu65": ">= 4 it/s"}


def machine_line() -> str:
    """The machine line of :mod:`common`, from a child process (this process must not load torch)."""
    return common.machine_text(common.machine())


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
    ap = common.parser(__doc__)
    ap.add_argument("--scenes", nargs="+", default=["satellite", "dtu65"], choices=sorted(SCENES))
    ap.add_argument("--preset", default="default")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    # This process must not load torch (see common.in_child).
    import studio

    os.environ["OMP_WAIT_POLICY"] = studio.spin_if_idle()  # the children inherit it, as a user's shell would pass it
    machine = common.machine()
    print(common.machine_text(machine))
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
            rate = common.spread(rates)
            rows.append({"scene": name, "preset": args.preset, "t30_s": common.spread(t30s)["median"],
                         "t230_s": common.spread(t230s)["median"], "rate": rate["median"], "rate_min": rate["min"],
                         "rate_max": rate["max"], "repeats": rate["n"], "shader": m.group(0) if m else "?"})
    common.print_table(rows, ["scene", "preset", "t30_s", "t230_s", "rate", "rate_min", "rate_max", "shader"],
                       ["scene", "preset", "t(30) s", "t(230) s", "it/s (median)", "min", "max", "shader"], digits=2)
    summary = [common.case(f"rate, {r['scene']} (`--preset {r['preset']}`, t(230) - t(30))",
                           f"{r['rate']:.2f} it/s" + (f" ({r['rate_min']:.2f}-{r['rate_max']:.2f}, {r['repeats']} runs)" if r["repeats"] > 1 else ""),
                           GOALS.get(r["scene"], "") if r["preset"] == "default" and not args.set else "")
               for r in rows]
    common.write_result("rate", rows, machine, summary, args=args)


if __name__ == "__main__":
    main()
