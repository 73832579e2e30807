"""One reconstruction into a run folder: the loop that ``reconstruct``, the batch tasks
(``studio batch``) and the benchmarks share.

:func:`train_to_folder` steps a session to its iteration count and polishes the shader,
checkpointing the run folder (``studio.runfolder``) after each remesh, every ``snapshot_every``
iterations and every ``checkpoint_seconds`` of wall time; :func:`fit_run` does a whole
:class:`RunSpec` -- load, configure, train, score (``metrics.json``) -- and returns its row.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from studio.nds.config import ReconConfig, preset, scale_iterations
from studio.overrides import apply_overrides
from studio.runfolder import RunInfo, load_session_state, save_mesh, save_run


class TrainingInterrupted(Exception):
    """Ctrl-C (or SIGTERM turned into it) during ``phase`` ("training" or "polish"); in
    training the run folder was saved first, in the polish it holds the result before it."""

    def __init__(self, phase: str, iteration: int) -> None:
        super().__init__(f"{phase} interrupted at iteration {iteration}")
        self.phase, self.iteration = phase, iteration


def build_config(preset_name: str = "default", iterations: int | None = None, sets: tuple[str, ...] | list[str] = (),
                 seed: int = 0, lighting: str = "auto", **init) -> ReconConfig:
    """A preset, its schedule scaled to ``iterations``, then the ``section.field=value``
    overrides. ``init`` may hold ``kind``, ``mesh``, ``hull_resolution`` (None: the preset's) and
    ``precision``. Raises ValueError naming a bad preset or assignment."""
    cfg = preset(preset_name)
    if iterations is not None:
        scale_iterations(cfg, iterations)
    if init.get("kind") is not None:
        cfg.init.kind = init["kind"]
    if init.get("mesh") is not None:
        cfg.init.mesh = Path(init["mesh"])
        cfg.init.kind = "mesh" if init.get("kind") is None else cfg.init.kind
    if init.get("hull_resolution") is not None:
        cfg.init.hull_resolution = init["hull_resolution"]
    if init.get("precision") is not None:
        cfg.optim.precision = init["precision"]
    cfg.seed = seed
    cfg.lighting = lighting
    try:
        apply_overrides(cfg, list(sets))
    except ValueError as e:
        raise ValueError(f"--set {e}") from None
    return cfg


def build_nerf_config(preset_name: str = "default", iterations: int | None = None, sets: tuple[str, ...] | list[str] = (),
                      seed: int = 0):
    """A NeRF preset (``studio.nerf``: default, fast), its iteration count, then the overrides."""
    from studio.nerf import NERF_PRESETS, nerf_preset

    if preset_name not in NERF_PRESETS:
        raise ValueError(f"--method nerf: preset {preset_name!r} is a mesh preset; NeRF presets: {', '.join(NERF_PRESETS)}")
    cfg = nerf_preset(preset_name)
    if iterations is not None:
        cfg.optim.iterations = int(iterations)
    if hasattr(cfg, "seed"):
        cfg.seed = seed
    try:
        apply_overrides(cfg, list(sets))
    except ValueError as e:
        raise ValueError(f"--set {e}") from None
    return cfg


def saver_of(session, checkpoint: bool = False) -> Callable:
    """The run-folder writer of a session: ``studio.runfolder.save_run`` for the mesh method,
    ``studio.nerf.save_nerf_run`` for a radiance field; with ``checkpoint`` the writer for
    checkpoints during training (a field's then skips its marching-cubes mesh, seconds each)."""
    from studio.nds.session import ReconstructionSession

    if isinstance(session, ReconstructionSession):
        return save_run
    from studio.nerf import save_nerf_run

    return functools.partial(save_nerf_run, mesh=False) if checkpoint else save_nerf_run


def train_to_folder(session, out: str | Path, info: RunInfo, snapshot_every: int = 500, checkpoint_seconds: float = 60.0,
                    on_step: Callable | None = None, on_polish: Callable[[int, float], None] | None = None) -> None:
    """Train ``session`` to ``config.optim.iterations``, polish its shader, and write the run folder.

    The folder (and ``session.pt``, atomically) is written after each remesh, every
    ``snapshot_every`` iterations (with ``snapshots/mesh_NNNNN.ply``), whenever
    ``checkpoint_seconds`` of wall time passed since the last write (0: never by time), before
    the polish and at the end; a radiance field's marching-cubes ``mesh.ply`` only at the end
    (:func:`saver_of`). ``on_step(StepResult)`` and ``on_polish(step, loss)`` report
    progress. Raises :class:`TrainingInterrupted` on KeyboardInterrupt.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save, checkpoint = saver_of(session), saver_of(session, checkpoint=True)
    n = session.config.optim.iterations
    last_save = time.monotonic()
    try:
        while session.iteration < n:
            r = session.step()
            if on_step is not None:
                on_step(r)
            if session.iteration >= n:
                break  # the final write follows the loop
            snapshot = bool(snapshot_every) and session.iteration % snapshot_every == 0
            overdue = checkpoint_seconds > 0 and time.monotonic() - last_save >= checkpoint_seconds
            if snapshot:
                V, F = session.mesh_world()
                save_mesh(out / "snapshots" / f"mesh_{session.iteration:05d}.ply", V, F)
            if snapshot or overdue or r.remeshed:
                checkpoint(session, out, info)
                last_save = time.monotonic()
    except KeyboardInterrupt:
        checkpoint(session, out, info)  # resumable at once (a field's mesh would take seconds more)
        raise TrainingInterrupted("training", session.iteration) from None
    if session.polish_pending:
        checkpoint(session, out, info)  # the NDS result is safe before the polish starts
        try:
            session.polish(on_polish)
        except KeyboardInterrupt:
            raise TrainingInterrupted("polish", session.iteration) from None
    save(session, out, info)


@dataclass
class RunSpec:
    """One reconstruction of a batch (or a benchmark): what to fit, how, and where to write it."""

    name: str
    data: str
    """Dataset folder (absolute)."""
    out: str
    """Run folder to write (absolute)."""
    preset: str = "default"
    iterations: int | None = None
    sets: tuple[str, ...] = ()
    """``section.field=value`` overrides, applied last."""
    holdout: int = 0
    downscale: float = 1.0
    pixel_offset: float = 0.0
    gt_mesh: str | None = None
    """Ground-truth mesh for the surface metrics (default: the dataset's gt_mesh.ply, if any)."""
    device: str = "cpu"
    seed: int = 0
    samples: int = 100_000
    """Surface samples per mesh for the distances to ``gt_mesh``."""
    method: str = "mesh"
    """"mesh" (Neural Deferred Shading) or "nerf" (the volumetric baseline, ``studio.nerf``)."""
    checkpoint_seconds: float = 60.0
    resume: bool = False
    """Continue from ``out/session.pt`` when it is there (a batch rerun after a kill)."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def fit_run(spec: RunSpec, log: Callable[[str], None] | None = None) -> dict:
    """Reconstruct ``spec.data`` into ``spec.out`` and score it (``metrics.json``).

    Returns the scalar metrics (``studio.evaluation.evaluate_run``) plus ``seconds`` (wall time
    of the whole run), ``fit_seconds`` (of loading, training and writing the run folder: what
    ``reconstruct`` does), ``iterations`` and ``faces``. Raises what ``reconstruct`` raises on bad
    input (DatasetError, ValueError, ...).
    """
    from studio.data import load_dataset
    from studio.evaluation import evaluate_run
    from studio.nds.session import ReconstructionSession

    t0 = time.perf_counter()
    logs: list[str] = []

    def note(msg: str) -> None:
        logs.append(msg)
        if log is not None:
            log(msg)

    ds = load_dataset(spec.data, downscale=spec.downscale, holdout=spec.holdout, pixel_offset=spec.pixel_offset)
    if spec.method == "nerf":
        from studio.nerf import NerfSession

        session = NerfSession.from_dataset(ds, build_nerf_config(spec.preset, spec.iterations, spec.sets, spec.seed),
                                           device=spec.device, log=note)
    else:
        cfg = build_config(spec.preset, spec.iterations, spec.sets, spec.seed)
        session = ReconstructionSession.from_dataset(ds, cfg, device=spec.device, log=note)
    out = Path(spec.out)
    if spec.resume and (out / "session.pt").is_file():
        session.load_state_dict(load_session_state(out, spec.device))
        note(f"resumed from {out / 'session.pt'} at iteration {session.iteration}")
    info = RunInfo(str(Path(spec.data).resolve()), spec.holdout, spec.downscale, spec.pixel_offset, spec.device,
                   f"batch run {spec.name}")
    train_to_folder(session, out, info, snapshot_every=0, checkpoint_seconds=spec.checkpoint_seconds)
    fit_seconds = time.perf_counter() - t0
    (out / "log.txt").write_text("\n".join(logs) + "\n")
    metrics = evaluate_run(out, gt_mesh=Path(spec.gt_mesh) if spec.gt_mesh else None, samples=spec.samples, device=spec.device)
    metrics.update(seconds=time.perf_counter() - t0, fit_seconds=fit_seconds, iterations=int(session.iteration),
                   faces=int(session.faces.shape[0]))
    return metrics
