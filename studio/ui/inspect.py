"""Open a finished run folder (written by ``reconstruct``, the studio's "Save run" or a batch)
for inspection: ``python app.py RUN_DIR`` shows its mesh, frusta, held-out comparisons and
neural novel views without training."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from studio.config import config_from_dict
from studio.data import Dataset, load_dataset
from studio.reconstruct import ReconstructionSession
from studio.runio import RunError, RunInfo, load_run, load_session_state


def is_run_folder(path: str | Path) -> bool:
    """A folder with the run layout (``mesh.ply`` and ``config.json``), not a dataset."""
    p = Path(path)
    return p.is_dir() and (p / "mesh.ply").is_file() and (p / "config.json").is_file()


def open_run(run_dir: str | Path, data: str | Path | None = None, device: str = "cpu",
             log: Callable[[str], None] | None = None) -> tuple[ReconstructionSession, Dataset, RunInfo]:
    """The run's session (its saved state when ``session.pt`` is there, else ``mesh.ply`` and
    ``shader.pt``), its dataset loaded as it was trained (split, scale, pixel convention) and
    its :class:`RunInfo`. ``data`` overrides the recorded dataset folder.

    Raises RunError naming the file when the folder or its dataset cannot be read.
    """
    run_dir = Path(run_dir)
    run = load_run(run_dir)
    info = run.info
    data = Path(data) if data is not None else (Path(info.data) if info.data else None)
    if data is None or not data.exists():
        raise RunError(f"{run_dir / 'config.json'}: the run's dataset {info.data!r} is not there; pass the dataset with --data")
    ds = load_dataset(data, downscale=run.downscale, holdout=run.holdout, pixel_offset=run.pixel_offset)
    if "recon" not in run.config:
        raise RunError(f"{run_dir / 'config.json'}: no 'recon' settings (not a run folder of this studio)")
    cfg = config_from_dict(run.config["recon"])
    cfg.init.kind, cfg.init.mesh = "mesh", run_dir / "mesh.ply"  # no visual hull: the run's mesh
    session = ReconstructionSession.from_dataset(ds, cfg, device=device, log=log)
    if (run_dir / "session.pt").is_file():
        session.load_state_dict(load_session_state(run_dir, device))
    else:
        session.shader.load_state_dict(run.shader.state_dict())
        session.iteration = int(run.config.get("iteration", 0))
    session.polished_at = session.iteration  # nothing to polish: it is inspected as saved
    info = RunInfo(str(Path(data).resolve()), run.holdout, run.downscale, run.pixel_offset, device, info.command)
    return session, ds, info
