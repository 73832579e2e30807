"""The "Data" panel: upload a zipped dataset (checked, extracted only inside
``view.uploads_root``) to open with ``python app.py FOLDER``."""

from __future__ import annotations

from studio.ui.auth import log_action
from studio.ui.upload import UploadError


class DataPanel:
    def __init__(self, view) -> None:
        gui = view.server.gui
        with gui.add_folder("Data", expand_by_default=False):
            self.upload = gui.add_upload_button("Upload dataset (.zip)", mime_type="application/zip")

        @self.upload.on_upload
        def _(event) -> None:
            f = self.upload.value
            log_action(event, f"upload {f.name!r} ({len(f.content) / 1e6:.1f} MB)")
            try:
                out = view.accept_upload(f.name, f.content)
            except (UploadError, ValueError) as e:
                view.notify(event.client, "Upload rejected", " ".join(str(e).split()), color="red")
                return
            view.notify(event.client, "Dataset uploaded", f"{out}: open it with `python app.py {out}`")
