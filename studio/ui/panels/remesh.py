"""The "Remeshing" panel: the schedule, the edge-length factor and "Remesh now"."""

from __future__ import annotations

from studio.ui.auth import check_number, log_action


def parse_schedule(text: str) -> tuple[int, ...]:
    """"500, 1000 1500" -> (500, 1000, 1500); raises ValueError naming the bad entry."""
    out = []
    for tok in text.replace(",", " ").replace(";", " ").split():
        try:
            v = int(float(tok))
        except ValueError:
            raise ValueError(f"{tok!r} is not an iteration number") from None
        if v < 0 or v != float(tok):
            raise ValueError(f"{tok!r} is not a non-negative whole iteration number")
        out.append(v)
    return tuple(sorted(set(out)))


class RemeshPanel:
    def __init__(self, view) -> None:
        gui, runner, s = view.server.gui, view.runner, view.session
        self.view = view
        st = s.state
        with gui.add_folder("Remeshing", expand_by_default=False):
            self.schedule = gui.add_text("Schedule (iterations)", ", ".join(str(i) for i in st.remesh_at))
            self.edge_factor = gui.add_slider("Edge-length factor", 0.1, 1.0, 0.05, st.edge_length_factor)
            self.button = gui.add_button("Remesh now")

        @self.schedule.on_update
        def _(event) -> None:
            try:
                its = parse_schedule(self.schedule.value)
            except ValueError as e:
                view.notify(event.client, "Invalid remesh schedule", str(e), color="red")
                self.schedule.value = ", ".join(str(i) for i in s.state.remesh_at)
                return
            log_action(event, f"remesh schedule = {its}")
            runner.set_remesh(schedule=its)

        @self.edge_factor.on_update
        def _(event) -> None:
            if check_number(view, event, self.edge_factor, 0.1, 1.0, float(s.state.edge_length_factor)):
                log_action(event, f"edge-length factor = {self.edge_factor.value}")
                runner.set_remesh(edge_length_factor=float(self.edge_factor.value))

        @self.button.on_click
        def _(event) -> None:
            log_action(event, "remesh now")
            ok = runner.remesh_now()
            view.notify(event.client, "Remeshed" if ok else "Remeshing refused", s.messages[-1] if s.messages else "")

    def refresh(self) -> None:
        s = self.view.session
        try:
            same = parse_schedule(self.schedule.value) == tuple(s.state.remesh_at)
        except ValueError:
            same = False
        if not same:
            self.schedule.value = ", ".join(str(i) for i in s.state.remesh_at)
