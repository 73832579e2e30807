"""The studio's training runner: one session driven by background threads, with no viser (and
no GUI) anywhere in it. The browser view (``studio/ui/server.py``) and the tests drive it
through its methods.

The session is either method's -- a :class:`~studio.nds.session.ReconstructionSession` or a
:class:`~studio.nerf.session.NerfSession` -- and the runner treats both alike; what differs
(how the view's mesh is made and how often, what a render snapshot copies, reset, steering,
the run-folder writer) is the session's :class:`~studio.ui.methods.Method`, ``runner.method``.

Threading contract
------------------
Shared state and who guards it:

- **the model** (mesh, shader or field, optimizers, loss weights, learning rates, schedule):
  the session's own ``session.lock`` (re-entrant); ``runner.method`` takes it too. The training thread holds it for one step at a
  time and releases it between steps, so callers get it within a step.
- **the run state** (``state``, ``started``, ``resets``, the last evaluated iteration, the
  held-out history): ``Runner._cv``, one condition. These change only inside the runner's
  methods, always under ``_cv``; readers get a consistent value through the properties.
- **what the view shows**: :class:`Published`, an immutable record (iteration, topology, the
  world-unit mesh, times) replaced as a whole under ``_cv`` and never modified; the view waits
  for a new one with :meth:`Runner.wait_published`. The mesh method publishes at ``mesh_hz``;
  a radiance field's mesh (marching cubes, seconds) every ``mesh_every`` iterations, at
  completion and after :meth:`Runner.request_mesh`, always in the training thread.
- **render snapshots** (:meth:`Runner.render_snapshot`): a pooled copy of the network (shader
  or field, ``method.module()``) and what renders with it, under ``_snap_lock``; a render
  never holds ``session.lock``.

Lock order: ``session.lock`` before ``_cv`` and before ``_snap_lock``; a thread holding
``_cv`` never waits for ``session.lock``.

Threads: *train* (steps while the state is "training", then the shader polish and the texture
stage (``studio.trainer.Trainer``: one unit a turn; the texture's units without the session
lock), then "completed"; while paused it extracts a requested mesh), *eval* (scores the held-out views every ``eval_every`` iterations
from a snapshot). Callers (GUI callbacks on viser's thread pool, tests) use the public
methods from any thread. Notices for people ("training stopped: ...") go to ``on_notice``.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import threading
import time
import traceback
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch

from studio.cameras import Cameras
from studio.data import Dataset
from studio.runfolder import RunFolder, RunInfo, load_session_state
from studio.trainer import CheckpointPolicy, Trainer
from studio.ui.methods import Method, method_for
from studio.ui.runner_options import RunnerOptions, lower_priority, training_threads
from studio.ui.runstats import DutyCycle, StepRate, TimingWindow, eval_views, mean_scores

State = Literal["training", "paused", "completed"]


@dataclasses.dataclass(frozen=True)
class Published:
    """The mesh the view shows: replaced as a whole, never changed."""

    version: int
    """+1 with every publication."""
    iteration: int
    topology: int
    """``method.topology()``: a new face list (send the whole mesh) when it changes."""
    vertices: np.ndarray  # [V, 3] float32, world units
    faces: np.ndarray  # [F, 3] int32
    time: float
    """``perf_counter`` of the publication."""
    oldest: float
    """End of the oldest step this mesh shows that no earlier publication showed (lag)."""


class Runner:
    """Trains a session in a background thread; see the module doc for the threading contract.

    Args:
        session: the optimization to run (either method's session).
        dataset: its views (``dataset.heldout`` for the held-out metrics).
        options: publication and evaluation rates.
        info: where the views came from (written into saved run folders).
        on_notice: ``(title, body, color)`` for things a person should see (a training error,
            completion); called from the runner's threads.
        autosave_dir: checkpoint the run into this folder while training (see
            ``RunnerOptions.checkpoint_seconds``), as ``reconstruct`` does; None: only on request.
        method: the session's :class:`~studio.ui.methods.Method` (default ``method_for(session)``).
    """

    def __init__(
        self,
        session,
        dataset: Dataset,
        options: RunnerOptions | None = None,
        info: RunInfo | None = None,
        on_notice: Callable[[str, str, str | None], None] | None = None,
        autosave_dir: str | Path | None = None,
        method: Method | None = None,
    ) -> None:
        self.session = session
        self.dataset = dataset
        self.options = options or RunnerOptions()
        self.method = method if method is not None else method_for(session, self.options)
        if self.method.options is None:
            self.method.options = self.options
        self.info = info if info is not None else RunInfo()
        self.on_notice = on_notice
        self.autosave_dir = Path(autosave_dir) if autosave_dir is not None else None
        # the one training loop (studio.trainer), stepped a unit at a time by the train thread
        self.trainer = Trainer(session, RunFolder(self.autosave_dir) if self.autosave_dir is not None else None, self.info,
                               CheckpointPolicy(snapshot_every=0, seconds=self.options.checkpoint_seconds),
                               writer=self._autosave if self.autosave_dir is not None else None,
                               checkpoint_ready=self.method.mesh_current)
        self.errors: list[str] = []
        self._cv = threading.Condition()
        self._state: State = "training" if self.options.autostart else "paused"
        self._started = self.options.autostart
        self._resets = 0
        self._last_eval_iteration = -1
        self._eval_pace = DutyCycle()  # eval_duty
        self._eval_history: dict[str, list[float]] = {"iteration": [], "iou": [], "psnr": [], "ssim": []}
        self._published: Published | None = None
        self._stop = threading.Event()
        self._eval_wanted = threading.Event()
        self._mesh_wanted = False
        self.threads: list[threading.Thread] = []
        self._torch_threads = torch.get_num_threads()
        self.steps_done = 0
        self._rate = StepRate()
        self._unpushed_since: float | None = None  # end of the oldest step not published yet
        self._last_publish = 0.0
        # render snapshots
        self._snap: tuple[tuple, float, object] | None = None  # (model_version, time, snapshot)
        self._snap_buf: dict | None = None  # the pooled network of the published snapshot
        self._model_pool: list[dict] = []  # {"module": shader or field copy, "users": renders using it}
        self._snap_lock = threading.Lock()
        self._snapshot_wanted = False
        self._priority_renders = 0
        self._priority_cv = threading.Condition()
        self._timing = TimingWindow()
        with session.lock:
            self._publish(time.perf_counter())

    # ================================================================== life cycle
    def start(self) -> "Runner":
        """Start the training and eval threads (training runs at once with ``autostart``)."""
        self.method.start()
        # from this thread's count (render threads set their own); RunnerOptions.train_threads
        self._torch_threads = training_threads(self.options.train_threads, torch.get_num_threads())
        if self.session.device.type == "cpu":
            self.session.log(f"studio: training with {self._torch_threads} of {torch.get_num_threads()} threads "
                             f"(train_threads={self.options.train_threads}; 0 leaves one core to the view)")
        for name, fn in (("train", self._train_loop), ("eval", self._eval_loop)):
            t = threading.Thread(target=self._guard(fn), name=f"studio-{name}", daemon=True)
            t.start()
            self.threads.append(t)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        self._eval_wanted.set()
        for t in self.threads:
            t.join(timeout=timeout)

    def _guard(self, fn):
        def run():
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - report, never die silently
                self.errors.append(f"{fn.__name__}: {type(e).__name__}: {e}\n{traceback.format_exc()}")
                self.session.log(f"studio thread {fn.__name__} failed: {type(e).__name__}: {e}")

        return run

    def _notice(self, title: str, body: str, color: str | None = None) -> None:
        if self.on_notice is not None:
            self.on_notice(title, body, color)

    # ================================================================== run state
    @property
    def state(self) -> State:
        return self._state

    @property
    def started(self) -> bool:
        """Whether training ever ran (the run button says "Start" before, "Resume" after)."""
        return self._started

    @property
    def resets(self) -> int:
        return self._resets

    @property
    def eval_history(self) -> dict[str, list[float]]:
        """A copy of the held-out scores: {"iteration", "iou", "psnr", "ssim"} lists of equal length."""
        with self._cv:
            return {k: list(v) for k, v in self._eval_history.items()}

    def _set_state(self, state: State) -> None:
        with self._cv:
            self._state = state
            if state == "training":
                self._started = True
            self._cv.notify_all()

    def pause(self) -> None:
        with self._cv:
            if self._state == "training":
                self._set_state("paused")

    def resume(self) -> bool:
        """Train on; False (and "completed") when the iteration count is reached and nothing is
        left to polish."""
        s = self.session
        with s.lock:
            done = s.iteration >= s.state.iterations and not s.polish_pending
        if done:
            self._set_state("completed")
            self._notice("Training is complete", f"Reached {s.iteration} iterations; raise the iteration count to go on.")
            return False
        self._set_state("training")
        return True

    def toggle(self) -> None:
        """Start / pause / resume (the run button)."""
        if self._state == "training":
            self.pause()
        else:
            self.resume()

    def step_once(self) -> None:
        """Pause, then run exactly one iteration."""
        self.pause()
        s = self.session
        with s.lock:
            if self.trainer.phase == "training":
                self.trainer.advance()
                self._after_step(force_publish=True)

    def reset(self) -> None:
        """Back to the initial mesh and a fresh shader (a field: its initial state); held-out
        metrics cleared."""
        with self.session.lock:
            self.method.reset()
            with self._cv:
                self._resets += 1
                for v in self._eval_history.values():
                    v.clear()
                self._last_eval_iteration = -1
                self._eval_pace.reset()
                if self._state == "completed":
                    self._state = "paused"
            self._publish(time.perf_counter())

    def remesh_now(self) -> bool:
        with self.session.lock:
            ok = self.method.remesh()
            if ok:
                self._publish(time.perf_counter())
        return ok

    def request_mesh(self) -> None:
        """Have the training thread publish the current mesh soon (a radiance field's marching
        cubes: seconds, so never in the caller's thread)."""
        with self._cv:
            self._mesh_wanted = True
            self._cv.notify_all()

    # ------------------------------------------------------------------ settings
    def set_iterations(self, n: int) -> None:
        s = self.session
        with s.lock:
            s.set_schedule(iterations=int(n))
            reopen = s.iteration < s.state.iterations
        with self._cv:
            if self._state == "completed" and reopen:
                self._state = "paused"

    def set_weight(self, key: str, value: float) -> None:
        self.method.set_weight(key, value)

    def set_lr(self, **rates: float | None) -> None:
        """Mesh: ``vertices=``, ``shader=``; radiance field: ``lr=``, ``lr_final=``."""
        self.method.set_lr(**rates)

    def set_remesh(self, schedule: tuple[int, ...] | None = None, edge_length_factor: float | None = None) -> None:
        self.method.set_remesh(schedule, edge_length_factor)

    def set_mesh_every(self, n: int) -> None:
        self.options.mesh_every = max(0, int(n))

    def set_eval_every(self, n: int) -> None:
        self.options.eval_every = int(n)

    # ------------------------------------------------------------------ run folders
    def save_run(self, out_dir: str | Path) -> Path:
        """Write the current state as a run folder (the writer ``reconstruct`` uses)."""
        out = self.method.save(out_dir, self.info)
        self.trainer.write_textured(RunFolder(out_dir))  # the textured mesh, when the run has one
        return out

    def resume_from(self, folder: str | Path) -> int:
        """Load ``session.pt`` of a run folder into the session; returns its iteration."""
        state = load_session_state(folder, self.session.device)
        with self.session.lock:
            self.method.load_state(state)
            self._publish(time.perf_counter())
            return int(self.session.iteration)

    # ================================================================== training thread
    def _train_loop(self) -> None:
        s = self.session
        # torch's thread count is per thread and new threads inherit the last one set anywhere
        # (a render thread sets 1): train with the count start() chose (train_threads).
        torch.set_num_threads(self._torch_threads)
        while not self._stop.is_set():
            with self._cv:
                idle = self._state != "training"
                if idle and not self._mesh_wanted:
                    self._cv.wait(timeout=0.25)
                    continue
            if idle:  # a requested mesh, extracted here rather than in a GUI callback
                with s.lock:
                    self._publish(time.perf_counter())
                continue
            if self._priority_renders and self._unpushed_since is not None:
                with s.lock:  # about to wait: show the last steps' mesh first (where that is cheap)
                    if self.method.publish_due(self._published, time.perf_counter(), True):
                        self._publish(time.perf_counter())
            with self._priority_cv:  # a person waits for a still view: let it have the CPU
                self._priority_cv.wait_for(lambda: self._priority_renders == 0, timeout=self.options.priority_wait)
            if self.trainer.phase == "texture":  # its units take the session lock only to copy the mesh
                try:
                    self.trainer.advance()
                except Exception as e:  # noqa: BLE001 - show the error, keep the studio alive
                    self._set_state("paused")
                    self.errors.append(f"texture: {type(e).__name__}: {e}")
                    self._notice("Texture stopped", f"{type(e).__name__}: {e}", "red")
                continue
            with s.lock:
                if self._state != "training":  # paused while we waited for the lock
                    continue
                phase = self.trainer.phase
                try:
                    self.trainer.advance()  # a step, a polish step, or the final write
                except Exception as e:  # noqa: BLE001 - show the error, keep the studio alive
                    self._set_state("paused")
                    msg = f"iteration {s.iteration}: {type(e).__name__}: {e}"
                    s.log(msg)
                    self.errors.append(msg)
                    self._notice("Training stopped", msg, "red")
                    continue
                if phase == "training":
                    self._after_step()
                elif phase == "polish":
                    self._after_polish_step()
                elif phase == "done":
                    self._complete()
            # Let GUI callbacks, snapshots and the eval thread take the lock between steps: a lock
            # released and re-acquired at once by the same thread is rarely handed over. Only when
            # one waits (a sleep after every step was ~5 % of the training time; studio.locks).
            if s.lock.waiting:
                time.sleep(0.002)

    def _after_polish_step(self) -> None:
        """After a polish step (lock held): novel views follow the polish; its end is scored."""
        s = self.session
        if self._snapshot_wanted:
            self._take_snapshot()
        if not s.polish_pending and self.dataset.heldout is not None and self.options.eval_every:
            with self._cv:
                self._last_eval_iteration = -1  # score the polished shader once more
            self._eval_wanted.set()

    def _complete(self) -> None:
        """After the final write (lock held): the final mesh shown, then the state says so (so
        whoever sees "completed" finds the folder written)."""
        s = self.session
        if self._published.iteration != s.iteration:
            self._publish(time.perf_counter())  # the final mesh (a field's: extracted once)
        self._set_state("completed")
        s.log(f"training complete at iteration {s.iteration}")

    def _after_step(self, force_publish: bool = False) -> None:
        """Bookkeeping after a step (lock held): it/s, mesh and snapshot publishing, eval."""
        s = self.session
        now = time.perf_counter()
        self.steps_done += 1
        self._rate.tick(now)
        if self._unpushed_since is None:
            self._unpushed_since = now
        if self._mesh_wanted or self.method.publish_due(self._published, now, force_publish):
            self._publish(now)
        if self._snapshot_wanted:
            self._take_snapshot()
        if self._eval_owed(s.iteration):
            self._eval_wanted.set()

    def _autosave(self, checkpoint: bool) -> None:
        """The trainer's writer (session lock held): the run folder into ``autosave_dir`` with
        the method's writer; a failed write (a full disk) is said, and training goes on."""
        try:
            self.method.save(self.autosave_dir, self.info)
        except OSError as e:
            msg = f"autosave to {self.autosave_dir} failed: {e}"
            self.session.log(msg)
            self._notice("Autosave failed", msg, "red")

    # ================================================================== publication
    def _publish(self, now: float) -> None:
        """Publish the current world-unit mesh for the view (session lock held)."""
        s = self.session
        V, F = self.method.mesh_world()
        with self._cv:
            version = self._published.version + 1 if self._published is not None else 1
            oldest = self._unpushed_since if self._unpushed_since is not None else now
            self._published = Published(version, s.iteration, self.method.topology(), V, F, now, oldest)
            self._unpushed_since = None
            self._mesh_wanted = False
            self._last_publish = now
            self._cv.notify_all()

    @property
    def published(self) -> Published:
        """The latest published mesh."""
        with self._cv:
            return self._published

    def wait_published(self, after_version: int, timeout: float) -> Published:
        """The first publication newer than ``after_version``, or the latest one after ``timeout``.

        While not training nobody steps; a session changed directly by a caller (a test, a
        resume) is published here, so the view never shows a stale mesh for long.
        """
        with self._cv:
            self._cv.wait_for(lambda: self._published.version > after_version or self._stop.is_set(), timeout=timeout)
            pub, state = self._published, self._state
        if state != "training" and self.method.stale(pub):
            with self.session.lock:
                self._publish(time.perf_counter())
            pub = self.published
        return pub

    # ================================================================== snapshots for renders
    def model_version(self) -> tuple:
        """Changes whenever what a render shows may have changed (reset, step, remesh)."""
        return (self._resets, self.session.iteration, self.method.topology())

    def _take_snapshot(self) -> None:
        """Publish a snapshot of the current model (takes the lock: cheap between steps).

        The network (``method.module()``: the shader, or the field) is copied into a pooled
        module that no render is using (a fresh deep copy only when all are busy), so publishing
        costs a parameter copy, not a module deepcopy.
        """
        s = self.session
        with s.lock:
            live = self.method.module()
            with self._snap_lock:
                buf = next((b for b in self._model_pool if b["users"] == 0 and b is not self._snap_buf), None)
                if buf is not None:
                    buf["users"] = 1  # reserved for writing: readers only take the published one
            if buf is None:
                buf = {"module": copy.deepcopy(live).eval(), "users": 1}
                with self._snap_lock:
                    self._model_pool.append(buf)
            else:
                with torch.no_grad():
                    for dst, src in zip(buf["module"].state_dict().values(), live.state_dict().values()):
                        dst.copy_(src)
            snap = self.method.snapshot(buf["module"])
            key = self.model_version()
        with self._snap_lock:
            self._snap = (key, time.monotonic(), snap)
            self._snap_buf = buf
            buf["users"] -= 1
            self._snapshot_wanted = False

    @contextlib.contextmanager
    def render_snapshot(self):
        """A recent render snapshot (``RenderSnapshot`` or ``FieldSnapshot``) to render from,
        without waiting for the step in progress.

        While training runs, a snapshot up to ``max_snapshot_age`` seconds old is reused and a
        newer one is requested from the training thread (which publishes it between steps).
        When paused (or after a reset) a current one is taken at once.
        """
        with self._snap_lock:
            cached = self._snap
        version = self.model_version()
        fresh = cached is not None and (cached[0] == version or (self._state == "training" and cached[0][0] == self._resets))
        if cached is not None and fresh and cached[0] != version:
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

    def render_view(self, camera: Cameras, mode: str, priority: bool = False, light_dir: torch.Tensor | None = None) -> dict:
        """One world-unit camera in a ``RenderSnapshot.render`` mode.

        A ``priority`` render (the still view right after the camera stops: a person waits for
        it) holds the next training step back until it is done. It does not wait for the step in
        flight: that wait (half a step on average) cost more than sharing the cores saved.
        """
        if priority:
            with self._priority_cv:
                self._priority_renders += 1
        try:
            with self.render_snapshot() as snap:
                return snap.render(camera, mode, light_dir=light_dir)
        finally:
            if priority:
                with self._priority_cv:
                    self._priority_renders -= 1
                    self._priority_cv.notify_all()

    # ================================================================== eval thread
    def _eval_loop(self) -> None:
        held = self.dataset.heldout
        if held is None:
            return
        torch.set_num_threads(1)  # background work: leave the cores to training and the views
        lower_priority(self.options.eval_nice)
        views = self.eval_views()
        while not self._stop.is_set():
            self._eval_wanted.wait(timeout=1.0)
            self._eval_wanted.clear()
            if self._stop.is_set():
                break
            if self._eval_owed(self.session.iteration):
                self.evaluate_heldout(views)

    def _eval_owed(self, it: int) -> bool:
        """Iteration ``it`` is in an ``eval_every`` block not scored yet and ``eval_duty`` allows a
        score now (the first, the one after a reset or the polish, and the last's: always)."""
        every, last = self.options.eval_every, self._last_eval_iteration
        if not every or self.dataset.heldout is None or it == 0 or it // every == last // every:
            return False
        return last < 0 or it >= self.session.state.iterations or self._eval_pace.ready()

    def eval_views(self) -> Dataset:
        """The held-out views at ``eval_resolution`` (their own lights kept)."""
        return eval_views(self.dataset.heldout, self.options.eval_resolution)

    def evaluate_heldout(self, views: Dataset | None = None) -> dict | None:
        """Mean mask IoU, PSNR and SSIM (in the true mask) over the held-out views at ``eval_resolution``
        (``runstats.mean_scores``, as ``evaluate`` scores); into ``eval_history`` unless a reset came between."""
        if self.dataset.heldout is None:
            return None
        views = views if views is not None else self.eval_views()
        with self.session.lock:
            snap = self.method.snapshot(copy.deepcopy(self.method.module()).eval())
            it, resets = self.session.iteration, self._resets
        with self._cv:
            self._last_eval_iteration = it
        t0 = time.monotonic()
        res = {"iteration": it, **mean_scores(snap, views)}
        self._eval_pace.record(t0, time.monotonic(), self.options.eval_duty)
        with self._cv:
            if resets == self._resets:
                for k, v in res.items():
                    self._eval_history[k].append(float(v))
        return res

    # ================================================================== statistics
    def iterations_per_second(self, window: float = 5.0) -> float:
        return self._rate.per_second(window)

    def timing_rows(self) -> list[dict]:
        """Profiler stages with their mean time over the last ``timing_window_seconds``."""
        return self._timing.rows(self.session.profiler.rows(), self.options.timing_window_seconds)
