"""Open a finished run folder (written by ``reconstruct``, the studio's "Save run" or a batch)
for inspection: ``python app.py RUN_DIR`` shows its mesh, frusta, held-out comparisons and
novel views without training. Either method's folder: a mesh run's session comes back from
``session.pt`` (or ``mesh.ply`` + ``shader.pt``), a NeRF run's (``studio.nerf.run.is_nerf_run``)
from ``session.pt`` (or ``field.pt``), and the view shows its ``mesh.ply`` (no marching cubes)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from studio.nds.config import config_from_dict
from studio.overrides import with_settings
from studio.data import Dataset, load_dataset
from studio.nds.session import ReconstructionSession
from studio.runfolder import RunError, RunInfo, load_run, load_session_state


def is_run_folder(path: str | Path) -> bool:
    """A folder with the run layout (``mesh.ply`` and ``config.json``), not a dataset."""
    p = Path(path)
    return p.is_dir() and (p / "mesh.ply").is_file() and (p / "config.json").is_file()


def run_method(run_dir: str | Path) -> str:
    """"nerf" or "mesh": which method wrote the run folder."""
    from studio.nerf.run import is_nerf_run

    return "nerf" if is_nerf_run(run_dir) else "mesh"


def open_run(run_dir: str | Path, data: str | Path | None = None, device: str = "cpu",
             log: Callable[[str], None] | None = None) -> tuple[object, Dataset, RunInfo]:
    """The run's session (a ``ReconstructionSession``, or a ``NerfSession`` for a NeRF run), its
    dataset loaded as it was trained (split, scale, pixel convention) and its :class:`RunInfo`.
    ``data`` overrides the recorded dataset folder.

    Raises RunError naming the file when the folder or its dataset cannot be read.
    """
    run_dir = Path(run_dir)
    run = load_run(run_dir, need_shader=run_method(run_dir) == "mesh")
    info = run.info
    data = Path(data) if data is not None else (Path(info.data) if info.data else None)
    if data is None or not data.exists():
        raise RunError(f"{run_dir / 'config.json'}: the run's dataset {info.data!r} is not there; pass the dataset with --data")
    ds = load_dataset(data, downscale=run.downscale, holdout=run.holdout, pixel_offset=run.pixel_offset)
    if "recon" not in run.config:
        raise RunError(f"{run_dir / 'config.json'}: no 'recon' settings (not a run folder of this studio)")
    if run_method(run_dir) == "nerf":
        session = _nerf_session(run_dir, run.config, ds, device, log)
    else:
        # no visual hull: the run's mesh
        cfg = with_settings(config_from_dict(run.config["recon"]), {"init.kind": "mesh", "init.mesh": run_dir / "mesh.ply"})
        session = ReconstructionSession.from_dataset(ds, cfg, device=device, log=log)
        if (run_dir / "session.pt").is_file():
            session.load_state_dict(load_session_state(run_dir, device))
        else:
            session.shader.load_state_dict(run.shader.state_dict())
            session.iteration = int(run.config.get("iteration", 0))
        session.polished_at = session.iteration  # nothing to polish: it is inspected as saved
    info = RunInfo(str(Path(data).resolve()), run.holdout, run.downscale, run.pixel_offset, device, info.command)
    return session, ds, info


def _nerf_session(run_dir: Path, config: dict, ds: Dataset, device: str, log):
    """A NerfSession on ``ds`` holding the run's field and occupancy grid."""
    from studio.nerf.config import nerf_config_from_dict
    from studio.nerf.run import load_nerf_run
    from studio.nerf.session import NerfError, NerfSession

    try:
        cfg = nerf_config_from_dict(config["recon"])
    except (KeyError, TypeError, ValueError) as e:
        raise RunError(f"{run_dir / 'config.json'}: unusable NeRF settings ({type(e).__name__}: {e})") from None
    try:
        session = NerfSession.from_dataset(ds, cfg, device=device, log=log)
    except NerfError as e:
        raise RunError(f"{run_dir / 'config.json'}: {e}") from None
    if (run_dir / "session.pt").is_file():
        try:
            session.load_state_dict(load_session_state(run_dir, device))
        except (KeyError, RuntimeError) as e:
            raise RunError(f"{run_dir / 'session.pt'}: not this run's NeRF state ({type(e).__name__}: {e})") from None
    else:
        snap, _ = load_nerf_run(run_dir, device)
        try:
            session.field.load_state_dict(snap.field.state_dict())
        except RuntimeError as e:
            raise RunError(f"{run_dir / 'field.pt'}: does not fit the run's settings ({e})") from None
        session.grid = snap.grid
        session.iteration = int(config.get("iteration", 0))
    return session


def inspect_method(session, run_dir: str | Path):
    """The :class:`~studio.ui.methods.Method` for an inspected session: a NeRF run shows its
    ``mesh.ply`` as the mesh of its iteration (no marching cubes); None: the runner's default."""
    if run_method(run_dir) != "nerf":
        return None
    from studio.ui.methods import NerfMethod

    run = load_run(Path(run_dir), need_shader=False)
    return NerfMethod(session, mesh=(run.vertices, run.faces))
