"""Batch catalogues: which datasets to reconstruct, and the runs a sweep makes of them.

A catalogue is either a folder whose immediate subfolders are datasets (any layout
``load_dataset`` reads; each run is named after its subfolder), or a CSV file with a header
row ``name,data`` and optional columns ``gt_mesh``, ``preset``, ``set`` (semicolon-separated
``KEY=VALUE``), paths relative to the CSV. Every path is made absolute here, before anything
is submitted.
"""

from __future__ import annotations

import csv
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=,+-]*$")


class CatalogueError(ValueError):
    """The catalogue itself is unusable (one line naming the file and the problem)."""


@dataclass(frozen=True)
class Entry:
    """One dataset of a catalogue."""

    name: str
    data: Path
    """Dataset folder (absolute)."""
    gt_mesh: Path | None = None
    preset: str | None = None
    """The entry's preset (None: the batch's ``--preset``)."""
    sets: tuple[str, ...] = ()
    """The entry's ``section.field=value`` overrides (before the batch's ``--set``)."""


@dataclass(frozen=True)
class BatchRun:
    """One run of a batch: an entry with the sweep values it takes."""

    name: str
    entry: Entry
    sets: tuple[str, ...] = field(default=())
    """The sweep's ``KEY=VALUE`` assignments of this run."""


def _check_name(name: str, where: str) -> str:
    if not _NAME.match(name) or name in (".", ".."):
        raise CatalogueError(f"{where}: run name {name!r} is not a plain folder name (letters, digits, . _ - = , +)")
    return name


def read_catalogue(path: str | Path) -> list[Entry]:
    """The entries of a catalogue folder or CSV file (see the module doc), sorted by name for a
    folder, in file order for a CSV. Raises CatalogueError naming the file."""
    path = Path(path)
    if path.is_dir():
        subs = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
        if not subs:
            raise CatalogueError(f"{path}: no dataset subfolders (a catalogue is a folder of datasets or a CSV file)")
        return [Entry(_check_name(p.name, str(path)), p.resolve(),
                      gt_mesh=(p / "gt_mesh.ply").resolve() if (p / "gt_mesh.ply").is_file() else None) for p in subs]
    if not path.is_file():
        raise CatalogueError(f"{path}: no such catalogue (a folder of datasets or a CSV file)")
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as e:
        raise CatalogueError(f"{path}: not a readable CSV file ({e})") from None
    missing = {"name", "data"} - set(header or [])
    if missing:
        raise CatalogueError(f"{path}: the header row needs the columns name,data (missing: {', '.join(sorted(missing))})")
    if not rows:
        raise CatalogueError(f"{path}: no entries below the header row")
    base = path.resolve().parent
    entries, seen = [], set()
    for k, row in enumerate(rows, start=2):
        where = f"{path}, line {k}"
        name = _check_name((row.get("name") or "").strip(), where)
        if name in seen:
            raise CatalogueError(f"{where}: the name {name!r} appears twice")
        seen.add(name)
        data = (row.get("data") or "").strip()
        if not data:
            raise CatalogueError(f"{where}: no data folder for {name!r}")
        gt = (row.get("gt_mesh") or "").strip()
        sets = tuple(s.strip() for s in (row.get("set") or "").split(";") if s.strip())
        for s in sets:
            if "=" not in s:
                raise CatalogueError(f"{where}: set entry {s!r} is not KEY=VALUE")
        entries.append(Entry(name, (base / data).resolve(), (base / gt).resolve() if gt else None,
                             (row.get("preset") or "").strip() or None, sets))
    return entries


def parse_sweep(text: str) -> tuple[str, tuple[str, ...]]:
    """``"weights.laplacian=10,20,40"`` -> ("weights.laplacian", ("10", "20", "40"))."""
    key, sep, values = text.partition("=")
    vals = tuple(v.strip() for v in values.split(",") if v.strip())
    if not sep or not key.strip() or not vals:
        raise CatalogueError(f"--sweep {text!r}: use KEY=V1,V2,... (e.g. weights.laplacian=10,20,40)")
    return key.strip(), vals


def runs_of(entries: list[Entry], sweeps: list[str] | tuple[str, ...] = ()) -> list[BatchRun]:
    """Every entry once (named as the entry), or with ``--sweep``s every entry for each value
    of their product, named ``<entry>__<key>=<value>...``."""
    parsed = [parse_sweep(s) for s in sweeps]
    if not parsed:
        return [BatchRun(e.name, e) for e in entries]
    runs = []
    for e in entries:
        for combo in itertools.product(*[[(k, v) for v in vals] for k, vals in parsed]):
            sets = tuple(f"{k}={v}" for k, v in combo)
            runs.append(BatchRun(_check_name("__".join([e.name, *sets]), "--sweep"), e, sets))
    return runs
