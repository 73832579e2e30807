"""The one training loop. ``reconstruct``, the studio's runner thread, the batch tasks and the
benchmarks all drive a session through a :class:`Trainer`.

A run goes through phases: **training** (``session.step()`` up to
``state.iterations``, remeshing inside the session's schedule), the **polish** (the
mesh method's shader fitted on the frozen final mesh, ``session.polish_step()``), the
**texture** (``config.texture``: the final mesh's UV atlas and base-colour texture, baked and
fitted to the training views, :class:`~studio.texture.stage.TextureStage`; written as
``mesh.glb`` and ``mesh.obj``), then **done**, when the final run folder is written. :meth:`Trainer.advance` does one unit of work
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

import torch

from studio.runfolder import RunFolder, RunInfo

Phase = Literal["training", "polish", "texture", "done"]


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
        self.texture = None  # the TextureStage of the current state, once started
        self._texture_key: tuple | None = None
        self._textured_files: tuple | None = None  # (the textured tuple, its encoded files)
        self.textured: tuple | None = None
        """(TexturedMesh, Appearance) of the current state once the texture stage finished."""
        self.on_texture: Callable[[int, int], None] | None = None
        """Called with (units done, units in all) after each unit of the texture stage."""

    # ------------------------------------------------------------------ state
    @property
    def phase(self) -> Phase:
        """What the next :meth:`advance` does (read under the session lock for a stable answer)."""
        s = self.session
        if s.iteration < s.state.iterations:
            return "training"
        if s.polish_pending:
            return "polish"
        if self._texture_wanted() and (self.textured is None or self._texture_key != self._done_key()):
            return "texture"
        return "done"

    def _texture_wanted(self) -> bool:
        tc = getattr(self.session.config, "texture", None)
        return bool(tc is not None and tc.enabled and getattr(self.session, "method", "mesh") == "mesh")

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
        if s.iteration >= s.state.iterations:
            return  # the polish or the final write follows
        snapshot = bool(p.snapshot_every) and s.iteration % p.snapshot_every == 0
        overdue = p.seconds > 0 and self.clock() - self._last_write >= p.seconds and (self._ready is None or self._ready())
        if snapshot and self.folder is not None:
            V, F = s.mesh_world()
            self.folder.write_snapshot(s.iteration, V, F)
        if snapshot or overdue or getattr(result, "remeshed", False):
            self.write(checkpoint=True)

    # ------------------------------------------------------------------ driving
    def _texture_unit(self) -> None:
        """One unit of the texture stage. The stage is made under the session lock (it copies
        the final mesh); its units run without it (they read only that copy)."""
        from studio.texture.stage import TextureStage

        s = self.session
        key = self._done_key()
        if self.texture is None or self._texture_key != key:
            with s.lock:
                self.write(checkpoint=True)  # the polished result is safe before the texture starts
                V, F = s.mesh_world()
                light = getattr(s, "light_dirs", None)
                dev = s.images.device  # the session's device: the stage runs where the training ran
                self.texture = TextureStage(s.config.texture, torch.as_tensor(V, device=dev), torch.as_tensor(F, device=dev).long(),
                                            s.images, s.masks, _training_cameras_world(s), light, seed=s.config.seed)
                self._texture_key, self.textured = key, None
                s.log(f"texturing the final mesh ({len(F):,} faces): atlas, bake, then {s.config.texture.steps} fit steps")
        stage = self.texture
        try:
            stage.step()
        except Exception as e:  # noqa: BLE001 - a failed texture loses the texture only
            s.log(f"texture stage failed: {type(e).__name__}: {e}; the run keeps its neural appearance only")
            self.textured = (None, None)
            return
        if self.on_texture is not None:
            self.on_texture(stage.done, stage.total)
        if stage.finished:
            self.textured = stage.result()
            took = ", ".join(f"{k} {v:.1f} s" for k, v in stage.seconds.items())
            s.log(f"texture: {stage.info.get('size')}^2 texels, {stage.info.get('charts')} charts ({took})")
            self.write_textured()

    def textured_files(self) -> dict[str, bytes] | None:
        """The textured mesh's files (``studio.texture.export.textured_files``), encoded once per
        texture (the run folder, "Save run" and the studio's view share them); None without one."""
        if self.textured is None or self.textured[0] is None:
            return None
        if self._textured_files is None or self._textured_files[0] is not self.textured:
            from studio.texture.export import textured_files

            self._textured_files = (self.textured, textured_files(*self.textured))
        return self._textured_files[1]

    def write_textured(self, folder: RunFolder | None = None) -> None:
        """The textured mesh's files into ``folder`` (default: the run's), when there is one."""
        folder = folder if folder is not None else self.folder
        files = self.textured_files()
        if folder is not None and files is not None:
            folder.write_textured(files)

    def advance(self) -> Phase:
        """One unit of work: under the session lock a training step (and the checkpoint it is
        due), a polish step (the first one after writing the unpolished result), or, when all
        are done, the final write (once per state); a unit of the texture stage (which takes
        the lock only to copy the mesh). Returns the phase whose work it did."""
        s = self.session
        if self.phase == "texture":
            self._texture_unit()
            return "texture"
        with s.lock:
            phase = self.phase
            if phase == "texture":
                return phase  # became due meanwhile: the next call runs it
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
                while s.iteration < min(iterations, s.state.iterations):
                    self.advance()
                return
            while not self.finished:
                self.advance()
        except KeyboardInterrupt:
            phase = self.phase
            if phase == "training":
                self.write(checkpoint=True)  # resumable at once (a field's mesh would take seconds more)
            raise TrainingInterrupted(phase if phase in ("polish", "texture") else "training", s.iteration) from None


def _training_cameras_world(session):
    """The world-unit cameras the texture is baked with: the session's corrected ones where it
    refines its cameras (``ReconstructionSession.training_cameras_world``), else as given."""
    fn = getattr(session, "training_cameras_world", None)
    return fn() if callable(fn) else session.cameras_world
