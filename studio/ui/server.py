"""The studio's browser view: a viser server showing one :class:`~studio.ui.runner.Runner`.

The runner trains (its module doc holds the threading contract); this view only shows and
steers it:

- the *ui* thread waits for the runner's next :class:`~studio.ui.runner.Published` mesh and
  pushes it to the browsers (only the vertices between remeshes, the whole mesh after one;
  vertices not while the mesh node is hidden, as in the neural modes: every scene change
  keeps viser's client drawing for a quarter second, for nothing there), highlights the
  sampled view's frustum, and refreshes the panels;
- one :class:`~studio.ui.render_thread.ClientRenderer` per browser renders its camera from
  the runner's snapshots;
- GUI callbacks (viser's thread pool) call the runner's methods, never the session directly.

The scene is ``studio/ui/scene.py``; each folder of the side bar is a panel in
``studio/ui/panels/``. GUI handles live on ``server.gui`` and scene nodes on ``server.scene``,
so a change made in one browser shows in all of them. With ``training=False`` (``python
app.py RUN_DIR``) the view inspects a finished run: no run, weight or remesh controls.

Either method trains here (``runner.method``, :mod:`studio.ui.methods`): the mesh method
gets the "Loss weights" / "Learning rates" and "Remeshing" panels, a radiance field the
"Radiance field" panel (learning rates, how often its mesh is extracted). With a
:class:`~studio.ui.compare.Comparison` (``python app.py RUN_A --compare RUN_B``) every novel
view is split: its left half rendered by this view's run, its right half by the other run.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import threading
import time
import traceback
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from studio.cameras import Cameras
from studio.data import Dataset
from studio.data.images import shrink_views
from studio.metrics import error_map, mask_iou, psnr
from studio.runfolder import RunFolder, RunInfo
from studio.ui.auth import log_action
from studio.ui.methods import Method
from studio.ui.panels.compare import ComparePanel
from studio.ui.panels.data import DataPanel
from studio.ui.panels.export import ExportPanel
from studio.ui.panels.nerf import NerfPanel
from studio.ui.panels.plots import PlotsPanel
from studio.ui.panels.remesh import RemeshPanel
from studio.ui.panels.run import RunPanel
from studio.ui.panels.view import ViewPanel
from studio.ui.panels.weights import WeightsPanel
from studio.ui.render_thread import ClientRenderer, RenderBudget, RenderOptions
from studio.ui.runner import Runner, RunnerOptions
from studio.ui.scene import SceneNodes, object_sphere, overview_view
from studio.ui.upload import UploadError, resolve_inside, safe_extract

TRAINING_PANELS = {"mesh": (("weights", WeightsPanel), ("remesh", RemeshPanel)), "nerf": (("nerf", NerfPanel),)}
"""The steering panels of each method (``Method.name``), shown while it trains."""


@dataclasses.dataclass
class StudioOptions(RunnerOptions):
    """How often the studio refreshes what and how much it shows (and the runner's rates)."""

    gui_hz: float = 2.0
    """Status, progress and weight refreshes per second."""
    plot_seconds: float = 1.0
    """Seconds between refreshes of the plots and the timing table."""
    plot_points: int = 400
    """Points per plotted curve at most (longer histories are averaged in buckets)."""
    thumbnail: int = 128
    """Long side in pixels of the frustum thumbnails."""
    compare_resolution: int = 256
    """Long side in pixels of the photo / render / error comparison of a clicked view."""
    initial_mode: str = "neural shading"
    """Render mode shown first (a key of ``RENDER_MODES``)."""
    title: str = "NDS studio"
    highlight_hz: float = 1.0
    """Frustum highlights (the views the last step sampled) per second at most when no mesh
    push carries them (the neural modes, where the mesh node is hidden); with the mesh in view
    each push carries one."""
    render: RenderOptions = dataclasses.field(default_factory=RenderOptions)


class _OneLineHandshakeErrors(logging.Filter):
    """A health check or port scan of the studio's port is not a websocket client: websockets
    logs each one as "opening handshake failed" with a traceback. Keep one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() == "opening handshake failed" and record.exc_info:
            exc = record.exc_info[1]
            cause = exc.__cause__ or exc
            record.msg, record.args = "rejected a non-websocket request (%s: %s)", (type(cause).__name__, cause)
            record.exc_info, record.exc_text, record.levelno, record.levelname = None, None, logging.INFO, "INFO"
        return True


_HANDSHAKE_FILTER = _OneLineHandshakeErrors()


class Studio:
    """The browser-based reconstruction studio.

    Args:
        session: the optimization to run and show (either method's session).
        dataset: its training views (``dataset.heldout`` for the held-out metrics,
            ``dataset.gt_mesh`` for the ground-truth overlay).
        host, port: where to serve (a busy port moves to the next free one: read ``port``).
        options: refresh rates, resolutions (and the runner's, :class:`RunnerOptions`).
        info: where the views came from, recorded in saved runs (default: the dataset's folder).
        run_dir: default folder of "Save run". The browser may only save inside its parent
            folder (``runs_root``): a path typed into the GUI is resolved there and refused when
            it points outside.
        training: False to inspect a finished run (no training controls; nothing trains).
        autosave: checkpoint the run into ``run_dir`` while it trains (after each remesh and
            every ``options.checkpoint_seconds``), as ``reconstruct`` does.
        method: the session's :class:`~studio.ui.methods.Method` (default: the runner's choice).
        compare: a second run rendered into the right half of every novel view.

    ``start()`` returns at once; ``stop()`` ends every thread and the server.
    """

    def __init__(
        self,
        session,
        dataset: Dataset,
        host: str = "127.0.0.1",
        port: int = 8080,
        options: StudioOptions | None = None,
        info: RunInfo | None = None,
        run_dir: str | Path | None = None,
        training: bool = True,
        autosave: bool = False,
        method: Method | None = None,
        compare=None,
    ) -> None:
        self.session = session
        self.dataset = dataset
        self.host = host
        self.port = port
        self.options = options or StudioOptions()
        self.training = training
        if not training:
            self.options.autostart = False
        if info is None:
            info = RunInfo(str(Path(dataset.root).resolve()) if dataset.root else None,
                           pixel_offset=float(dataset.pixel_offset), device=str(session.device))
        self.run_dir = Path(run_dir) if run_dir is not None else Path("runs") / time.strftime("studio-%Y%m%d-%H%M%S")
        self.runner = Runner(session, dataset, self.options, info, on_notice=lambda t, b, c: self.notify(None, t, b, c),
                             autosave_dir=self.run_dir if autosave and training else None, method=method)
        self.compare = compare
        self.runs_root = self.run_dir.resolve().parent
        self.uploads_root = self.runs_root.parent / "uploads"  # the only place uploads are written
        self.max_upload_bytes = 512 * 1024 * 1024
        self.server = None
        self.scene: SceneNodes | None = None
        self.panels = SimpleNamespace()
        self.renderers: dict[int, ClientRenderer] = {}  # connected clients
        self._all_renderers: list[ClientRenderer] = []  # every renderer started, joined in stop()
        ro = self.options.render
        self.render_budget = RenderBudget(ro.max_total_duty, ro.burst_seconds)  # shared by all clients
        self.ui_errors: list[str] = []
        self.save_errors: list[str] = []  # refused "Save run" folders (outside runs_root)
        self.mesh_pushes: list[dict] = []  # {"iteration", "time", "lag", "full"} per push (benchmarks)
        self._stop = threading.Event()
        self._ui_thread: threading.Thread | None = None
        self._pushed: tuple[int, int] = (0, -1)  # (publication version, topology) in the browsers
        self._seen = 0  # the newest publication version the ui thread has handled
        self._push_lock = threading.Lock()
        self._textured: tuple[object, bytes] | None = None  # (key, GLB) the browsers have

    # ================================================================== life cycle
    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    @property
    def errors(self) -> list[str]:
        """Failures of the runner's threads and of the ui thread (empty when all is well)."""
        return self.runner.errors + self.ui_errors

    @property
    def threads(self) -> list[threading.Thread]:
        """The studio's own threads (the runner's and the ui thread; not the render threads)."""
        return self.runner.threads + ([self._ui_thread] if self._ui_thread is not None else [])

    def start(self, server=None) -> "Studio":
        """Serve (on ``server``, an existing ``viser.ViserServer``, e.g. the pose-recovery view's,
        so that open browsers stay connected; a new one on host:port otherwise) and train."""
        import viser

        logging.getLogger("websockets.server").addFilter(_HANDSHAKE_FILTER)
        self.server = server if server is not None else viser.ViserServer(host=self.host, port=self.port, verbose=False)
        self.port = self.server.get_port()
        self.server.gui.configure_theme(control_width="large", dark_mode=True, show_share_button=False)
        pub = self.runner.published
        self.scene = SceneNodes(self.server, self.dataset, pub.vertices, pub.faces, self.options.thumbnail,
                                self._frustum_click_handler, self.session.log)
        self._pushed = (pub.version, pub.topology)
        self._seen = pub.version
        p = self.panels
        p.run = RunPanel(self)
        p.view = ViewPanel(self)
        p.plots = PlotsPanel(self)
        if self.compare is not None:
            p.compare = ComparePanel(self)
        if self.training:
            for name, cls in TRAINING_PANELS[self.runner.method.name]:
                setattr(p, name, cls(self))
        p.export = ExportPanel(self)
        if self.training:
            p.data = DataPanel(self)
        self.server.on_client_connect(self._on_client_connect)
        self.server.on_client_disconnect(self._on_client_disconnect)
        self.runner.start()
        self._ui_thread = threading.Thread(target=self._ui_loop, name="studio-ui", daemon=True)
        self._ui_thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.runner.stop()
        for r in self._all_renderers:
            r.stop(timeout=10)
        if self._ui_thread is not None:
            self._ui_thread.join(timeout=10)
        if self.server is not None:
            self.server.stop()

    def __enter__(self) -> "Studio":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ================================================================== renders
    def novel_light(self, camera: Cameras) -> torch.Tensor | None:
        """The light of a novel view (world axes) for a light-aware shader: the GUI's sun, which
        is set relative to the viewer (so it follows the camera, as the capture's sun followed
        the observer); None without the sliders (NDS's object-fixed lighting, or before the GUI
        exists: the snapshot then uses the capture's mean sun)."""
        panel = getattr(self.panels, "view", None)
        l_cam = panel.sun_camera() if panel is not None else None
        if l_cam is None:
            return None
        return camera.R[0].cpu().float().T @ torch.as_tensor(l_cam, dtype=torch.float32)

    def render_view(self, camera: Cameras, mode: str, priority: bool = False) -> dict:
        """``render_fn`` of the client renderers (see :meth:`Runner.render_view`), lit by the GUI's
        sun: a browser camera in display units (``scene.scale``) in, its depth in display units out."""
        s = self.scene.scale if self.scene is not None else 1.0
        if s != 1.0:
            camera = Cameras(camera.K, camera.R, camera.t * s, camera.width, camera.height)
        light = self.novel_light(camera)
        if self.compare is not None:
            out = self.compare.render(camera, mode, light, lambda c: self.runner.render_view(c, mode, priority, light_dir=light))
        else:
            out = self.runner.render_view(camera, mode, priority, light_dir=light)
        if s != 1.0:
            out = dict(out, depth=out["depth"] / s)
        return out

    def render_mode(self) -> str:
        return self.panels.view.mode.value

    def notify_renderers(self) -> None:
        for r in list(self.renderers.values()):
            r.notify()

    def invalidate_renderers(self) -> None:
        for r in list(self.renderers.values()):
            r.invalidate()

    def show_comparison(self, kind: str, i: int) -> dict:
        """Photo | neural rendering | error of one dataset view, shown in the "View" panel."""
        d = self.dataset if kind == "train" else self.dataset.heldout
        img, msk, cam = shrink_views(d.images[i : i + 1], d.masks[i : i + 1], d.cameras[i], self.options.compare_resolution)
        with self.runner.render_snapshot() as snap:
            out = snap.render(cam, "shaded", light_dir=d.light_dir(i))
        photo = img[0].cpu().numpy()
        render = out["image"]
        gt_mask = msk[0].cpu().numpy()
        stats = {"psnr": psnr(render, photo, mask=gt_mask), "iou": mask_iou(out["mask"], gt_mask)}
        gap = np.ones((photo.shape[0], 4, 3), np.float32) * 0.15
        strip = np.concatenate([photo, gap, render, gap, error_map(render, photo)], 1)
        panel = self.panels.view
        panel.compare.image = (np.clip(strip, 0, 1) * 255).astype(np.uint8)
        panel.compare.visible = True
        panel.compare_text.content = (
            f"**{'training' if kind == 'train' else 'held-out'} view {d.names[i]}** (iteration {self.session.iteration}): "
            f"photo · neural rendering · error  \nPSNR {stats['psnr']:.2f} dB (in the mask) · mask IoU {stats['iou']:.3f}"
        )
        return stats

    # ================================================================== clients
    def _on_client_connect(self, client) -> None:
        log_action(SimpleNamespace(client=client), "connected")
        cams = self.dataset.cameras
        sc = self.scene
        V = self.runner.published.vertices
        center, radius = object_sphere(V) if len(V) else (sc.center, sc.radius)  # no mesh yet: the box
        eye, fov = overview_view(cams.centers.double().numpy(), center, sc.up, radius, float(cams.fov_y[0]),
                                 clearance=1.5 * sc.frustum_depth)
        with client.atomic():
            client.camera.up_direction = tuple(sc.up)
            client.camera.position = tuple(sc.display(eye))
            client.camera.look_at = tuple(sc.display(center))
            client.camera.fov = fov
            client.camera.near = max(1e-4, 0.01 * sc.extent / sc.scale)
            client.camera.far = 200.0 * sc.extent / sc.scale
        r = ClientRenderer(client, self.render_view, self.render_mode, self.runner.model_version, self.options.render,
                           self.render_budget)
        self._all_renderers = [x for x in self._all_renderers if x.alive] + [r]
        self.renderers[client.client_id] = r.start()

    def _on_client_disconnect(self, client) -> None:
        log_action(SimpleNamespace(client=client), "disconnected")
        r = self.renderers.pop(client.client_id, None)
        if r is not None:
            r.stop(timeout=0)

    def _frustum_click_handler(self, kind: str, i: int):
        def on_click(event) -> None:
            d = self.dataset if kind == "train" else self.dataset.heldout
            pose = d.cameras.viser_poses()[i]
            client = event.client
            self.scene.hide_frustum(kind, i)
            if client is not None:
                R_wc = d.cameras.R[i].T.double().numpy()
                pos = self.scene.display(np.asarray(pose["position"]))
                dist = float(np.linalg.norm(self.scene.display(self.scene.center) - pos))
                with client.atomic():
                    client.camera.up_direction = tuple(-R_wc[:, 1])
                    client.camera.position = tuple(pos)
                    client.camera.look_at = tuple(pos + dist * R_wc[:, 2])
                    client.camera.fov = pose["fov"]
            self.show_comparison(kind, i)

        return on_click

    def send(self, client, filename: str, content: bytes) -> None:
        (client if client is not None else self.server).send_file_download(filename, content)

    def notify(self, client, title: str, body: str, color: str | None = None) -> None:
        if self.server is None:
            return
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                c.add_notification(title, body, auto_close_seconds=6.0, color=color)
            except Exception:  # noqa: BLE001 - a client that just left
                pass

    # ================================================================== run folders, uploads
    def save_run(self, folder: str | Path | None = None) -> Path:
        """Save the run into ``folder`` (default ``run_dir``; the GUI's button passes only folders
        inside ``runs_root``)."""
        return self.runner.save_run(Path(folder) if folder else self.run_dir)

    def resume_from(self, folder: str) -> int:
        """Load ``session.pt`` of a run folder inside ``runs_root`` into the session."""
        return self.runner.resume_from(resolve_inside(self.runs_root, folder))

    def accept_upload(self, filename: str, content: bytes) -> Path:
        """Extract an uploaded zip into ``uploads_root`` (checked by ``safe_extract``) and
        validate it as a dataset; a folder that does not load is removed again."""
        from studio.data import DatasetError, load_dataset

        stem = Path(filename).stem or "dataset"
        name = "".join(c if c.isalnum() or c in "-_" else "_" for c in stem)[:64] + time.strftime("-%Y%m%d-%H%M%S")
        self.uploads_root.mkdir(parents=True, exist_ok=True)
        out = safe_extract(content, self.uploads_root, name, max_bytes=self.max_upload_bytes)
        try:
            load_dataset(out)
        except (DatasetError, ValueError) as e:
            shutil.rmtree(out, ignore_errors=True)
            raise UploadError(f"{filename}: not a usable dataset ({e})") from None
        return out

    # ================================================================== ui thread
    def _ui_loop(self) -> None:
        next_gui = next_plot = next_highlight = 0.0
        while not self._stop.is_set():
            pub = self.runner.wait_published(self._seen, timeout=1.0 / self.options.gui_hz)
            if self._stop.is_set():
                break
            try:
                pushed = self._push_mesh(pub)
                self._seen = pub.version
                now = time.monotonic()
                if pushed or now >= next_highlight:
                    # with the mesh, or at highlight_hz, not on every wake: each scene change makes
                    # viser's client draw continuously for a quarter second (README, "Performance")
                    next_highlight = now + 1.0 / self.options.highlight_hz
                    views = set(self.session.last_views) if self.session.iteration > 0 else set()
                    self.scene.highlight(views)
                if now >= next_gui:
                    next_gui = now + 1.0 / self.options.gui_hz
                    self._refresh("refresh")
                    self._push_textured()
                if now >= next_plot:
                    next_plot = now + self.options.plot_seconds
                    self._refresh("refresh_slow")
            except Exception as e:  # noqa: BLE001 - one bad refresh must not end the live view
                msg = f"ui: {type(e).__name__}: {e}"
                if msg not in self.ui_errors:
                    self.ui_errors.append(msg)
                    self.session.log(f"studio {msg}\n{traceback.format_exc()}")
                time.sleep(0.2)

    def _refresh(self, method: str) -> None:
        for panel in vars(self.panels).values():
            fn = getattr(panel, method, None)
            if fn is not None:
                fn()

    def style_mesh(self, visible: bool, wireframe: bool) -> None:
        """Show or hide the mesh node; shown, it gets the newest mesh first (vertices wait
        while it is hidden, see ``_push_mesh``)."""
        if visible:
            self._push_mesh(self.runner.published, hidden_too=True)
        self.scene.style_mesh(visible, wireframe)

    def textured_glb(self) -> tuple[object, bytes] | None:
        """(key, GLB bytes) of the textured mesh to show: the live run's once its texture stage
        has finished, or an inspected run folder's ``mesh.glb``; None before there is one. The
        key changes when the texture does."""
        trainer = self.runner.trainer
        files = trainer.textured_files()
        if files is not None:
            return ("live", id(trainer.textured)), files[RunFolder.GLB]
        if not self.training:
            glb = RunFolder(self.run_dir).path(RunFolder.GLB)
            if glb.is_file():
                key = ("file", str(glb), glb.stat().st_mtime_ns)
                if self._textured is not None and self._textured[0] == key:
                    return self._textured
                return key, glb.read_bytes()
        return None

    def _push_textured(self) -> None:
        """Send the textured mesh to the browsers when it is new (at the GUI refresh rate)."""
        t = self.textured_glb()
        if t is None or (self._textured is not None and self._textured[0] == t[0]):
            return
        self._textured = t
        self.scene.set_textured(t[1], visible=self.panels.view.textured())

    def show_textured(self, visible: bool) -> None:
        """The "textured mesh" view mode: the textured node shown (sent first when new)."""
        if self.scene is None:
            return
        if visible:
            self._push_textured()
        self.scene.show_textured(visible)

    def _push_mesh(self, pub, hidden_too: bool = False) -> bool:
        """Send the published mesh unless the browsers have it; True when sent. New vertices
        on the same faces wait while the mesh node is hidden (``hidden_too`` sends them anyway);
        a new topology (a remesh, a radiance field's new mesh) is always sent."""
        with self._push_lock:
            version, topology = self._pushed
            if pub.version == version:
                return False
            full = pub.topology != topology
            if not (full or hidden_too or self.scene.mesh_visible):
                return False
            self.scene.set_mesh(pub.vertices, pub.faces if full else None)
            self._pushed = (pub.version, pub.topology)
        now = time.perf_counter()
        self.mesh_pushes.append(dict(iteration=pub.iteration, time=now, lag=now - pub.oldest, full=full))
        del self.mesh_pushes[:-2000]
        return True
