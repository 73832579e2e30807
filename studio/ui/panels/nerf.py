"""The "Radiance field" panel (``--method nerf``): the learning-rate schedule's peak and final
rates, how often the mesh is extracted for the view (marching cubes), and "Extract mesh now"."""

from __future__ import annotations

import math

from studio.ui.auth import check_number, log_action


class NerfPanel:
    def __init__(self, view) -> None:
        gui, runner, s = view.server.gui, view.runner, view.session
        self.view = view
        o = s.state  # the running schedule (lr, lr_final), not the recipe
        with gui.add_folder("Radiance field"):
            self.lr = gui.add_number("Learning rate", o.lr, min=0.0, step=1e-4,
                                     hint="the schedule's peak, after the warm-up; it decays towards the final rate")
            self.lr_final = gui.add_number("Final learning rate", o.lr_final, min=0.0, step=1e-5)
            self.mesh_every = gui.add_number("Mesh every (iterations)", runner.options.mesh_every, min=0, step=50,
                                             hint="marching cubes of the density for the 3-D view (0: only at the end)")
            self.mesh_now = gui.add_button("Extract mesh now")
            self.info = gui.add_markdown("")
        self._shown = {"lr": float(o.lr), "lr_final": float(o.lr_final)}

        def rate(key: str, handle):
            def on_update(_e) -> None:
                if not check_number(view, _e, handle, 0.0, 1e3, self._shown[key]):
                    return
                log_action(_e, f"{key} = {handle.value}")
                v = float(handle.value)
                self._shown[key] = v
                runner.set_lr(**{key: v})

            return on_update

        self.lr.on_update(rate("lr", self.lr))
        self.lr_final.on_update(rate("lr_final", self.lr_final))
        @self.mesh_every.on_update
        def _(_e) -> None:
            if check_number(view, _e, self.mesh_every, 0, 10**9, runner.options.mesh_every):
                log_action(_e, f"mesh every = {self.mesh_every.value}")
                runner.set_mesh_every(int(self.mesh_every.value))

        self.mesh_now.on_click(lambda _e: (log_action(_e, "extract mesh now"), runner.request_mesh()))

    def refresh(self) -> None:
        s, pub = self.view.session, self.view.runner.published
        o = s.state  # the running schedule (lr, lr_final), not the recipe
        for key, handle in (("lr", self.lr), ("lr_final", self.lr_final)):
            v = float(getattr(o, key))
            if not math.isclose(self._shown[key], v, rel_tol=1e-9, abs_tol=0.0):
                self._shown[key] = handle.value = v
        text = (f"step size now {s.lr_at(s.iteration):.3g} · the mesh shown: iteration {pub.iteration}, "
                f"{len(pub.faces):,} faces")
        if self.info.content != text:
            self.info.content = text
