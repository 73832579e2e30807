"""The studio: a viser server around one :class:`ReconstructionSession`.

Threads (nerfstudio's viewer pattern):

- the *training* thread steps the session under ``session.lock`` while the state is
  ``"training"`` and publishes, at most ``mesh_hz`` times a second, the mesh in world units;
- the *ui* thread pushes that mesh to the browsers (only the vertices between remeshes, the
  whole mesh after one), highlights the sampled view's frustum and refreshes the status, the
  plots and the timing table;
- the *eval* thread renders the held-out views every ``eval_every`` iterations from a snapshot;
- one :class:`~studio.ui.render_thread.ClientRenderer` per browser renders its camera.

GUI callbacks run on viser's thread pool and take ``session.lock`` for anything that touches
the model. GUI handles live on ``server.gui`` and scene nodes on ``server.scene``, so a change
made in one browser shows in all of them. Scene names: ``/recon/mesh``, ``/recon/gt_mesh``,
``/recon/bbox``, ``/recon/cameras/train/NNN``, ``/recon/cameras/heldout/NNN``.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import dataclasses
import math
import threading
import time
import traceback
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from studio.cameras import Cameras
from studio.data import Dataset
from studio.geometry.remesh import init_pymeshlab
from studio.metrics import mask_iou, psnr
from studio.reconstruct import ReconstructionSession, RenderSnapshot
from studio.ui.export import mesh_bytes, save_run, shader_bytes
from studio.ui.render_thread import RENDER_MODES, ClientRenderer, RenderBudget, RenderOptions
from studio.ui.upload import UploadError, resolve_inside

State = Literal["training", "paused", "completed"]

MESH_COLOR = (190, 196, 210)
GT_COLOR = (90, 220, 120)
FRUSTUM_COLOR = (130, 130, 140)
HELDOUT_COLOR = (70, 140, 255)
ACTIVE_COLOR = (255, 120, 20)
BBOX_COLOR = (255, 200, 60)
LOSS_TERMS = ("total", "mask", "shading", "laplacian", "normal", "edge")
LOSS_STROKES = ("#e8e8e8", "#4dabf7", "#ff922b", "#69db7c", "#da77f2", "#ffd43b")


def sun_vector(azimuth: float, elevation: float) -> np.ndarray:
    """[3] unit direction towards the sun in camera axes (x right, y down, z forward) from
    degrees: azimuth about the image's up axis, 0 = straight behind the viewer (full phase),
    90 = to the right; elevation above the image's horizontal plane."""
    a, e = math.radians(azimuth), math.radians(elevation)
    return np.array([math.sin(a) * math.cos(e), -math.sin(e), -math.cos(a) * math.cos(e)])


def sun_angles(l_cam: np.ndarray) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of a camera-axes sun direction: the inverse of :func:`sun_vector`."""
    x, y, z = np.asarray(l_cam, np.float64) / np.linalg.norm(l_cam)
    return math.degrees(math.atan2(x, -z)), math.degrees(math.asin(max(-1.0, min(1.0, -y))))


@dataclasses.dataclass
class StudioOptions:
    """How often the studio refreshes what and how much it shows."""

    mesh_hz: float = 4.0
    """Mesh pushes per second at most (arrays go to the browser uncompressed)."""
    gui_hz: float = 2.0
    """Status, progress and weight refreshes per second."""
    plot_seconds: float = 1.0
    """Seconds between refreshes of the plots and the timing table."""
    plot_points: int = 400
    """Points per plotted curve at most (longer histories are averaged in buckets)."""
    timing_window_seconds: float = 5.0
    """The timing table shows mean stage times over this recent window."""
    thumbnail: int = 128
    """Long side in pixels of the frustum thumbnails."""
    eval_every: int = 100
    """Evaluate the held-out views every this many iterations (0: never)."""
    eval_resolution: int = 256
    """Long side in pixels of the held-out renders."""
    compare_resolution: int = 256
    """Long side in pixels of the photo / render / error comparison of a clicked view."""
    autostart: bool = True
    """Start training as soon as the server is up (otherwise wait for "Start")."""
    initial_mode: str = "neural shading"
    """Render mode shown first (a key of ``RENDER_MODES``)."""
    max_snapshot_age: float = 0.5
    """Render threads reuse a model snapshot this many seconds old while training runs."""
    priority_wait: float = 1.0
    """A still view rendered right after the camera stops holds training back at most this long."""
    title: str = "NDS studio"
    render: RenderOptions = dataclasses.field(default_factory=RenderOptions)


def _box_segments(bbox: np.ndarray) -> np.ndarray:
    """[12, 2, 3] edges of an axis-aligned box (rows: min corner, max corner)."""
    lo, hi = bbox
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    return np.stack([[corners[i], corners[j]] for i, j in edges]).astype(np.float32)


def _thumbnail(image: np.ndarray, long_side: int) -> np.ndarray:
    from PIL import Image

    img = Image.fromarray((np.clip(image, 0, 1) * 255).astype(np.uint8))
    s = long_side / max(img.size)
    if s < 1:
        img = img.resize((max(1, round(img.width * s)), max(1, round(img.height * s))), Image.BILINEAR)
    return np.asarray(img)


def _resize_views(images: torch.Tensor, masks: torch.Tensor, cameras: Cameras, long_side: int):
    """Area-downsample [N, H, W, 3] images and [N, H, W] masks (and the cameras) to ``long_side``."""
    H, W = images.shape[1:3]
    s = long_side / max(H, W)
    if s >= 1:
        return images, masks, cameras
    h, w = max(1, round(H * s)), max(1, round(W * s))
    img = torch.nn.functional.interpolate(images.permute(0, 3, 1, 2), size=(h, w), mode="area").permute(0, 2, 3, 1)
    msk = torch.nn.functional.interpolate(masks[:, None], size=(h, w), mode="area")[:, 0]
    return img, msk, cameras.scaled(w, h)


def _bucket(x: np.ndarray, n: int) -> np.ndarray:
    """Average ``x`` in at most ``n`` consecutive buckets (plots stay cheap for long runs)."""
    if len(x) <= n:
        return x
    edges = np.linspace(0, len(x), n + 1).astype(int)
    return np.add.reduceat(x, edges[:-1]) / np.diff(edges)


def _error_image(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel mean absolute error of two [H, W, 3] images as a heat map (black -> yellow)."""
    e = np.clip(np.abs(a - b).mean(-1) * 3.0, 0, 1)
    return np.stack([np.clip(2 * e, 0, 1), np.clip(2 * e - 0.5, 0, 1), np.clip(2 * e - 1, 0, 1) * 0.3], -1)


