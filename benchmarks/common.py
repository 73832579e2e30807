"""What every maintained benchmark shares: the import path, the machine it ran on, repeated
timings, the JSON result file and the markdown table.

    import common                                  # first: puts the repository root on sys.path
    ap = common.parser(__doc__)                    # --json PATH / --no-json on every script
    machine = common.machine()                     # lscpu, ATen capability, AMX, torch version
    print(common.machine_text(machine))
    ...
    common.write_result("rate", rows, machine, summary=[common.case("rate, satellite", "20.74 it/s", ">= 15")])
    print(common.markdown(rows, ["scene", "t30", "t230", "rate"]))

``machine()`` runs in a child process while torch is not loaded here, so that a script that
times whole CLI processes (rate.py, dtu_cli.py, studio_rate.py, batch_scaling.py) does not
start OpenMP threads in the parent. Results land in ``benchmarks/results/NAME.json``
(``{"benchmark", "date", "command", "machine", "rows", "summary"}``); ``benchmarks/report.py``
turns their ``summary`` cases into the README's results table.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
DATA = ROOT.parent / "shared" / "data"
RESULTS = BENCH / "results"

# Once, for every benchmark: the repository root first on sys.path, so that ``import studio`` finds
# the package (before any module of this folder, which is sys.path[0] for ``python benchmarks/X.py``).
if sys.path[:1] != [str(ROOT)]:
    sys.path.insert(0, str(ROOT))


# ----------------------------------------------------------------------------- the machine
def _lscpu() -> dict[str, str]:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    fields = {}
    for line in out.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    return fields


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _machine_here() -> dict[str, Any]:
    """The description, computed in this process (loads torch)."""
    import torch

    from studio.precision import machine_line

    lscpu = _lscpu()
    flags = _cpu_flags()
    limits = {v: os.environ[v] for v in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS") if os.environ.get(v)}
    return {
        "model": lscpu.get("Model name", "unknown CPU"),
        "cpu_family": lscpu.get("CPU family", "?"),
        "cores": os.cpu_count() or 1,
        "capability": torch.backends.cpu.get_cpu_capability(),
        "amx": "amx_tile" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "torch": torch.__version__,
        "limits": limits,
        "line": machine_line(),  # threads, wait policy and what precision "auto" resolves to
    }


def machine() -> dict[str, Any]:
    """What this benchmark runs on. In a fresh child process unless torch is already loaded
    here (see the module docstring); the child inherits this environment (wait policy, ISA limits)."""
    if "torch" in sys.modules:
        return _machine_here()
    return json.loads(in_child(f"sys.path.insert(0, {str(BENCH)!r}); import json, common; print(json.dumps(common._machine_here()))"))


def cpu_kind(m: dict[str, Any]) -> str:
    """A short label for the results table: the model and what it computes with, e.g.
    "AMD EPYC, AVX2" or "Intel Xeon, AMX" (with "AVX2 limits" when ISA limits were set)."""
    isa = "AMX" if m.get("amx") else str(m.get("capability", "?")).upper()
    label = f"{m.get('model', '?')}, {isa}"
    if m.get("limits"):
        label += f", {str(m.get('capability', '?')).upper()} limits"
    return f"{label}, {m.get('cores', '?')} cores"


def machine_text(m: dict[str, Any]) -> str:
    """The line every benchmark prints first."""
    return (f"machine: {m.get('model')} (CPU family {m.get('cpu_family')}), AMX {'yes' if m.get('amx') else 'no'}, "
            f"capability {m.get('capability')}, torch {m.get('torch')}; {m.get('line', '')}")


def in_child(code: str) -> str:
    """The last line a fresh ``python -c code`` prints: asks torch-loading questions without
    loading torch here, where spinning OpenMP threads of an idle parent would slow the timed
    children (measured: the satellite's t(230) 43 s -> 89 s)."""
    p = subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(ROOT)!r}); " + code], cwd=ROOT,
                       capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"python -c {code!r} failed:\n{p.stderr[-2000:]}")
    return p.stdout.strip().splitlines()[-1]


def default_scene_path() -> Path:
    """The embedded satellite scene (rendered and cached on first use), found from a child process."""
    return Path(in_child("from studio.data.default_scene import default_scene; print(default_scene())"))


# ----------------------------------------------------------------------------- timings
def repeat(fn: Callable[[], Any], repeats: int = 7, warmup: int = 1, sync: Callable[[], Any] | None = None) -> list[float]:
    """Seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones (``sync`` before each
    clock read, e.g. ``torch.cuda.synchronize``)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if sync:
            sync()
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
    return times


def spread(values: Iterable[float]) -> dict[str, float]:
    """Median, min, max and count of repeated measurements."""
    v = [float(x) for x in values]
    if not v:
        return {"median": float("nan"), "min": float("nan"), "max": float("nan"), "n": 0}
    return {"median": statistics.median(v), "min": min(v), "max": max(v), "n": len(v)}


# ----------------------------------------------------------------------------- results
def case(name: str, result: str, goal: str = "", **extra: Any) -> dict[str, Any]:
    """One row of the README's results table (``report.py``): what was measured, its figure, the goal."""
    return {"case": name, "result": result, "goal": goal, **extra}


def parser(doc: str | None) -> argparse.ArgumentParser:
    """The shared CLI shape: the docstring as help, ``--json PATH`` (default
    ``benchmarks/results/<script>.json``) and ``--no-json``."""
    lines = (doc or "").strip().splitlines()
    ap = argparse.ArgumentParser(description=lines[0] if lines else None, epilog="\n".join(lines[1:]) or None,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="result file (default: benchmarks/results/<script>.json)")
    ap.add_argument("--no-json", action="store_true", help="print only, write no result file")
    return ap


def write_result(name: str, rows: Sequence[dict[str, Any]], machine_info: dict[str, Any], summary: Sequence[dict] = (),
                 path: Path | None = None, args: argparse.Namespace | None = None, **extra: Any) -> Path | None:
    """``benchmarks/results/NAME.json`` (or ``path``, or ``args.json``): machine, date, the
    command line, every row and the summary cases. Written atomically; None with ``--no-json``."""
    if args is not None:
        if getattr(args, "no_json", False):
            return None
        path = path or getattr(args, "json", None)
    path = Path(path) if path else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    argv = list(sys.argv[1:])
    for flag in ("--json", "--no-json"):  # where the result went is not part of what was measured
        while flag in argv:
            k = argv.index(flag)
            del argv[k : k + (2 if flag == "--json" else 1)]
    doc = {"benchmark": name, "date": _dt.date.today().isoformat(),
           "command": " ".join(["python", os.path.relpath(sys.argv[0], ROOT) if sys.argv[0] else name, *argv]),
           "machine": machine_info, "rows": list(rows), "summary": list(summary), **extra}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    os.replace(tmp, path)
    print(f"wrote {os.path.relpath(path)}")
    return path


def _cell(v: Any, digits: int) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return "" if v is None else str(v)


def markdown(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None, headers: Sequence[str] | None = None,
             digits: int = 3) -> str:
    """A markdown table of ``rows`` (dicts), the given ``columns`` in order (default: the first row's keys)."""
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())
    head = list(headers or columns)
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        out.append("| " + " | ".join(_cell(r.get(c), digits) for c in columns) + " |")
    return "\n".join(out)


def print_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None, headers: Sequence[str] | None = None,
                digits: int = 3) -> None:
    print()
    print(markdown(rows, columns, headers, digits), flush=True)
