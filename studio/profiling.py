"""Hierarchical wall-clock timings, as in the NDS supplementary material (Table 1).

``with prof("rasterize"):`` blocks nest; a stage's name is its path ("iteration/g-buffers/
rasterize"). On CUDA, ``sync=True`` synchronizes at block boundaries so that times are real.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path

import torch


class Profiler:
    """Accumulates totals and counts per nested stage. Thread-safe for readers (``table``)."""

    def __init__(self, enabled: bool = True, sync: bool = False) -> None:
        self.enabled = enabled
        self.sync = sync and torch.cuda.is_available()
        self.totals: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.last: dict[str, float] = {}  # the most recent time of each stage
        self._stack = threading.local()
        self._lock = threading.Lock()

    def _path(self) -> list[str]:
        if not hasattr(self._stack, "names"):
            self._stack.names = []
        return self._stack.names

    @contextlib.contextmanager
    def __call__(self, name: str):
        if not self.enabled:
            yield
            return
        path = self._path()
        path.append(name)
        key = "/".join(path)
        if self.sync:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.sync:
                torch.cuda.synchronize()
            dt = time.perf_counter() - t0
            path.pop()
            with self._lock:
                self.totals[key] = self.totals.get(key, 0.0) + dt
                self.counts[key] = self.counts.get(key, 0) + 1
                self.last[key] = dt

    def reset(self) -> None:
        with self._lock:
            self.totals.clear()
            self.counts.clear()
            self.last.clear()

    def rows(self) -> list[dict]:
        """[{stage, depth, total_s, count, mean_ms}] in first-seen order (parents before children)."""
        with self._lock:
            items = list(self.totals.items())
            counts = dict(self.counts)
        out = []
        for key, total in items:
            out.append(
                dict(stage=key, depth=key.count("/"), total_s=total, count=counts[key], mean_ms=1e3 * total / counts[key])
            )
        # order: depth-first by path, keeping first-seen order of siblings
        order = {k: i for i, (k, _) in enumerate(items)}

        def sort_key(r):
            parts = r["stage"].split("/")
            return [order.get("/".join(parts[: i + 1]), 1 << 30) for i in range(len(parts))]

        return sorted(out, key=sort_key)

    def table(self) -> str:
        lines = [f"{'stage':<44} {'total s':>9} {'count':>7} {'mean ms':>9}"]
        for r in self.rows():
            name = "  " * r["depth"] + r["stage"].rsplit("/", 1)[-1]
            lines.append(f"{name:<44} {r['total_s']:>9.3f} {r['count']:>7d} {r['mean_ms']:>9.2f}")
        return "\n".join(lines)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.rows(), indent=2))
