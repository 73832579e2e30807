"""The "Run" panel: status line, progress, run/step/reset buttons, the iteration count, and
the "Log" folder."""

from __future__ import annotations

from studio.ui.auth import check_number, log_action


class RunPanel:
    """With ``view.training`` False (a finished run, inspected) only the status and the log."""

    def __init__(self, view) -> None:
        gui, runner, s = view.server.gui, view.runner, view.session
        self.view = view
        self.controls = view.training
        with gui.add_folder("Run"):
            self.status = gui.add_markdown("")
            self.progress = gui.add_progress_bar(0.0, animated=False)
            if self.controls:
                self._add_controls(gui, runner, s)
        with gui.add_folder("Log", expand_by_default=False):
            self.log = gui.add_markdown("")

    def _add_controls(self, gui, runner, s) -> None:
        self.button = gui.add_button("Pause", icon=None)
        self.step = gui.add_button("Step once")
        self.reset = gui.add_button(runner.method.reset_label, color="red")
        self.iterations = gui.add_number("Iterations", int(s.state.iterations), min=1, step=1)
        self.refresh_button()

        def toggle(_e) -> None:
            log_action(_e, "pause" if runner.state == "training" else "start / resume")
            runner.toggle()
            self.refresh_button()

        def reset(_e) -> None:
            log_action(_e, "reset")
            runner.reset()
            self.refresh_button()

        def set_iterations(_e) -> None:
            if not check_number(self.view, _e, self.iterations, 1, 10**9, s.state.iterations):
                return
            log_action(_e, f"iterations = {self.iterations.value}")
            runner.set_iterations(int(self.iterations.value))
            self.refresh_button()

        self.button.on_click(toggle)
        self.step.on_click(lambda _e: (log_action(_e, "step once"), runner.step_once()))
        self.reset.on_click(reset)
        self.iterations.on_update(set_iterations)

    def refresh_button(self) -> None:
        r = self.view.runner
        label = {"training": "Pause", "paused": "Resume" if r.started else "Start", "completed": "Resume"}[r.state]
        if self.button.label != label:
            self.button.label = label

    def refresh(self) -> None:
        view, s = self.view, self.view.session
        r = view.runner
        total = max(1, s.state.iterations)
        training = r.state == "training"
        ips = r.iterations_per_second() if training else 0.0
        polishing = s.polish_pending and training
        phase = f" · shader polish {s.polish_progress} / {s.polish_steps or s.config.polish.steps}" if polishing else ""
        head = (f"**{r.state}** · iteration **{s.iteration}** / {total} · {ips:.2f} it/s{phase}" if self.controls
                else f"**inspecting a run** · iteration **{s.iteration}** / {total}")  # nothing trains here
        self.status.content = f"{head}  \n{r.method.status()} · {len(view.renderers)} browser(s)"
        self.progress.value = float(min(100.0, 100.0 * s.iteration / total))
        if not self.controls:
            return
        self.refresh_button()
        if int(self.iterations.value) != s.state.iterations:
            self.iterations.value = int(s.state.iterations)

    def refresh_slow(self) -> None:
        msgs = self.view.session.messages[-8:]
        text = "\n".join(f"- {m}" for m in msgs) if msgs else "*no messages*"
        errors = self.view.errors
        if errors:
            text += "\n\n**errors:**\n" + "\n".join(f"- {e.splitlines()[0]}" for e in errors[-3:])
        if self.log.content != text:
            self.log.content = text
