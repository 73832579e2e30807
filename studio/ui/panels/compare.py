"""The "Compare" panel (``python app.py RUN_A --compare RUN_B``): which run renders which half
of the novel views, both runs' held-out scores (scored once, in the background, on A's
held-out views at the runner's ``eval_resolution``), and B's mesh as an overlay."""

from __future__ import annotations

import threading

from studio.ui.runstats import mean_scores

MESH_B_COLOR = (255, 150, 70)


def _scores(s: dict | None) -> str:
    if s is None:
        return "*scoring ...*"
    return f"IoU {s['iou']:.3f} · PSNR {s['psnr']:.2f} dB · SSIM {s['ssim']:.3f}"


class ComparePanel:
    def __init__(self, view) -> None:
        gui, c = view.server.gui, view.compare
        self.view = view
        self.scores: dict[str, dict | None] = {"A": None, "B": None}
        self.errors: list[str] = []
        V, F = c.run_b.vertices, c.run_b.faces
        self.mesh_b = view.server.scene.add_mesh_simple("/compare/mesh_b", view.scene.display(V), F.astype("int32"),
                                                        color=MESH_B_COLOR, opacity=0.6, side="double", visible=False)
        with gui.add_folder("Compare"):
            self.text = gui.add_markdown(self._text())
            self.show_b = gui.add_checkbox("Mesh of B", False, hint="B's mesh.ply over A's mesh (orange)")
        self.show_b.on_update(lambda _e: setattr(self.mesh_b, "visible", bool(self.show_b.value)))
        self.thread = None
        if view.dataset.heldout is not None:
            self.thread = threading.Thread(target=self._score, name="studio-compare-scores", daemon=True)
            self.thread.start()

    def _text(self) -> str:
        c, held = self.view.compare, self.view.dataset.heldout
        lines = [f"**left, A:** {c.label_a}  ", f"**right, B:** {c.label_b}  "]
        if held is None:
            lines.append("no held-out views (run A was trained with `--holdout 0`)")
        else:
            lines.append(f"held-out views of A ({len(held)}, {self.view.runner.options.eval_resolution} px):  ")
            lines += [f"A: {_scores(self.scores['A'])}  ", f"B: {_scores(self.scores['B'])}"]
        lines += [f"\n*note: {w}*" for w in c.warnings]
        return "\n".join(lines)

    def _score(self) -> None:
        runner = self.view.runner
        try:
            views = runner.eval_views()
            self.scores["A"] = runner.evaluate_heldout(views)
            self.text.content = self._text()
            self.scores["B"] = mean_scores(self.view.compare.snap_b, views)
        except Exception as e:  # noqa: BLE001 - shown, never a dead thread
            self.errors.append(f"compare scores: {type(e).__name__}: {e}")
            self.view.session.log(self.errors[-1])
        self.text.content = self._text()
