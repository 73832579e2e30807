"""The "Loss weights" and "Learning rates" panels: the running values, editable while training
runs, and refreshed when the session changes them itself (x4 regularizer weights and x0.75
vertex step size after a remesh, halved step sizes after a roll-back)."""

from __future__ import annotations

import math

from studio.ui.auth import check_number, log_action

class WeightsPanel:
    def __init__(self, view) -> None:
        gui, runner, s = view.server.gui, view.runner, view.session
        self.view = view
        w = s.weights
        with gui.add_folder("Loss weights"):
            self.weights = {
                "mask": gui.add_number("Mask", w.mask, min=0.0, step=0.01),
                "shading": gui.add_number("Shading", w.shading, min=0.0, step=0.01),
                "laplacian": gui.add_number("Laplacian", w.laplacian, min=0.0, step=0.01),
                "normal": gui.add_number("Normal consistency", w.normal, min=0.0, step=0.001),
                "edge": gui.add_number("Edge length", w.edge, min=0.0, step=0.01),
                "shading_fraction": gui.add_slider("Shading pixel fraction", 0.01, 1.0, 0.01, w.shading_fraction),
            }
        with gui.add_folder("Learning rates"):
            self.lr_vertices = gui.add_number("Vertices", s.lr_vertices, min=0.0, step=1e-5)
            self.lr_shader = gui.add_number("Shader", s.lr_shader, min=0.0, step=1e-5)
        self._shown = {f"w.{k}": float(h.value) for k, h in self.weights.items()}
        self._shown.update({"lr.vertices": float(self.lr_vertices.value), "lr.shader": float(self.lr_shader.value)})

        def weight_handler(key: str):
            def on_update(_e) -> None:
                lo, hi = (0.01, 1.0) if key == "shading_fraction" else (0.0, 1e6)
                if not check_number(view, _e, self.weights[key], lo, hi, float(getattr(s.weights, key))):
                    return
                log_action(_e, f"weight {key} = {self.weights[key].value}")
                v = float(self.weights[key].value)
                self._shown[f"w.{key}"] = v
                runner.set_weight(key, v)

            return on_update

        for key, h in self.weights.items():
            h.on_update(weight_handler(key))

        @self.lr_vertices.on_update
        def _(_e) -> None:
            if not check_number(view, _e, self.lr_vertices, 0.0, 1e3, float(s.lr_vertices)):
                return
            log_action(_e, f"learning rate vertices = {self.lr_vertices.value}")
            v = float(self.lr_vertices.value)
            self._shown["lr.vertices"] = v
            runner.set_lr(vertices=v)

        @self.lr_shader.on_update
        def _(_e) -> None:
            if not check_number(view, _e, self.lr_shader, 0.0, 1e3, float(s.lr_shader)):
                return
            log_action(_e, f"learning rate shader = {self.lr_shader.value}")
            v = float(self.lr_shader.value)
            self._shown["lr.shader"] = v
            runner.set_lr(shader=v)

    def refresh(self) -> None:
        s = self.view.session
        current = {f"w.{k}": float(getattr(s.weights, k)) for k in self.weights}
        current["lr.vertices"] = float(s.lr_vertices)
        current["lr.shader"] = float(s.lr_shader)
        handles = {f"w.{k}": h for k, h in self.weights.items()}
        handles["lr.vertices"], handles["lr.shader"] = self.lr_vertices, self.lr_shader
        for key, v in current.items():
            if not math.isclose(self._shown.get(key, math.nan), v, rel_tol=1e-9, abs_tol=0.0):
                self._shown[key] = v
                handles[key].value = v
