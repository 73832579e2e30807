"""The README's results table, from the maintained benchmarks' JSON files.

    python benchmarks/report.py [--results benchmarks/results] [--write README.md]

Reads ``benchmarks/results/*.json`` (written by dtu.py, dtu_cli.py, leo.py, rate.py,
studio_rate.py, pipeline.py, render.py, soak.py, batch_scaling.py) and prints one markdown row
per case of each file's ``summary``: what was measured, the figure, the goal, the command, the
CPU kind and the date. ``--write FILE`` replaces the text between ``<!-- results:begin -->``
and ``<!-- results:end -->`` in FILE with the table (the markers stay).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import common

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def load(folder: Path) -> list[dict]:
    docs = []
    for p in sorted(folder.glob("*.json")):
        try:
            doc = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            print(f"skipped {p}: {e}", file=sys.stderr)
            continue
        if isinstance(doc, dict) and "rows" in doc:
            docs.append(doc)
    return docs


def table(docs: list[dict]) -> str:
    rows = []
    for doc in docs:
        cpu, date, cmd = common.cpu_kind(doc.get("machine", {})), doc.get("date", "?"), doc.get("command", "")
        for c in doc.get("summary") or []:
            rows.append({"case": c.get("case", "?"), "result": c.get("result", ""), "goal": c.get("goal", ""),
                         "command": f"`{c.get('command', cmd)}`", "cpu": cpu, "date": date})
    if not rows:
        return "(no results yet: run the benchmarks, then `python benchmarks/report.py --write README.md`)"
    return common.markdown(rows, ["case", "result", "goal", "command", "cpu", "date"],
                           ["measure", "result", "goal", "command", "CPU", "date"])


def replace_between(text: str, body: str) -> str:
    i, j = text.find(BEGIN), text.find(END)
    if i < 0 or j < i:
        raise SystemExit(f"the markers {BEGIN} ... {END} are not in the file (in that order)")
    return text[: i + len(BEGIN)] + "\n" + body.rstrip("\n") + "\n" + text[j:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0], epilog="\n".join(__doc__.strip().splitlines()[1:]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=Path, default=common.RESULTS, help="folder of the benchmarks' JSON files")
    ap.add_argument("--write", type=Path, default=None, metavar="FILE", help="replace the table between the markers in FILE")
    args = ap.parse_args()
    body = table(load(args.results))
    print(body)
    if args.write:
        text = args.write.read_text()
        args.write.write_text(replace_between(text, body))
        print(f"wrote the table into {args.write}", file=sys.stderr)


if __name__ == "__main__":
    main()
