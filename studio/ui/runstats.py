"""The runner's measurements, apart from its threads: the training rate, stage times over a
recent window, and the held-out scores of a render snapshot (``Runner.evaluate_heldout`` and
the side-by-side comparison of two runs score alike through :func:`mean_scores`)."""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Callable


from studio.data import Dataset
from studio.data.images import shrink_views

SCORE_KEYS = ("iou", "psnr", "ssim")


def eval_views(heldout: Dataset, resolution: int) -> Dataset:
    """The held-out views with their long side at ``resolution`` (their own lights kept), on the CPU."""
    img, msk, cams = shrink_views(heldout.images, heldout.masks, heldout.cameras, resolution)
    return dataclasses.replace(heldout, images=img.cpu(), masks=msk.cpu(), cameras=cams)


def mean_scores(snap, views: Dataset) -> dict[str, float]:
    """Mean mask IoU, PSNR and SSIM (inside the true mask) of ``snap`` (``RenderSnapshot.render``'s
    contract) over ``views``, scored as ``evaluate`` scores (``studio.evaluation.scored_views``);
    NaN scores of single views are left out."""
    from studio.evaluation import mean_metrics, scored_views

    return mean_metrics([m for _, m in scored_views(snap, views)], SCORE_KEYS)


class StepRate:
    """Iterations per second from the end times of the last steps.

    ``clock``: the clock of the times given to :meth:`tick` (``time.perf_counter``, the runner's);
    a test passes a fake one.
    """

    def __init__(self, keep: int = 400, clock: Callable[[], float] = time.perf_counter) -> None:
        self.times: collections.deque[float] = collections.deque(maxlen=keep)
        self.clock = clock

    def tick(self, now: float) -> None:
        self.times.append(now)

    def per_second(self, window: float = 5.0) -> float:
        t = list(self.times)
        if len(t) < 2:
            return 0.0
        now = self.clock()
        recent = [x for x in t if now - x <= window]
        if len(recent) < 2:
            return 0.0 if now - t[-1] > window else 1.0 / max(t[-1] - t[-2], 1e-9)
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)


class TimingWindow:
    """Profiler stages (``Profiler.rows()``) with their mean time over the last ``seconds``
    (of ``clock``: ``time.monotonic``; a test passes a fake one)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._window: collections.deque = collections.deque()
        self.clock = clock

    def rows(self, rows: list[dict], seconds: float) -> list[dict]:
        now = self.clock()
        totals = {r["stage"]: (r["total_s"], r["count"]) for r in rows}
        self._window.append((now, totals))
        while len(self._window) > 1 and now - self._window[1][0] >= seconds:
            self._window.popleft()
        old = self._window[0][1]
        out = []
        for r in rows:
            t0, c0 = old.get(r["stage"], (0.0, 0))
            dc = r["count"] - c0
            mean = 1e3 * (r["total_s"] - t0) / dc if dc > 0 else r["mean_ms"]
            out.append(dict(r, window_ms=mean, window_count=dc))
        return out


class DutyCycle:
    """Paces background work to at most ``duty`` of the wall time: after a run of ``d`` seconds
    begun at ``t0``, the next may begin at ``t0 + d / duty`` (``duty`` >= 1 or <= 0: at any time).

    ``clock``: what :meth:`ready` compares with; the times given to :meth:`record` are of the same
    clock (``time.monotonic``, the runner's; a test passes a fake one).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.next_time = 0.0  # of clock()

    def ready(self) -> bool:
        return self.clock() >= self.next_time

    def record(self, t0: float, t1: float, duty: float) -> None:
        self.next_time = t0 + (t1 - t0) / duty if 0 < duty < 1 else 0.0

    def reset(self) -> None:
        self.next_time = 0.0
