"""The one training loop. ``reconstruct``, the studio's runner thread, the batch tasks and the
benchmarks all drive a session through a :class:`Trainer`.

A run goes through phases: **training** (``session.step()`` up to
``config.optim.iterations``, remeshing inside the session's schedule), the **polish** (the
mesh method's shader fitted on the frozen final mesh, ``session.polish_step()``), then
**done**, when the final run folder is written. :meth:`Trainer.advance` does one unit of work
(a step, a polish step, or the final write) so that a thread can interleave other work
between units (the studio publishes meshes and snapshots); :meth:`Trainer.run` loops it.

Checkpoints (the run folder with ``session.pt``, atomically, :class:`~studio.runfolder.RunFolder`)
follow one :class:`CheckpointPolicy`: after each remesh, every ``snapshot_every`` iterations
(with ``snapshots/mesh_NNNNN.ply``), whenever ``seconds`` of the trainer's clock passed since
the last write, before the polish (the unpolished result is kept), and at the end. The clock is
injected (``clock=``), so tests decide "overdue" without waiting.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Literal

from studio.runfolder import RunFolder, RunInfo

Phase = Literal["training", "polish", "done"]


class TrainingInterrupted(Exception):
    """Ctrl-C (or SIGTERM turned into it) during ``phase`` ("training" or "polish"); in
    training the run folder was saved first, in the polish it holds the result before it."""

    def __init__(self, phase: str, iteration: int) -> None:
        super().__init__(f"{phase} interrupted at iteration {iteration}")
        self.phase, self.iteration = phase, iteration


@dataclass(frozen=True)
class CheckpointPolicy:
    """When a training run writes its run folder besides the end."""

    snapshot_every: int = 500
    """Every N iterations: the run folder and ``snapshots/mesh_NNNNN.ply`` (0: never)."""
    seconds: float = 60.0
    """Also whenever this many seconds passed since the last write (0: never by time), so a
    killed run loses at most about this much work, however slow the machine."""


def write_run(session, folder: RunFolder, info: RunInfo, checkpoint: bool = False) -> None:
    """Write ``session`` (either method's) into ``folder``; a checkpoint of a radiance field
    skips its marching-cubes mesh (seconds), a final write makes it."""
    if getattr(session, "method", "mesh") == "nerf":
        from studio.nerf.run import save_nerf_run

        save_nerf_run(session, folder, info, mesh=not checkpoint)
    else:
        folder.write_mesh_run(session, info)


class Trainer:
    """Drives one session through training, the polish and the final write.

    Args:
        session: a :class:`~studio.method.Method` session (the mesh method's or the NeRF's).
        folder: the run folder to checkpoint into and write at the end (None: write nothing).
        info: where the training views came from (recorded in ``config.json``).
        policy: when to checkpoint besides the end.
        clock: seconds, monotonic (``time.monotonic``); the time-based checkpoints read it.
        on_step: called with each step's result (``StepResult`` / ``NerfStepResult``).
        on_polish: called with ``(polish step, loss)`` after each polish step.
        writer: ``writer(checkpoint: bool)`` writes the folder (default :func:`write_run`); the
            studio passes its own, which reuses the mesh it has published.
        checkpoint_ready: whether a checkpoint by time may be written now (default: always; the
            studio waits for a radiance field's mesh of the current iteration).
    """

    def __init__(self, session, folder: RunFolder | None = None, info: RunInfo | None = None,
                 policy: CheckpointPolicy = CheckpointPolicy(), clock: Callable[[], float] = time.monotonic,
                 on_step: Callable | None = None, on_polish: Callable[[int, float], None] | None = None,
                 writer: Callable[[bool], None] | None = None, checkpoint_ready: Callable[[], bool] | None = None) -> None:
        self.session = session
        self.folder = folder
        self.info = info if info is not None else RunInfo()
        self.policy = policy
        self.clock = clock
        self.on_step, self.on_polish = on_step, on_polish
        self._writer = writer
        self._ready = checkpoint_ready
        self._last_write = clock()
        self._polish_saved_at: int | None = None  # the iteration whose unpolished result was written
        self._final_at: tuple | None = None  # (iteration, polished_at) of the last final write
        self.writes = 0

    # ------------------------------------------------------------------ state
    @property
    def phase(self) -> Phase:
        """What the next :meth:`advance` does (read under the session lock for a stable answer)."""
        s = self.session
        if s.iteration < s.config.optim.iterations:
            return "training"
        if s.polish_pending:
            return "polish"
        return "done"

    @property
    def finished(self) -> bool:
        """Done, and the final run folder is written for the current state."""
        return self.phase == "done" and self._final_at == self._done_key()

    def _done_key(self) -> tuple:
        return (int(self.session.iteration), getattr(self.session, "polished_at", None))

    # ------------------------------------------------------------------ writing
    def write(self, checkpoint: bool) -> None:
        """Write the run folder now (no-op without one)."""
        if self.folder is None and self._writer is None:
            return
        if self._writer is not None:
            self._writer(checkpoint)
        else:
            write_run(self.session, self.folder, self.info, checkpoint=checkpoint)
        self._last_write = self.clock()
        self.writes += 1

    def _after_training_step(self, result) -> None:
        s, p = self.session, self.policy
        if s.iteration >= s.config.optim.iterations:
            return  # the polish or the final write follows
        snapshot = bool(p.snapshot_every) and s.iteration % p.snapshot_every == 0
        overdue = p.seconds > 0 and self.clock() - self._last_write >= p.seconds and (self._ready is None or self._ready())
        if snapshot and self.folder is not None:
            V, F = s.mesh_world()
            self.folder.write_snapshot(s.iteration, V, F)
        if snapshot or overdue or getattr(result, "remeshed", False):
            self.write(checkpoint=True)

    # ------------------------------------------------------------------ driving
    def advance(self) -> Phase:
        """One unit of work under the session lock: a training step (and the checkpoint it is
        due), a polish step (the first one after writing the unpolished result), or, when both
        are done, the final write (once per state). Returns the phase whose work it did."""
        s = self.session
        with s.lock:
            phase = self.phase
            if phase == "training":
                r = s.step()
                if self.on_step is not None:
                    self.on_step(r)
                self._after_training_step(r)
            elif phase == "polish":
                if self._polish_saved_at != s.iteration:
                    self.write(checkpoint=True)  # the result before the polish is safe first
                    self._polish_saved_at = s.iteration
                loss = s.polish_step()
                if self.on_polish is not None:
                    self.on_polish(int(s.polish_progress), loss)
            elif not self.finished:
                self.write(checkpoint=False)
                self._final_at = self._done_key()
        return phase

    def run(self, iterations: int | None = None) -> None:
        """Train, polish and write the folder; with ``iterations``, only train up to that
        iteration (no polish, no final write). Raises :class:`TrainingInterrupted` on
        KeyboardInterrupt, after a checkpoint when it came during training."""
        s = self.session
        try:
            if iterations is not None:
                while s.iteration < min(iterations, s.config.optim.iterations):
                    self.advance()
                return
            while not self.finished:
                self.advance()
        except KeyboardInterrupt:
            phase = self.phase
            if phase == "training":
                self.write(checkpoint=True)  # resumable at once (a field's mesh would take seconds more)
            raise TrainingInterrupted("polish" if phase == "polish" else "training", s.iteration) from None
