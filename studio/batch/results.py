"""The batch's tables: ``results.csv`` (one row per run) and ``results.md`` (the same as a
table, then a per-metric summary), rewritten atomically whenever a run finishes, so a killed
batch leaves a true table of what finished; and the finished runs read back for a rerun."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from studio.runfolder import atomic_write_bytes

RESULT_COLUMNS = ("name", "data", "status", "error", "seconds", "iterations", "faces")
"""The fixed leading columns; the scalar keys of ``metrics.json`` follow."""


def metric_keys(rows: list[dict]) -> list[str]:
    """The scalar metric keys of the ok rows, in first-seen order (not the fixed columns)."""
    keys: list[str] = []
    for r in rows:
        for k, v in (r.get("metrics") or {}).items():
            if k not in RESULT_COLUMNS and k not in keys and isinstance(v, (int, float)) and not isinstance(v, bool):
                keys.append(k)
    return keys


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def write_results(out: Path, rows: list[dict]) -> None:
    """Write ``out/results.csv`` and ``out/results.md`` with the finished rows. A row: {"name",
    "data", "status" ("ok", "failed"; others -- "pending", "running" -- are not written yet),
    "error", "seconds", "iterations", "faces", "metrics": {...}}."""
    waiting = sum(1 for r in rows if r.get("status") not in ("ok", "failed"))
    rows = [r for r in rows if r.get("status") in ("ok", "failed")]
    keys = metric_keys(rows)
    header = list(RESULT_COLUMNS) + keys
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    table = []
    for r in rows:
        m = r.get("metrics") or {}
        line = [_fmt(r.get(c)) for c in RESULT_COLUMNS] + [_fmt(m.get(k)) for k in keys]
        w.writerow(line)
        table.append(line)
    atomic_write_bytes(Path(out) / "results.csv", buf.getvalue().encode())
    ok = [r for r in rows if r.get("status") == "ok"]
    md = [f"# Batch results: {len(ok)} ok, {len(rows) - len(ok)} failed, {len(rows) + waiting} runs"
          + (f" ({waiting} not finished)" if waiting else ""), "",
          "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(c.replace("|", "/").replace("\n", " ") for c in line) + " |" for line in table]
    summary = [k for k in ("seconds", "iterations", "faces") if ok] + keys
    if ok and summary:
        md += ["", "## Summary over the ok runs", "", "| metric | mean | min | max |", "|---|---|---|---|"]
        for k in summary:
            vals = [float((r if k in RESULT_COLUMNS else r.get("metrics") or {}).get(k)) for r in ok
                    if (r if k in RESULT_COLUMNS else r.get("metrics") or {}).get(k) is not None]
            vals = [v for v in vals if math.isfinite(v)]
            if vals:
                md.append(f"| {k} | {sum(vals) / len(vals):.6g} | {min(vals):.6g} | {max(vals):.6g} |")
    atomic_write_bytes(Path(out) / "results.md", ("\n".join(md) + "\n").encode())


def read_finished(run_dir: Path) -> dict | None:
    """The ok row of a run folder that holds ``metrics.json`` (a rerun keeps it), or None."""
    run_dir = Path(run_dir)
    mp = run_dir / "metrics.json"
    if not mp.is_file():
        return None
    try:
        metrics = json.loads(mp.read_text())
        task = json.loads((run_dir / "task.json").read_text()) if (run_dir / "task.json").is_file() else {}
        cfg = json.loads((run_dir / "config.json").read_text()) if (run_dir / "config.json").is_file() else {}
    except (json.JSONDecodeError, OSError):
        return None  # half-written or corrupt: run it again
    scalars = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return {"status": "ok", "error": "", "seconds": task.get("seconds"), "iterations": cfg.get("iteration"),
            "faces": metrics.get("faces"), "metrics": scalars}