class Studio:
    """The browser-based reconstruction studio.

    Args:
        session: the optimization to run and show.
        dataset: its training views (``dataset.heldout`` for the held-out metrics,
            ``dataset.gt_mesh`` for the ground-truth overlay).
        host, port: where to serve (a busy port moves to the next free one: read ``port``).
        options: refresh rates, resolutions.
        dataset_path: recorded in saved runs.
        run_dir: default folder of "Save run". The browser may only save inside its parent
            folder (``runs_root``): a path typed into the GUI is resolved there and refused when
            it points outside.

    ``start()`` returns at once; ``stop()`` ends every thread and the server.
    """

    def __init__(
        self,
        session: ReconstructionSession,
        dataset: Dataset,
        host: str = "127.0.0.1",
        port: int = 8080,
        options: StudioOptions | None = None,
        dataset_path: str | Path | None = None,
        run_dir: str | Path | None = None,
    ) -> None:
        self.session = session
        self.dataset = dataset
        self.host = host
        self.port = port
        self.options = options or StudioOptions()
        self.dataset_path = dataset_path
        self.run_dir = Path(run_dir) if run_dir is not None else Path("runs") / time.strftime("studio-%Y%m%d-%H%M%S")
        self.runs_root = self.run_dir.resolve().parent
        self.uploads_root = self.runs_root.parent / "uploads"  # the only place uploads are written
        self.max_upload_bytes = 512 * 1024 * 1024
        self.state: State = "training" if self.options.autostart else "paused"
        self.started = self.options.autostart
        self.server = None
        self.renderers: dict[int, ClientRenderer] = {}  # connected clients
        self._all_renderers: list[ClientRenderer] = []  # every renderer started, joined in stop()
        ro = self.options.render
        self.render_budget = RenderBudget(ro.max_total_duty, ro.burst_seconds)  # shared by all clients
        self.errors: list[str] = []
        self.save_errors: list[str] = []  # refused "Save run" folders (outside runs_root)
        self.eval_history: dict[str, list[float]] = {"iteration": [], "iou": [], "psnr": []}
        self.mesh_pushes: list[dict] = []  # {"iteration", "time", "lag", "full"} per push (benchmarks)
        self.steps_done = 0
        self._stop = threading.Event()
        self._run_event = threading.Event()
        self._eval_event = threading.Event()
        self._mesh_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self._step_times: collections.deque[float] = collections.deque(maxlen=400)
        self._unpushed_since: float | None = None  # end time of the oldest step not in the browser yet
        self._mesh_box: dict | None = None  # latest published mesh (training thread -> ui thread)
        self._mesh_box_lock = threading.Lock()
        self._last_publish = 0.0
        self._pushed_topology = -1
        self._pushed_iteration = -1
        self._highlighted: set[int] = set()
        self.gui_sun = None  # (azimuth, elevation) sliders when the shader takes the light
        self._snap: tuple[tuple, float, RenderSnapshot] | None = None
        self._snap_buf: dict | None = None  # the pooled shader of the published snapshot
        self._shader_pool: list[dict] = []  # {"shader": NeuralShader, "users": renders using it}
        self._snap_lock = threading.Lock()
        self._priority_renders = 0
        self._priority_cv = threading.Condition()
        self._snapshot_wanted = False
        self._resets = 0
        self._prof_window: collections.deque = collections.deque()
        self._shown_values: dict[str, float] = {}
        self._last_eval_iteration = -1

    # ================================================================== life cycle
    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    def start(self, server=None) -> "Studio":
        """Serve (on ``server``, an existing ``viser.ViserServer``, e.g. the pose-recovery view's,
        so that open browsers stay connected; a new one on host:port otherwise) and train."""
        import viser

        init_pymeshlab()
        self._torch_threads = torch.get_num_threads()  # this thread's; render threads set their own
        self.server = server if server is not None else viser.ViserServer(host=self.host, port=self.port, verbose=False)
        self.port = self.server.get_port()
        self._build_scene()
        self._build_gui()
        self.server.on_client_connect(self._on_client_connect)
        self.server.on_client_disconnect(self._on_client_disconnect)
        for name, fn in (("train", self._train_loop), ("ui", self._ui_loop), ("eval", self._eval_loop)):
            t = threading.Thread(target=self._guard(fn), name=f"studio-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        if self.state == "training":
            self._run_event.set()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._run_event.set()
        self._eval_event.set()
        self._mesh_event.set()
        for r in self._all_renderers:
            r.stop(timeout=10)
        for t in self._threads:
            t.join(timeout=10)
        if self.server is not None:
            self.server.stop()

    def __enter__(self) -> "Studio":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _guard(self, fn):
        def run():
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - report, never die silently
                self.errors.append(f"{fn.__name__}: {type(e).__name__}: {e}\n{traceback.format_exc()}")
                self.session.log(f"studio thread {fn.__name__} failed: {type(e).__name__}: {e}")

        return run

    # ================================================================== run control
    def set_state(self, state: State) -> None:
        self.state = state
        if state == "training":
            self.started = True
            self._run_event.set()
        if self.server is not None:
            self._refresh_run_button()

    def pause(self) -> None:
        if self.state == "training":
            self.set_state("paused")

    def resume(self) -> None:
        if self.session.iteration >= self.session.config.optim.iterations and not self.session.polish_pending:
            it = self.session.iteration
            self._notify(None, "Training is complete", f"Reached {it} iterations; raise the iteration count to go on.")
            self.set_state("completed")
            return
        self.set_state("training")

    def toggle(self) -> None:
        """Start / pause / resume (the run button)."""
        if self.state == "training":
            self.pause()
        else:
            self.resume()

    def step_once(self) -> None:
        """Pause, then run exactly one iteration."""
        self.pause()
        with self.session.lock:
            if self.session.iteration < self.session.config.optim.iterations:
                self.session.step()
                self._after_step(force_publish=True)

    def reset(self) -> None:
        """Back to the initial mesh and a fresh shader; held-out metrics cleared."""
        with self.session.lock:
            self.session.reset()
            self._resets += 1
            for v in self.eval_history.values():
                v.clear()
            self._last_eval_iteration = -1
            self._publish_mesh(time.perf_counter())
        if self.state == "completed":
            self.set_state("paused")
        self._mesh_event.set()

    def remesh_now(self) -> bool:
        with self.session.lock:
            ok = self.session.remesh()
            self._publish_mesh(time.perf_counter())
        self._mesh_event.set()
        return ok

    # ================================================================== training thread
    def _train_loop(self) -> None:
        s = self.session
        # torch's thread count is per thread and new threads inherit the last one set anywhere
        # (a render thread sets 1): train with the count of the thread that started the studio.
        torch.set_num_threads(self._torch_threads)
        while not self._stop.is_set():
            if self.state != "training":
                self._run_event.wait(timeout=0.25)
                self._run_event.clear()
                continue
            if self._priority_renders and self._unpushed_since is not None:
                with s.lock:  # about to wait: show the last steps' mesh first
                    self._publish_mesh(time.perf_counter())
            with self._priority_cv:  # a person waits for a still view: let it have the CPU
                self._priority_cv.wait_for(lambda: self._priority_renders == 0, timeout=self.options.priority_wait)
            with s.lock:
                if self.state != "training":  # paused while we waited for the lock
                    continue
                if s.iteration >= s.config.optim.iterations:
                    if s.polish_pending:  # the shader alone on the final mesh, a few steps per turn
                        for _ in range(10):
                            if s.polish_pending:
                                s.polish_step()
                        if self._snapshot_wanted:
                            self._take_snapshot()  # novel views follow the polish
                        if not s.polish_pending and self.dataset.heldout is not None and self.options.eval_every:
                            self._last_eval_iteration = -1  # score the polished shader once more
                            self._eval_event.set()
                        continue
                    self.set_state("completed")
                    s.log(f"training complete at iteration {s.iteration}")
                    continue
                try:
                    s.step()
                except Exception as e:  # noqa: BLE001 - show the error, keep the studio alive
                    self.set_state("paused")
                    msg = f"iteration {s.iteration}: {type(e).__name__}: {e}"
                    s.log(msg)
                    self.errors.append(msg)
                    self._notify(None, "Training stopped", msg, color="red")
                    continue
                self._after_step()
            # Let GUI callbacks, snapshots and the eval thread take the lock between steps:
            # a lock released and re-acquired at once by the same thread is rarely handed over.
            time.sleep(0.002)

    def _after_step(self, force_publish: bool = False) -> None:
        """Bookkeeping after a step (lock held): it/s, mesh and snapshot publishing, eval."""
        s = self.session
        now = time.perf_counter()
        self.steps_done += 1
        self._step_times.append(now)
        if self._unpushed_since is None:
            self._unpushed_since = now
        if force_publish or now - self._last_publish >= 1.0 / self.options.mesh_hz or s.topology_version != self._pushed_topology:
            self._publish_mesh(now)
        if self._snapshot_wanted:
            self._take_snapshot()
        every = self.options.eval_every
        if every and self.dataset.heldout is not None and s.iteration // every != self._last_eval_iteration // every:
            self._eval_event.set()

    def _publish_mesh(self, now: float) -> None:
        """Hand the current world-unit mesh to the ui thread (lock held)."""
        s = self.session
        V, F = s.mesh_world()
        box = dict(
            iteration=s.iteration, topology=s.topology_version, V=V, F=F, time=now,
            oldest=self._unpushed_since if self._unpushed_since is not None else now,
        )
        self._unpushed_since = None
        with self._mesh_box_lock:
            self._mesh_box = box
        self._last_publish = now
        self._mesh_event.set()

    # ================================================================== snapshots for renders
    def _model_version(self) -> tuple:
        return (self._resets, self.session.iteration, self.session.topology_version)

    def _take_snapshot(self) -> None:
        """Publish a snapshot of the current mesh and shader (takes the lock: cheap between steps).

        The shader is copied into a pooled module that no render is using (a fresh deep copy
        only when all are busy), so publishing costs a parameter copy, not a module deepcopy.
        """
        s = self.session
        with s.lock:
            with self._snap_lock:
                buf = next((b for b in self._shader_pool if b["users"] == 0 and b is not self._snap_buf), None)
                if buf is not None:
                    buf["users"] = 1  # reserved for writing: readers only take the published one
            if buf is None:
                shader = copy.deepcopy(s.shader).eval()
                buf = {"shader": shader, "module": shader, "users": 1}
                with self._snap_lock:
                    self._shader_pool.append(buf)
            else:
                with torch.no_grad():
                    for dst, src in zip(buf["shader"].state_dict().values(), s.shader.state_dict().values()):
                        dst.copy_(src)
            # session.vertices is a new tensor every call and faces are replaced, never edited
            snap = RenderSnapshot(s.vertices, s.faces, buf["module"], s.norm, s.precision, s.light_camera, s.neighbors)
            key = self._model_version()
        with self._snap_lock:
            self._snap = (key, time.monotonic(), snap)
            self._snap_buf = buf
            buf["users"] -= 1
            self._snapshot_wanted = False

    @contextlib.contextmanager
    def render_snapshot(self):
        """A recent ``RenderSnapshot`` to render from, without waiting for the step in progress.

        While training runs, a snapshot up to ``max_snapshot_age`` seconds old is reused and a
        newer one is requested from the training thread (which publishes it between steps).
        When paused (or after a reset) a current one is taken at once.
        """
        with self._snap_lock:
            cached = self._snap
        fresh = cached is not None and (
            cached[0] == self._model_version() or (self.state == "training" and cached[0][0] == self._resets)
        )
        if cached is not None and fresh and cached[0] != self._model_version():
            if time.monotonic() - cached[1] > self.options.max_snapshot_age:
                self._snapshot_wanted = True
        if not fresh:
            self._take_snapshot()
        with self._snap_lock:
            snap, buf = self._snap[2], self._snap_buf
            buf["users"] += 1
        try:
            yield snap
        finally:
            with self._snap_lock:
                buf["users"] -= 1

    def render_view(self, camera: Cameras, mode: str, priority: bool = False) -> dict:
        """``render_fn`` of the client renderers: one world-unit camera, a ``RenderSnapshot`` mode.

        A ``priority`` render (the still view right after the camera stops: a person waits for
        it) holds the next training step back until it is done. It does not wait for the step in
        flight: that wait (half a step on average) cost more than sharing the cores saved.
        """
        if priority:
            with self._priority_cv:
                self._priority_renders += 1
        try:
            with self.render_snapshot() as snap:
                return snap.render(camera, mode, light_dir=self.novel_light(camera))
        finally:
            if priority:
                with self._priority_cv:
                    self._priority_renders -= 1
                    self._priority_cv.notify_all()

    def novel_light(self, camera: Cameras) -> torch.Tensor | None:
        """The light of a novel view (world axes) for a light-aware shader: the GUI's sun, which
        is set relative to the viewer (so it follows the camera, as the capture's sun followed
        the observer); None without the sliders (NDS's object-fixed lighting, or before the GUI
        exists: the snapshot then uses the capture's mean sun)."""
        if self.gui_sun is None:
            return None
        l_cam = torch.as_tensor(sun_vector(float(self.gui_sun[0].value), float(self.gui_sun[1].value)), dtype=torch.float32)
        return camera.R[0].cpu().float().T @ l_cam

    # ================================================================== scene
    def _build_scene(self) -> None:
        server, ds = self.server, self.dataset
        bbox = ds.bbox.detach().cpu().double().numpy()
        self.center = 0.5 * (bbox[0] + bbox[1])
        self.extent = float(np.linalg.norm(bbox[1] - bbox[0]))
        cams = ds.cameras
        up = -cams.R[:, 1, :].double().mean(0).numpy()  # mean image-up direction in world coordinates
        self.up = up / max(np.linalg.norm(up), 1e-12)
        server.scene.set_up_direction(tuple(float(u) for u in self.up))
        server.gui.configure_theme(control_width="large", dark_mode=True, show_share_button=False)
        frustum_scale = 0.12 * self.extent
        line = dict(thickness=1.5, thickness_units="screen")

        self.bbox_handle = server.scene.add_line_segments("/recon/bbox", _box_segments(bbox), BBOX_COLOR, **line)
        V, F = self.session.mesh_world()
        self.mesh_handle = self._add_mesh(V, F)
        self._pushed_topology = self.session.topology_version
        self._pushed_iteration = self.session.iteration
        self.gt_handle = None
        if ds.gt_mesh is not None and Path(ds.gt_mesh).is_file():
            try:
                import trimesh

                gt = trimesh.load(ds.gt_mesh, force="mesh", process=False)
                self.gt_handle = server.scene.add_mesh_simple(
                    "/recon/gt_mesh", np.asarray(gt.vertices, np.float32), np.asarray(gt.faces, np.int32),
                    color=GT_COLOR, opacity=0.45, side="double", visible=False,
                )
            except Exception as e:  # noqa: BLE001 - an unreadable overlay is not fatal
                self.session.log(f"ground-truth mesh {ds.gt_mesh} not shown: {type(e).__name__}: {e}")

        self.frusta: list = []
        self.heldout_frusta: list = []
        self._hidden_frustum = None  # the frustum the browser camera was moved into
        groups = (("train", ds, FRUSTUM_COLOR, self.frusta), ("heldout", ds.heldout, HELDOUT_COLOR, self.heldout_frusta))
        for kind, d, color, out in groups:
            if d is None:
                continue
            for i, pose in enumerate(d.cameras.viser_poses()):
                h = server.scene.add_camera_frustum(
                    f"/recon/cameras/{kind}/{i:03d}", fov=pose["fov"], aspect=pose["aspect"], scale=frustum_scale,
                    color=color, image=_thumbnail(d.images[i].cpu().numpy(), self.options.thumbnail), format="jpeg",
                    wxyz=pose["wxyz"], position=pose["position"], **line,
                )
                h.on_click(self._frustum_click_handler(kind, i))
                out.append(h)

    def _add_mesh(self, V: np.ndarray, F: np.ndarray):
        wire = getattr(self, "gui_wireframe", None)
        wireframe = bool(wire.value) if wire is not None else False
        return self.server.scene.add_mesh_simple(
            "/recon/mesh", V, F, color=MESH_COLOR, wireframe=wireframe, side="double", visible=self._mesh_visible(),
        )

    def _mesh_visible(self) -> bool:
        """Whether to draw the mesh node: always in "mesh only"; in the neural modes the rendered
        image shows the surface (a solid mesh at the same depth would z-fight with it), so only
        the wireframe, when on, is drawn over the image."""
        mode = getattr(self, "gui_mode", None)
        wire = getattr(self, "gui_wireframe", None)
        label = mode.value if mode is not None else self.options.initial_mode
        return label == "mesh only" or (wire is not None and bool(wire.value))

    def render_mode(self) -> str:
        return self.gui_mode.value

    def _on_client_connect(self, client) -> None:
        ds = self.dataset
        eye = self.overview_eye()
        with client.atomic():
            client.camera.up_direction = tuple(self.up)
            client.camera.position = tuple(eye)
            client.camera.look_at = tuple(self.center)
            client.camera.fov = float(ds.cameras.fov_y[0])
            client.camera.near = max(1e-3, 0.01 * self.extent)
            client.camera.far = 200.0 * self.extent
        r = ClientRenderer(client, self.render_view, self.render_mode, self._model_version, self.options.render, self.render_budget)
        self._all_renderers = [x for x in self._all_renderers if x.alive] + [r]
        self.renderers[client.client_id] = r.start()

    def overview_eye(self) -> np.ndarray:
        """A first viewpoint that sees the object and the cameras without sitting on a frustum:
        between training camera 0 and its nearest neighbour, raised, and pulled back."""
        c = self.dataset.cameras.centers.double().numpy()
        d = c - self.center
        dist = np.linalg.norm(d, axis=1)
        d0 = d[0] / max(dist[0], 1e-12)
        if len(c) > 1:
            j = 1 + int(np.argmin(np.linalg.norm(c[1:] - c[0], axis=1)))
            d0 = d0 + d[j] / max(dist[j], 1e-12)
        direction = d0 / max(np.linalg.norm(d0), 1e-12) + 0.6 * self.up
        direction /= max(np.linalg.norm(direction), 1e-12)
        return self.center + 1.3 * float(np.median(dist)) * direction

    def _on_client_disconnect(self, client) -> None:
        r = self.renderers.pop(client.client_id, None)
        if r is not None:
            r.stop(timeout=0)

    def _frustum_click_handler(self, kind: str, i: int):
        def on_click(event) -> None:
            d = self.dataset if kind == "train" else self.dataset.heldout
            pose = d.cameras.viser_poses()[i]
            client = event.client
            # The browser camera goes where this camera is: its frustum's thumbnail would then
            # fill the view in front of the neural rendering. Hide it until another one is clicked.
            handle = (self.frusta if kind == "train" else self.heldout_frusta)[i]
            if self._hidden_frustum is not None and self._hidden_frustum is not handle:
                self._hidden_frustum.visible = bool(self.gui_frusta.value)
            handle.visible = False
            self._hidden_frustum = handle
            if client is not None:
                R_wc = d.cameras.R[i].T.double().numpy()
                pos = np.asarray(pose["position"])
                dist = float(np.linalg.norm(self.center - pos))
                with client.atomic():
                    client.camera.up_direction = tuple(-R_wc[:, 1])
                    client.camera.position = tuple(pos)
                    client.camera.look_at = tuple(pos + dist * R_wc[:, 2])
                    client.camera.fov = pose["fov"]
            self.show_comparison(kind, i)

        return on_click

    def show_comparison(self, kind: str, i: int) -> dict:
        """Photo | neural rendering | error of one dataset view, shown in the "View" panel."""
        d = self.dataset if kind == "train" else self.dataset.heldout
        img, msk, cam = _resize_views(d.images[i : i + 1], d.masks[i : i + 1], d.cameras[i], self.options.compare_resolution)
        with self.render_snapshot() as snap:
            out = snap.render(cam, "shaded", light_dir=d.light_dir(i))
        photo = img[0].cpu().numpy()
        render = out["image"]
        gt_mask = msk[0].cpu().numpy()
        stats = {"psnr": psnr(render, photo, mask=gt_mask), "iou": mask_iou(out["mask"], gt_mask)}
        gap = np.ones((photo.shape[0], 4, 3), np.float32) * 0.15
        strip = np.concatenate([photo, gap, render, gap, _error_image(render, photo)], 1)
        self.gui_compare.image = (np.clip(strip, 0, 1) * 255).astype(np.uint8)
        self.gui_compare.visible = True
        name = d.names[i]
        self.gui_compare_text.content = (
            f"**{'training' if kind == 'train' else 'held-out'} view {name}** (iteration {self.session.iteration}): "
            f"photo · neural rendering · error  \nPSNR {stats['psnr']:.2f} dB (in the mask) · mask IoU {stats['iou']:.3f}"
        )
        return stats

    # ================================================================== gui
    def _build_gui(self) -> None:
        gui = self.server.gui
        s = self.session
        w = s.weights
        rc = s.config.remesh

        with gui.add_folder("Run"):
            self.gui_status = gui.add_markdown("")
            self.gui_progress = gui.add_progress_bar(0.0, animated=False)
            self.gui_run = gui.add_button("Pause", icon=None)
            self.gui_step = gui.add_button("Step once")
            self.gui_reset = gui.add_button("Reset to the initial mesh", color="red")
            self.gui_iterations = gui.add_number("Iterations", int(s.config.optim.iterations), min=1, step=1)
        self._refresh_run_button()
        self.gui_run.on_click(lambda _: self.toggle())
        self.gui_step.on_click(lambda _: self.step_once())
        self.gui_reset.on_click(lambda _: self.reset())

        @self.gui_iterations.on_update
        def _(_e) -> None:
            with s.lock:
                s.config.optim.iterations = int(self.gui_iterations.value)
            if self.state == "completed" and s.iteration < s.config.optim.iterations:
                self.set_state("paused")

        with gui.add_folder("View"):
            self.gui_mode = gui.add_dropdown("Render mode", tuple(RENDER_MODES), initial_value=self.options.initial_mode)
            self.gui_wireframe = gui.add_checkbox("Wireframe", False)
            self.gui_frusta = gui.add_checkbox("Cameras", True)
            self.gui_bbox = gui.add_checkbox("Bounding box", True)
            self.gui_gt = gui.add_checkbox("Ground-truth mesh", False, disabled=self.gt_handle is None,
                                           hint=None if self.gt_handle is not None else "the dataset has no ground-truth mesh")
            self.gui_resolution = gui.add_slider("Still resolution", 128, 1024, 64, self.options.render.still_resolution)
            self.gui_sun = None
            if self.session.light_camera is not None:  # a light-aware shader: the sun is the user's
                az, el = sun_angles(self.session.light_camera.cpu().numpy())
                self.gui_sun = (
                    gui.add_slider("Sun azimuth", -180.0, 180.0, 1.0, round(az), hint="degrees around the view's up axis; 0: behind the viewer"),
                    gui.add_slider("Sun elevation", -90.0, 90.0, 1.0, round(el), hint="degrees above the view's horizon"),
                )
            self.gui_compare_text = gui.add_markdown("Click a camera to compare its photo with the neural rendering.")
            self.gui_compare = gui.add_image(np.zeros((8, 24, 3), np.uint8), visible=False)
        self.mesh_handle.visible = self._mesh_visible()

        @self.gui_mode.on_update
        def _(_e) -> None:
            self.mesh_handle.visible = self._mesh_visible()
            for r in list(self.renderers.values()):
                r.notify()

        @self.gui_wireframe.on_update
        def _(_e) -> None:
            self.mesh_handle.wireframe = bool(self.gui_wireframe.value)
            self.mesh_handle.visible = self._mesh_visible()

        @self.gui_frusta.on_update
        def _(_e) -> None:
            with self.server.atomic():
                for h in self.frusta + self.heldout_frusta:
                    h.visible = bool(self.gui_frusta.value)
            self._hidden_frustum = None

        @self.gui_bbox.on_update
        def _(_e) -> None:
            self.bbox_handle.visible = bool(self.gui_bbox.value)

        @self.gui_gt.on_update
        def _(_e) -> None:
            if self.gt_handle is not None:
                self.gt_handle.visible = bool(self.gui_gt.value)

        @self.gui_resolution.on_update
        def _(_e) -> None:
            self.options.render.still_resolution = int(self.gui_resolution.value)
            for r in list(self.renderers.values()):
                r.invalidate()

        for h in self.gui_sun or ():
            @h.on_update
            def _(_e) -> None:
                for r in list(self.renderers.values()):
                    r.invalidate()

        import viser

        x_scale = {"x": viser.uplot.Scale(time=False)}
        with gui.add_folder("Plots"):
            n = len(LOSS_TERMS) + 1
            self.gui_loss_plot = gui.add_uplot(
                tuple(np.zeros(1) for _ in range(n)),
                (viser.uplot.Series(label="iteration"),)
                + tuple(viser.uplot.Series(label=k, stroke=c, width=1.5) for k, c in zip(LOSS_TERMS, LOSS_STROKES)),
                title="losses (terms unweighted, total weighted)",
                scales={**x_scale, "y": viser.uplot.Scale(distr=3)},
                aspect=1.6,
            )
            self.gui_eval_plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (
                    viser.uplot.Series(label="iteration"),
                    viser.uplot.Series(label="IoU", stroke="#69db7c", width=1.5, scale="iou"),
                    viser.uplot.Series(label="PSNR dB", stroke="#4dabf7", width=1.5, scale="psnr"),
                ),
                title="held-out views" if self.dataset.heldout is not None else "held-out views (none: use --holdout k)",
                scales={**x_scale, "iou": viser.uplot.Scale(auto=True), "psnr": viser.uplot.Scale(auto=True)},
                axes=(
                    viser.uplot.Axis(),
                    viser.uplot.Axis(scale="iou", side=3, stroke="#69db7c"),
                    viser.uplot.Axis(scale="psnr", side=1, stroke="#4dabf7", grid={"show": False}),
                ),
                aspect=1.6,
            )
            self.gui_eval_every = gui.add_number("Evaluate every", self.options.eval_every, min=0, step=10)

        @self.gui_eval_every.on_update
        def _(_e) -> None:
            self.options.eval_every = int(self.gui_eval_every.value)

        with gui.add_folder("Loss weights"):
            self.gui_weights = {
                "mask": gui.add_number("Mask", w.mask, min=0.0, step=0.01),
                "shading": gui.add_number("Shading", w.shading, min=0.0, step=0.01),
                "laplacian": gui.add_number("Laplacian", w.laplacian, min=0.0, step=0.01),
                "normal": gui.add_number("Normal consistency", w.normal, min=0.0, step=0.001),
                "edge": gui.add_number("Edge length", w.edge, min=0.0, step=0.01),
                "shading_fraction": gui.add_slider("Shading pixel fraction", 0.01, 1.0, 0.01, w.shading_fraction),
            }
        for key, h in self.gui_weights.items():
            h.on_update(self._weight_handler(key))
            self._shown_values[f"w.{key}"] = float(h.value)

        with gui.add_folder("Learning rates"):
            self.gui_lr_vertices = gui.add_number("Vertices", s.lr_vertices, min=0.0, step=1e-5)
            self.gui_lr_shader = gui.add_number("Shader", s.config.optim.lr_shader, min=0.0, step=1e-5)
        self._shown_values["lr.vertices"] = float(self.gui_lr_vertices.value)
        self._shown_values["lr.shader"] = float(self.gui_lr_shader.value)

        @self.gui_lr_vertices.on_update
        def _(_e) -> None:
            v = float(self.gui_lr_vertices.value)
            self._shown_values["lr.vertices"] = v
            s.set_lr(vertices=v)

        @self.gui_lr_shader.on_update
        def _(_e) -> None:
            v = float(self.gui_lr_shader.value)
            self._shown_values["lr.shader"] = v
            s.set_lr(shader=v)

        with gui.add_folder("Remeshing", expand_by_default=False):
            self.gui_schedule = gui.add_text("Schedule (iterations)", ", ".join(str(i) for i in rc.iterations))
            self.gui_edge_factor = gui.add_slider("Edge-length factor", 0.1, 1.0, 0.05, rc.edge_length_factor)
            self.gui_remesh = gui.add_button("Remesh now")

        @self.gui_schedule.on_update
        def _(event) -> None:
            try:
                its = self.parse_schedule(self.gui_schedule.value)
            except ValueError as e:
                self._notify(event.client, "Invalid remesh schedule", str(e), color="red")
                self.gui_schedule.value = ", ".join(str(i) for i in s.config.remesh.iterations)
                return
            with s.lock:
                s.config.remesh.iterations = its

        @self.gui_edge_factor.on_update
        def _(_e) -> None:
            with s.lock:
                s.config.remesh.edge_length_factor = float(self.gui_edge_factor.value)

        @self.gui_remesh.on_click
        def _(event) -> None:
            ok = self.remesh_now()
            self._notify(event.client, "Remeshed" if ok else "Remeshing refused", s.messages[-1] if s.messages else "")

        with gui.add_folder("Timings", expand_by_default=False):
            self.gui_timings = gui.add_markdown("*no iterations yet*")

        with gui.add_folder("Export", expand_by_default=False):
            self.gui_dl = {fmt: gui.add_button(f"Download mesh ({fmt.upper()})") for fmt in ("ply", "obj", "glb")}
            self.gui_dl_shader = gui.add_button("Download shader")
            self.gui_run_dir = gui.add_text("Run folder", self.run_dir.name, hint=f"inside {self.runs_root}")
            self.gui_save = gui.add_button("Save run")
            self.gui_resume = gui.add_button("Resume from run folder")
        for fmt, h in self.gui_dl.items():
            h.on_click(self._download_handler(fmt))

        @self.gui_dl_shader.on_click
        def _(event) -> None:
            self._send(event.client, "shader.pt", shader_bytes(s, self.dataset_path))

        @self.gui_save.on_click
        def _(event) -> None:
            try:  # the browser writes only inside runs_root
                target = resolve_inside(self.runs_root, self.gui_run_dir.value.strip() or self.run_dir.name)
            except UploadError as e:
                self._notify(event.client, "Run not saved", str(e), color="red")
                self.save_errors.append(str(e))
                return
            out = self.save_run(target)
            self._notify(event.client, "Run saved", f"{out} (mesh.ply, shader.pt, config.json)")

        @self.gui_resume.on_click
        def _(event) -> None:
            try:
                it = self.resume_from(self.gui_run_dir.value.strip() or self.run_dir.name)
            except (UploadError, ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
                self._notify(event.client, "Not resumed", " ".join(str(e).split()), color="red")
                return
            self._notify(event.client, "Resumed", f"continuing at iteration {it}")

        with gui.add_folder("Data", expand_by_default=False):
            self.gui_upload = gui.add_upload_button("Upload dataset (.zip)", mime_type="application/zip")

        @self.gui_upload.on_upload
        def _(event) -> None:
            f = self.gui_upload.value
            try:
                out = self.accept_upload(f.name, f.content)
            except (UploadError, ValueError) as e:
                self._notify(event.client, "Upload rejected", " ".join(str(e).split()), color="red")
                return
            self._notify(event.client, "Dataset uploaded", f"{out}: open it with `python app.py {out}`")

        with gui.add_folder("Log", expand_by_default=False):
            self.gui_log = gui.add_markdown("")

    def _weight_handler(self, key: str):
        def on_update(_event) -> None:
            v = float(self.gui_weights[key].value)
            self._shown_values[f"w.{key}"] = v
            with self.session.lock:
                setattr(self.session.weights, key, v)

        return on_update

    def _download_handler(self, fmt: str):
        def on_click(event) -> None:
            V, F = self.session.mesh_world()
            self._send(event.client, f"mesh_{self.session.iteration:05d}.{fmt}", mesh_bytes(V, F, fmt))

        return on_click

    @staticmethod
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

    def resume_from(self, folder: str) -> int:
        """Load ``session.pt`` of a run folder inside ``runs_root`` into the session."""
        import torch

        path = resolve_inside(self.runs_root, folder) / "session.pt"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no saved session (save a run or run `studio reconstruct` first)")
        state = torch.load(path, map_location=self.session.device, weights_only=False)
        with self.session.lock:
            self.session.load_state_dict(state)
            return int(self.session.iteration)

    def accept_upload(self, filename: str, content: bytes) -> Path:
        """Extract an uploaded zip into ``uploads_root`` (checked by ``safe_extract``) and
        validate it as a dataset; a folder that does not load is removed again."""
        import shutil

        from studio.data import DatasetError, load_dataset
        from studio.ui.upload import safe_extract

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

    def save_run(self, out_dir: str | Path | None = None) -> Path:
        return save_run(self.session, self.dataset_path, out_dir if out_dir else self.run_dir)

    def _send(self, client, filename: str, content: bytes) -> None:
        (client if client is not None else self.server).send_file_download(filename, content)

    def _notify(self, client, title: str, body: str, color: str | None = None) -> None:
        if self.server is None:
            return
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                c.add_notification(title, body, auto_close_seconds=6.0, color=color)
            except Exception:  # noqa: BLE001 - a client that just left
                pass

    def _refresh_run_button(self) -> None:
        label = {"training": "Pause", "paused": "Resume" if self.started else "Start", "completed": "Resume"}[self.state]
        if self.gui_run.label != label:
            self.gui_run.label = label

    # ================================================================== ui thread
    def _ui_loop(self) -> None:
        next_gui = next_plot = 0.0
        while not self._stop.is_set():
            self._mesh_event.wait(timeout=1.0 / self.options.gui_hz)
            self._mesh_event.clear()
            if self._stop.is_set():
                break
            try:
                next_gui, next_plot = self._ui_tick(next_gui, next_plot)
            except Exception as e:  # noqa: BLE001 - one bad refresh must not end the live view
                msg = f"ui: {type(e).__name__}: {e}"
                if msg not in self.errors:
                    self.errors.append(msg)
                    self.session.log(f"studio {msg}\n{traceback.format_exc()}")
                time.sleep(0.2)

    def _ui_tick(self, next_gui: float, next_plot: float) -> tuple[float, float]:
        if self.state != "training" and self._pushed_iteration != self.session.iteration:
            with self.session.lock:  # paused: nobody publishes; take the mesh ourselves
                self._publish_mesh(time.perf_counter())
        self._push_mesh()
        self._highlight_frusta()
        now = time.monotonic()
        if now >= next_gui:
            next_gui = now + 1.0 / self.options.gui_hz
            self._refresh_status()
            self._sync_values()
        if now >= next_plot:
            next_plot = now + self.options.plot_seconds
            self._refresh_plots()
            self._refresh_timings()
            self._refresh_log()
        return next_gui, next_plot

    def _push_mesh(self) -> None:
        with self._mesh_box_lock:
            box, self._mesh_box = self._mesh_box, None
        if box is None:
            return
        full = box["topology"] != self._pushed_topology
        if full:
            with self.server.atomic():
                self.mesh_handle = self._add_mesh(box["V"], box["F"])
        else:
            self.mesh_handle.vertices = box["V"]
        self._pushed_topology = box["topology"]
        self._pushed_iteration = box["iteration"]
        now = time.perf_counter()
        self.mesh_pushes.append(dict(iteration=box["iteration"], time=now, lag=now - box["oldest"], full=full))
        del self.mesh_pushes[:-2000]

    def _highlight_frusta(self) -> None:
        views = set(self.session.last_views) if self.session.iteration > 0 else set()
        if views == self._highlighted:
            return
        with self.server.atomic():
            for i in self._highlighted - views:
                if i < len(self.frusta):
                    self.frusta[i].color = FRUSTUM_COLOR
            for i in views - self._highlighted:
                if i < len(self.frusta):
                    self.frusta[i].color = ACTIVE_COLOR
        self._highlighted = views

    def iterations_per_second(self, window: float = 5.0) -> float:
        t = list(self._step_times)
        if len(t) < 2:
            return 0.0
        now = time.perf_counter()
        recent = [x for x in t if now - x <= window]
        if len(recent) < 2:
            return 0.0 if now - t[-1] > window else 1.0 / max(t[-1] - t[-2], 1e-9)
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)

    def _refresh_status(self) -> None:
        s = self.session
        total = max(1, s.config.optim.iterations)
        ips = self.iterations_per_second() if self.state == "training" else 0.0
        n_faces = len(s.faces)
        polishing = s.polish_pending and self.state == "training"
        phase = f" · shader polish {s.polish_progress} / {s.polish_steps or s.config.polish.steps}" if polishing else ""
        self.gui_status.content = (
            f"**{self.state}** · iteration **{s.iteration}** / {total} · {ips:.2f} it/s{phase}  \n"
            f"{n_faces:,} faces · {s.remesh_count} remeshes · {len(self.renderers)} browser(s)"
        )
        self.gui_progress.value = float(min(100.0, 100.0 * s.iteration / total))
        self._refresh_run_button()

    def _sync_values(self) -> None:
        """Show values the session changed itself (x4 weights and x0.75 lr after a remesh)."""
        s = self.session
        current = {f"w.{k}": float(getattr(s.weights, k)) for k in self.gui_weights}
        current["lr.vertices"] = float(s.lr_vertices)
        current["lr.shader"] = float(s.config.optim.lr_shader)
        handles = {f"w.{k}": h for k, h in self.gui_weights.items()}
        handles["lr.vertices"] = self.gui_lr_vertices
        handles["lr.shader"] = self.gui_lr_shader
        for key, v in current.items():
            if not math.isclose(self._shown_values.get(key, math.nan), v, rel_tol=1e-9, abs_tol=0.0):
                self._shown_values[key] = v
                handles[key].value = v
        sched = ", ".join(str(i) for i in s.config.remesh.iterations)
        try:
            same = self.parse_schedule(self.gui_schedule.value) == tuple(s.config.remesh.iterations)
        except ValueError:
            same = False
        if not same:
            self.gui_schedule.value = sched
        if int(self.gui_iterations.value) != s.config.optim.iterations:
            self.gui_iterations.value = int(s.config.optim.iterations)

    def _refresh_plots(self) -> None:
        h = self.session.history
        n = min(len(h[k]) for k in ("iteration",) + LOSS_TERMS)
        if n >= 2:
            x = _bucket(np.asarray(h["iteration"][:n], np.float64), self.options.plot_points)
            ys = [np.maximum(_bucket(np.asarray(h[k][:n], np.float64), self.options.plot_points), 1e-8) for k in LOSS_TERMS]
            self._set_plot(self.gui_loss_plot, (x, *ys))
        e = self.eval_history
        m = min(len(v) for v in e.values())
        if m >= 1:
            self._set_plot(self.gui_eval_plot, tuple(np.asarray(e[k][:m], np.float64) for k in ("iteration", "iou", "psnr")))

    def _set_plot(self, handle, data: tuple[np.ndarray, ...]) -> None:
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
        with self.server.atomic():
            scales = dict(handle.scales or {})
            scales["x"] = viser.uplot.Scale(time=False, range=(lo, hi))
            handle.scales = scales
            handle.data = data

    def timing_rows(self) -> list[dict]:
        """Profiler stages with their mean time over the last ``timing_window_seconds``."""
        rows = self.session.profiler.rows()
        now = time.monotonic()
        totals = {r["stage"]: (r["total_s"], r["count"]) for r in rows}
        self._prof_window.append((now, totals))
        while len(self._prof_window) > 1 and now - self._prof_window[1][0] >= self.options.timing_window_seconds:
            self._prof_window.popleft()
        old = self._prof_window[0][1]
        out = []
        for r in rows:
            t0, c0 = old.get(r["stage"], (0.0, 0))
            dc = r["count"] - c0
            mean = 1e3 * (r["total_s"] - t0) / dc if dc > 0 else r["mean_ms"]
            out.append(dict(r, window_ms=mean, window_count=dc))
        return out

    def _refresh_timings(self) -> None:
        rows = [r for r in self.timing_rows() if r["stage"].startswith("iteration") or r["stage"] == "remeshing"]
        if not rows:
            return
        it = next((r["window_ms"] for r in rows if r["stage"] == "iteration"), None)
        lines = ["| stage | ms | % |", "|:--|--:|--:|"]
        for r in rows:
            name = "\u00a0\u00a0\u00a0" * r["depth"] + r["stage"].rsplit("/", 1)[-1]
            share = f"{100 * r['window_ms'] / it:.0f}" if it and r["stage"] != "remeshing" else ""
            lines.append(f"| {name} | {r['window_ms']:.1f} | {share} |")
        lines.append(f"\nmean over the last {self.options.timing_window_seconds:.0f} s of training (remeshing: per call)")
        self.gui_timings.content = "\n".join(lines)

    def _refresh_log(self) -> None:
        msgs = self.session.messages[-8:]
        text = "\n".join(f"- {m}" for m in msgs) if msgs else "*no messages*"
        if self.errors:
            text += "\n\n**errors:**\n" + "\n".join(f"- {e.splitlines()[0]}" for e in self.errors[-3:])
        if self.gui_log.content != text:
            self.gui_log.content = text

    # ================================================================== eval thread
    def _eval_loop(self) -> None:
        held = self.dataset.heldout
        if held is None:
            return
        torch.set_num_threads(1)  # background work: leave the cores to training and the views
        img, msk, cams = _resize_views(held.images, held.masks, held.cameras, self.options.eval_resolution)
        img, msk = img.cpu().numpy(), msk.cpu().numpy()
        while not self._stop.is_set():
            self._eval_event.wait(timeout=1.0)
            self._eval_event.clear()
            if self._stop.is_set():
                break
            it = self.session.iteration
            every = self.options.eval_every
            if not every or it == 0 or it // every == self._last_eval_iteration // every:
                continue
            self.evaluate_heldout(img, msk, cams)

    def evaluate_heldout(self, images=None, masks=None, cameras=None) -> dict | None:
        """Mean mask IoU and PSNR (inside the true mask) over the held-out views; appended to
        ``eval_history``."""
        held = self.dataset.heldout
        if held is None:
            return None
        if images is None:
            images, masks, cameras = _resize_views(held.images, held.masks, held.cameras, self.options.eval_resolution)
            images, masks = images.cpu().numpy(), masks.cpu().numpy()
        with self.session.lock:
            snap = self.session.snapshot()
            it = self.session.iteration
            resets = self._resets
        self._last_eval_iteration = it
        ious, psnrs = [], []
        for i in range(len(cameras)):
            out = snap.render(cameras[i], "shaded", light_dir=held.light_dir(i))
            ious.append(mask_iou(out["mask"], masks[i]))
            p = psnr(out["image"], images[i], mask=masks[i])
            if math.isfinite(p):
                psnrs.append(p)
        res = {"iteration": it, "iou": float(np.mean(ious)), "psnr": float(np.mean(psnrs)) if psnrs else float("nan")}
        if resets == self._resets:
            for k, v in res.items():
                self.eval_history[k].append(float(v))
        return res
