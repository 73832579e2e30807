"""The "Plots" panel (loss curves on a log axis, held-out IoU and PSNR, how often to evaluate)
and the "Timings" panel (mean stage times over the last seconds of training)."""

from __future__ import annotations

import math
import numpy as np

from studio.ui.auth import check_number, log_action

LOSS_STROKES = ("#e8e8e8", "#4dabf7", "#ff922b", "#69db7c", "#da77f2", "#ffd43b")


def bucket(x: np.ndarray, n: int) -> np.ndarray:
    """Average ``x`` in at most ``n`` consecutive buckets (plots stay cheap for long runs)."""
    if len(x) <= n:
        return x
    edges = np.linspace(0, len(x), n + 1).astype(int)
    return np.add.reduceat(x, edges[:-1]) / np.diff(edges)


def log_ticks(lo: float, hi: float) -> tuple[tuple[float, ...], tuple[str, ...]]:
    """Decade ticks covering [lo, hi] (lo > 0) and their labels ("1", "0.01", "1e-05"): uPlot's
    own labels on a log axis round small decades to "0"."""
    a, b = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    if b <= a:
        b = a + 1
    splits = tuple(10.0**k for k in range(a, b + 1))
    return splits, tuple(f"{v:g}" for v in splits)


class PlotsPanel:
    def __init__(self, view) -> None:
        import viser

        gui = view.server.gui
        self.view = view
        self.terms = terms = view.runner.method.loss_terms  # the method's: NDS's or the NeRF's
        x_scale = {"x": viser.uplot.Scale(time=False)}
        with gui.add_folder("Plots"):
            n = len(terms) + 1
            self.loss = gui.add_uplot(
                tuple(np.zeros(1) for _ in range(n)),
                (viser.uplot.Series(label="iteration"),)
                + tuple(viser.uplot.Series(label=k, stroke=c, width=1.5) for k, c in zip(terms, LOSS_STROKES)),
                title=view.runner.method.loss_title,
                scales={**x_scale, "y": viser.uplot.Scale(distr=3)},
                aspect=1.6,
            )
            self.eval = gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (
                    viser.uplot.Series(label="iteration"),
                    viser.uplot.Series(label="IoU", stroke="#69db7c", width=1.5, scale="iou"),
                    viser.uplot.Series(label="PSNR dB", stroke="#4dabf7", width=1.5, scale="psnr"),
                ),
                title="held-out views" if view.dataset.heldout is not None else "held-out views (none: use --holdout k)",
                scales={**x_scale, "iou": viser.uplot.Scale(auto=True), "psnr": viser.uplot.Scale(auto=True)},
                axes=(
                    viser.uplot.Axis(),
                    viser.uplot.Axis(scale="iou", side=3, stroke="#69db7c"),
                    viser.uplot.Axis(scale="psnr", side=1, stroke="#4dabf7", grid={"show": False}),
                ),
                aspect=1.6,
            )
            self.eval_every = gui.add_number("Evaluate every", view.runner.options.eval_every, min=0, step=10)
        @self.eval_every.on_update
        def _(_e) -> None:
            if check_number(view, _e, self.eval_every, 0, 10**9, view.runner.options.eval_every):
                log_action(_e, f"evaluate every = {self.eval_every.value}")
                view.runner.set_eval_every(int(self.eval_every.value))

        with gui.add_folder("Timings", expand_by_default=False):
            self.timings = gui.add_markdown("*no iterations yet*")

    def refresh_slow(self) -> None:
        import viser

        opts = self.view.options
        h = self.view.session.history
        n = min(len(h[k]) for k in ("iteration",) + tuple(self.terms))
        if n >= 2:
            x = bucket(np.asarray(h["iteration"][:n], np.float64), opts.plot_points)
            ys = [np.maximum(bucket(np.asarray(h[k][:n], np.float64), opts.plot_points), 1e-8) for k in self.terms]
            splits, labels = log_ticks(min(float(y.min()) for y in ys), max(float(y.max()) for y in ys))
            y_axis = viser.uplot.Axis(scale="y", splits=splits, values=labels)
            self._set(self.loss, (x, *ys), axes=(viser.uplot.Axis(), y_axis))
        e = self.view.runner.eval_history
        m = min(len(v) for v in e.values())
        if m >= 1:
            self._set(self.eval, tuple(np.asarray(e[k][:m], np.float64) for k in ("iteration", "iou", "psnr")))
        self._refresh_timings()

    def _set(self, handle, data: tuple[np.ndarray, ...], axes=None) -> None:
        """New curves with the x range pinned to the data.

        viser's client keeps a chart's x range relative to the previous one across data updates;
        for a chart created before it was first drawn that previous range is a placeholder, and
        the curves end up off-screen. A static x range, updated with the data, avoids that.
        """
        import viser

        x = data[0]
        lo, hi = float(x[0]), float(x[-1])
        if hi <= lo:
            hi = lo + 1.0
        with self.view.server.atomic():
            scales = dict(handle.scales or {})
            scales["x"] = viser.uplot.Scale(time=False, range=(lo, hi))
            handle.scales = scales
            if axes is not None:
                handle.axes = axes
            handle.data = data

    def _refresh_timings(self) -> None:
        window = self.view.runner.options.timing_window_seconds
        per_call = ("remeshing", "marching cubes")
        rows = [r for r in self.view.runner.timing_rows() if r["stage"].startswith("iteration") or r["stage"] in per_call]
        if not rows:
            return
        it = next((r["window_ms"] for r in rows if r["stage"] == "iteration"), None)
        lines = ["| stage | ms | % |", "|:--|--:|--:|"]
        for r in rows:
            name = "\u00a0\u00a0\u00a0" * r["depth"] + r["stage"].rsplit("/", 1)[-1]
            share = f"{100 * r['window_ms'] / it:.0f}" if it and r["stage"] not in per_call else ""
            lines.append(f"| {name} | {r['window_ms']:.1f} | {share} |")
        lines.append(f"\nmean over the last {window:.0f} s of training (remeshing, marching cubes: per call)")
        self.timings.content = "\n".join(lines)
