"""The "Export" panel: mesh and shader downloads, and "Save run" / "Resume from run folder"
into run folders inside ``view.runs_root`` (the same layout ``reconstruct`` writes). A radiance
field's mesh download is the mesh the view shows (its last extraction); its run folder holds
``field.pt`` (no shader download)."""

from __future__ import annotations

from studio.runfolder import RunError, mesh_bytes, shader_bytes
from studio.ui.auth import log_action
from studio.ui.upload import UploadError, resolve_inside


class ExportPanel:
    def __init__(self, view) -> None:
        gui, s, method = view.server.gui, view.session, view.runner.method
        with gui.add_folder("Export", expand_by_default=False):
            self.downloads = {fmt: gui.add_button(f"Download mesh ({fmt.upper()})") for fmt in ("ply", "obj", "glb")}
            self.download_shader = gui.add_button("Download shader") if method.name == "mesh" else None
            self.download_textured = gui.add_button("Download textured mesh (GLB)", hint="made after the polish (mesh.glb)") \
                if method.name == "mesh" else None
            self.run_dir = gui.add_text("Run folder", view.run_dir.name, hint=f"inside {view.runs_root}")
            self.save = gui.add_button("Save run")
            self.resume = gui.add_button("Resume from run folder")

        def download(fmt: str):
            def on_click(event) -> None:
                log_action(event, f"download mesh ({fmt})")
                if method.live_mesh:
                    V, F, it = *s.mesh_world(), s.iteration
                else:  # no marching cubes in a GUI callback: the extracted mesh the view shows
                    pub = view.runner.published
                    V, F, it = pub.vertices, pub.faces, pub.iteration
                view.send(event.client, f"mesh_{it:05d}.{fmt}", mesh_bytes(V, F, fmt))

            return on_click

        for fmt, h in self.downloads.items():
            h.on_click(download(fmt))
        if self.download_shader is not None:
            self.download_shader.on_click(lambda event: (log_action(event, "download shader"),
                                                         view.send(event.client, "shader.pt", shader_bytes(s, view.runner.info))))

        if self.download_textured is not None:
            @self.download_textured.on_click
            def _(event) -> None:
                log_action(event, "download textured mesh")
                t = view.textured_glb()
                if t is None:
                    view.notify(event.client, "No texture yet", "The textured mesh is made after the last iteration and "
                                "the shader polish (texture.enabled in the run's settings).")
                    return
                view.send(event.client, "mesh.glb", t[1])

        @self.save.on_click
        def _(event) -> None:
            log_action(event, f"save run {self.run_dir.value!r}")
            try:  # the browser writes only inside runs_root
                out = view.save_run(resolve_inside(view.runs_root, self.run_dir.value.strip() or view.run_dir.name))
            except (UploadError, ValueError, OSError) as e:  # ValueError: a NUL in the name
                view.notify(event.client, "Run not saved", str(e), color="red")
                view.save_errors.append(str(e))
                return
            view.notify(event.client, "Run saved", f"{out} ({method.run_files})")

        @self.resume.on_click
        def _(event) -> None:
            log_action(event, f"resume from {self.run_dir.value!r}")
            try:
                it = view.resume_from(self.run_dir.value.strip() or view.run_dir.name)
            except (UploadError, RunError, ValueError, KeyError, RuntimeError, OSError) as e:
                view.notify(event.client, "Not resumed", " ".join(str(e).split()), color="red")
                return
            view.notify(event.client, "Resumed", f"continuing at iteration {it}")
