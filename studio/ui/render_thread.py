"""One render thread per connected browser: novel views of the trained shader.

The browser's camera callback only records that the camera moved and wakes the thread
(heavy work never runs in ``camera.on_update``, the nerfstudio / nerfview pattern). The thread
renders a low-resolution view while the camera moves and a full-resolution one once it has
been still for ``still_delay`` seconds, and refreshes the still view while training changes the
model. Images go to the browser with ``client.scene.set_background_image(..., depth=...)`` so
that frusta and overlays are occluded by the rendered surface where it is in front of them.

The renderer never touches the session: it calls ``render_fn(camera, mode)`` (gsplat's viewer
contract), which renders from a snapshot without holding the training lock.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import threading
import time
from typing import Callable

import numpy as np

from studio.cameras import Cameras, intrinsics_from_fov, wxyz_to_rotmat

__all__ = ["RENDER_MODES", "ClientRenderer", "RenderBudget", "RenderOptions", "background_depth", "camera_from_viser"]

# viser packs background depth as 24-bit fixed point with 1e-5 steps (``set_background_image``).
VISER_MAX_DEPTH = (2**24 - 1) / 100_000  # 167.77 scene units

RENDER_MODES = {"neural shading": "shaded", "textured mesh": None, "normals": "normals", "mask": "mask", "mesh only": None}
"""GUI label -> ``RenderSnapshot.render`` mode (None: no background image: the browser draws the
mesh, or the textured mesh, itself at its own frame rate)."""


@dataclasses.dataclass
class RenderOptions:
    """How the per-client renderer trades latency for resolution."""

    moving_resolution: int = 128
    """Long side in pixels of the views rendered while the camera moves."""
    still_resolution: int = 512
    """Long side in pixels of the view rendered once the camera stops."""
    still_delay: float = 0.3
    """Seconds without camera updates after which the camera counts as still."""
    max_moving_fps: float = 12.0
    """Upper bound on low-resolution renders per second."""
    max_moving_duty: float = 0.2
    """Fraction of the time at most spent rendering while the camera moves (the rest of the CPU
    stays with training): after a render of ``dt`` seconds the next one waits ``dt (1/duty - 1)``."""
    refresh_seconds: float = 2.0
    """Re-render the still view at most this often while the model changes (live preview)."""
    refresh_duty: float = 0.1
    """Fraction of the time at most spent on those refreshes: after a still view of ``dt``
    seconds the next refresh waits at least ``dt (1/duty - 1)`` (a 0.3 s view: 2.7 s). The
    refreshes compete with training for the same cores; a moved camera is served at once."""
    max_total_duty: float = 0.3
    """Fraction of the time at most spent rendering by all clients together (a token bucket
    shared by their threads): one browser never meets it, eight moving cameras share it, and
    training keeps the rest of the machine."""
    burst_seconds: float = 0.6
    """Render time the shared budget lends at once: a full view after a stop starts at once
    unless many clients have just drained it."""
    jpeg_quality: int = 85
    torch_threads: int = 1
    """Intra-op threads of the render thread (0: torch's default). One keeps the render from
    oversubscribing the cores next to the training thread's OpenMP team: two teams of two
    threads on two cores made a 512 px view 3-5x slower than one thread did."""


def camera_from_viser(wxyz, position, fov: float, aspect: float, long_side: int) -> Cameras:
    """A world-unit :class:`Cameras` for a viser client camera.

    Args:
        wxyz: quaternion of ``R_world_camera`` (viser's camera frame is OpenCV's: +z forward,
            +y down).
        position: camera centre in world coordinates.
        fov: vertical field of view, radians.
        aspect: width / height of the browser's canvas.
        long_side: pixels along the longer image side.

    Returns:
        One camera of size W x H with square pixels and a centred principal point.
    """
    aspect = float(aspect) if aspect and math.isfinite(aspect) and aspect > 0 else 1.0
    if aspect >= 1:
        W, H = long_side, max(1, round(long_side / aspect))
    else:
        W, H = max(1, round(long_side * aspect)), long_side
    R_world_camera = wxyz_to_rotmat(wxyz)
    R_camera_world = R_world_camera.T
    t = -R_camera_world @ np.asarray(position, dtype=np.float64)
    K = intrinsics_from_fov(math.degrees(fov), W, H)
    return Cameras(K, np.asarray(R_camera_world, np.float32), np.asarray(t, np.float32), W, H)


def background_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """Depth for viser's compositing: the surface's camera z, far away on the background.

    Returns None when the surface lies beyond what viser can encode (``VISER_MAX_DEPTH`` scene
    units; e.g. DTU in millimetres): the image is then shown behind the whole scene.
    """
    if mask.any() and float(depth[mask].max()) >= VISER_MAX_DEPTH * 0.99:
        return None
    out = np.where(mask, depth, VISER_MAX_DEPTH).astype(np.float32)
    return out


class RenderBudget:
    """A token bucket of render seconds shared by every client's render thread, served in turn.

    Tokens accrue at ``duty`` render-seconds per second up to ``burst``. A render may start
    while the bucket is positive and no other client has been waiting longer; it reserves its
    expected cost up front (so that threads waking together cannot all start on one token) and
    settles the difference afterwards. Over any long window the renders of all clients
    together take at most ``duty`` of the time plus one burst, and clients are served first
    come, first served, so none starves (a waiting client that stops asking for ``patience``
    seconds loses its place).

    ``clock`` (seconds, ``time.monotonic``) decides when tokens accrue and patience runs out; a
    test passes a fake one to check the decisions without waiting.
    """

    def __init__(self, duty: float = 0.3, burst: float = 0.6, patience: float = 0.6,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (0 < duty <= 1) or burst <= 0:
            raise ValueError(f"RenderBudget needs 0 < duty <= 1 and burst > 0, got {duty}, {burst}")
        self.duty, self.burst, self.patience = float(duty), float(burst), float(patience)
        self.clock = clock
        self._tokens = self.burst
        self._t = clock()
        self._lock = threading.Lock()
        self._queue: dict[object, float] = {}  # waiting client -> last time it asked (insertion order = turn)
        self.spent = 0.0  # render seconds charged so far (statistics)

    def _refill(self, now: float) -> None:
        self._tokens = min(self.burst, self._tokens + (now - self._t) * self.duty)
        self._t = now

    def acquire(self, estimate: float, who: object = None) -> float:
        """0.0 (and ``estimate`` reserved) if ``who`` may render now; else seconds to wait."""
        with self._lock:
            now = self.clock()
            self._refill(now)
            for k in [k for k, t in self._queue.items() if now - t > self.patience]:
                del self._queue[k]  # gave up waiting (camera went still and its view was shown)
            first = next(iter(self._queue), who)
            if self._tokens > 0 and first is who:
                self._queue.pop(who, None)
                self._tokens -= estimate
                return 0.0
            self._queue[who] = now
            if self._tokens > 0:  # tokens there, but another client's turn: look again soon
                return 0.01
            return -self._tokens / self.duty + 1e-3

    def settle(self, estimate: float, actual: float) -> None:
        """Charge the render's real cost instead of its reservation."""
        with self._lock:
            self._refill(self.clock())
            self._tokens -= actual - estimate
            self.spent += actual


class ClientRenderer:
    """Renders one client's camera in a daemon thread.

    Args:
        client: a viser ``ClientHandle`` (or anything with ``.camera`` and
            ``.scene.set_background_image``).
        render_fn: ``(camera, mode) -> {"image", "mask", "depth"}``, thread-safe; when it takes a
            ``priority`` keyword, the first still view after a camera move is asked with
            ``priority=True`` (the studio then holds training back for it).
        mode_fn: returns the current GUI render mode label (a key of ``RENDER_MODES``).
        model_version_fn: returns a value that changes whenever the model changes.
        options: resolutions and delays.
        budget: the :class:`RenderBudget` shared with the other clients' renderers (None: this
            renderer is bounded by its own ``max_moving_duty`` only).
        clock: seconds (``time.perf_counter``): when the camera moved, how long it has been
            still, when a view was shown and what a render cost, so every decision on time
            (still delay, frame rate, duty cycles) reads it; a test passes a fake one. The
            thread's own waits stay real: they are only how often it looks again.
    """

    def __init__(
        self,
        client,
        render_fn: Callable[[Cameras, str], dict],
        mode_fn: Callable[[], str],
        model_version_fn: Callable[[], object] = lambda: 0,
        options: RenderOptions | None = None,
        budget: RenderBudget | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.client = client
        self.clock = clock
        self.budget = budget
        self.render_fn = render_fn
        self.mode_fn = mode_fn
        self.model_version_fn = model_version_fn
        self.options = options or RenderOptions()
        try:
            self._takes_priority = "priority" in inspect.signature(render_fn).parameters
        except (TypeError, ValueError):
            self._takes_priority = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._cam_version = 0
        self._last_move = 0.0
        # what was last shown
        self._shown_cam = -1
        self._shown_full_cam = -1
        self._shown_mode: str | None = None
        self._shown_model: object = None
        self._shown_time = 0.0
        self._background_set = False
        # statistics (read by tests and benchmarks)
        self.rendered = 0
        self.rendered_full = 0
        self.rendered_low = 0
        self.last_render_seconds = 0.0
        self.last_full_seconds = 0.0  # of the last still (full-resolution) view
        self._last_low_seconds = 0.0
        self.last_latency_seconds = 0.0
        """Seconds from the camera's last update to the full-resolution image being sent."""
        self.render_seconds: list[float] = []
        self.log: list[tuple[float, int, int, bool]] = []  # (time, width, height, full) of the last renders
        self.errors: list[str] = []
        self.ticks = 0
        """Times the thread looked at what to show (woken, or its wait ran out)."""
        self.budget_waits = 0
        """Times a render was put off because the shared budget was empty."""
        self._last_cost = 0.0
        self._budget_wait = 0.0
        self._thread = threading.Thread(target=self._run, name=f"render-client-{getattr(client, 'client_id', '?')}", daemon=True)
        client.camera.on_update(self._on_camera_update)

    # ------------------------------------------------------------------ signalling only
    def _on_camera_update(self, _camera) -> None:
        self._cam_version += 1
        self._last_move = self.clock()
        self._wake.set()

    def notify(self) -> None:
        """Wake the thread (render mode or model changed)."""
        self._wake.set()

    def invalidate(self) -> None:
        """Render the still view again (e.g. its resolution changed)."""
        self._shown_full_cam = -1
        self._wake.set()

    def start(self) -> "ClientRenderer":
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def tick(self) -> float:
        """Look once at what to show and render it if due, as the thread does each time it wakes
        (for a caller that drives an unstarted renderer on a fake ``clock``); returns the seconds
        after which the thread would look again."""
        out = self._tick(self.options)
        self.ticks += 1
        return out

    @property
    def settled(self) -> bool:
        """The full-resolution view of the current camera, render mode and model is shown: the
        thread has nothing left to render until one of them changes."""
        return (self._shown_full_cam == self._cam_version and self._shown_mode == self.mode_fn()
                and self._shown_model == self.model_version_fn())

    # ------------------------------------------------------------------ the loop
    def _run(self) -> None:
        opt = self.options
        if opt.torch_threads > 0:
            import torch

            torch.set_num_threads(opt.torch_threads)  # per calling thread (OpenMP ICV)
        timeout = 0.25
        while not self._stop.is_set():
            self._wake.wait(timeout=timeout)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                timeout = self._tick(opt)
            except Exception as e:  # noqa: BLE001 - a render error must not kill the thread
                self.errors.append(f"{type(e).__name__}: {e}")
                timeout = 0.5
            self.ticks += 1

    def _tick(self, opt: RenderOptions) -> float:
        """Render if needed; returns the seconds after which to look again without a wake-up."""
        label = self.mode_fn()
        mode = RENDER_MODES.get(label, "shaded")
        if mode is None:
            if self._background_set:
                self.client.scene.set_background_image(None)
                self._background_set = False
            self._shown_mode = label
            return 0.25
        try:
            self.client.camera.wxyz  # noqa: B018 - raises until the client sent its camera
        except AssertionError:
            return 0.1
        now = self.clock()
        cam = self._cam_version
        still_for = now - self._last_move
        if still_for < opt.still_delay:
            # moving: a low-resolution view when the camera changed, at a bounded rate
            if cam != self._shown_cam or label != self._shown_mode:
                gap = max(1.0 / opt.max_moving_fps, self._last_low_seconds * (1.0 / opt.max_moving_duty - 1.0))
                wait = self._shown_time + gap - now
                if wait > 0:
                    return min(wait, max(0.01, opt.still_delay - still_for))
                if not self._show(opt.moving_resolution, label, mode, full=False):
                    return min(self._budget_wait, 0.25)
            return max(0.01, opt.still_delay - (self.clock() - self._last_move))
        model = self.model_version_fn()
        stale_model = model != self._shown_model and now - self._shown_time >= self._refresh_gap()
        if cam != self._shown_full_cam or label != self._shown_mode or stale_model:
            # someone waits for this view unless it only refreshes a changed model
            if not self._show(opt.still_resolution, label, mode, full=True, priority=cam != self._shown_full_cam):
                return min(self._budget_wait, 0.25)
        if self.model_version_fn() != self._shown_model:
            return max(0.01, self._refresh_gap() - (self.clock() - self._shown_time))
        return 0.25

    def _refresh_gap(self) -> float:
        """Seconds between live refreshes of the still view (``refresh_seconds``, ``refresh_duty``)."""
        opt = self.options
        duty = min(max(opt.refresh_duty, 1e-3), 1.0)
        return max(opt.refresh_seconds, self.last_full_seconds * (1.0 / duty - 1.0))

    def _show(self, long_side: int, label: str, mode: str, full: bool, priority: bool = False) -> bool:
        """Render and send one view; False when the shared budget says not yet."""
        estimate = 0.0
        if self.budget is not None:
            estimate = self.last_render_seconds if full else self._last_low_seconds
            estimate = estimate or 0.05
            wait = self.budget.acquire(estimate, self)
            if wait > 0:
                self.budget_waits += 1
                self._budget_wait = max(0.005, wait)
                return False
        try:
            self._render_and_send(long_side, label, mode, full, priority)
        finally:
            if self.budget is not None:
                self.budget.settle(estimate, self._last_cost)
        return True

    def _render_and_send(self, long_side: int, label: str, mode: str, full: bool, priority: bool) -> None:
        self._last_cost = 0.0
        cam_version = self._cam_version
        camera_state = self.client.camera
        cam = camera_from_viser(camera_state.wxyz, camera_state.position, camera_state.fov, camera_state.aspect, long_side)
        model = self.model_version_fn()
        t0 = self.clock()
        try:
            out = self.render_fn(cam, mode, priority=True) if priority and self._takes_priority else self.render_fn(cam, mode)
        finally:
            self._last_cost = self.clock() - t0
        img = (np.clip(out["image"], 0, 1) * 255).astype(np.uint8)
        depth = background_depth(out["depth"], out["mask"])
        if self._stop.is_set():  # the client left while we rendered
            return
        self.client.scene.set_background_image(img, format="jpeg", jpeg_quality=self.options.jpeg_quality, depth=depth)
        dt = self.clock() - t0
        self._background_set = True
        self.rendered += 1
        self.last_render_seconds = dt
        if full:
            self.last_full_seconds = dt
        self.render_seconds.append(dt)
        del self.render_seconds[:-200]
        self._shown_cam = cam_version
        self._shown_mode = label
        self._shown_model = model
        self._shown_time = self.clock()
        self.log.append((self._shown_time, cam.width, cam.height, full))
        del self.log[:-100]
        if full:
            self.rendered_full += 1
            self._shown_full_cam = cam_version
            self.last_latency_seconds = self._shown_time - self._last_move if self._last_move else dt
        else:
            self.rendered_low += 1
            self._last_low_seconds = dt
