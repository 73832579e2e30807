"""NeRF run folders: written and read like the mesh method's (``studio.runfolder``), with
``field.pt`` in place of ``shader.pt``.

Layout of ``DIR``::

    field.pt      self-describing field checkpoint (``studio.nerf.field.save_field``): config,
                  weights, normalization, and in ``extra`` the occupancy grid, the sample step
                  and the default sun of novel views: everything ``FieldSnapshot`` needs
    mesh.ply      marching cubes of the density, world units (``studio.nerf.mesh``)
    config.json   {"method": "nerf", "run": RunInfo, "iteration", "normalization",
                   "precision", "mesh": {threshold, ...}, "recon": the NerfConfig}
    losses.csv    iteration and the terms of ``NERF_LOSS_TERMS``
    session.pt    full session state for ``--resume`` (atomic)

Every file is written by ``studio.runfolder.RunFolder`` (atomically).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from studio.nerf.config import nerf_config_to_dict
from studio.nerf.field import field_from_checkpoint, field_payload, read_field_checkpoint
from studio.nerf.occupancy import OccupancyGrid
from studio.nerf.render import FieldSnapshot
from studio.runfolder import RunError, RunFolder, RunInfo
from studio.normalization import Normalization

if TYPE_CHECKING:
    from studio.nerf.session import NerfSession

__all__ = ["field_extra", "is_nerf_run", "load_nerf_run", "save_nerf_run", "snapshot_from_checkpoint"]

LOSS_COLUMNS = ("total", "color", "opacity", "psnr", "samples", "evaluated")  # = studio.nerf.session.NERF_LOSS_TERMS


def field_extra(session: "NerfSession", dataset: str | None = None) -> dict:
    """``field.pt``'s ``extra``: the occupancy grid, the marching settings, the default sun."""
    m = session.config.march
    extra = {
        "grid": session.grid.state_dict(),
        "step": float(session.step_size),
        "early_stop": float(m.early_stop),
        "alpha_min": float(m.alpha_min),
        "normal_min_weight": float(m.normal_min_weight),
        "iteration": int(session.iteration),
        "dataset": dataset,
    }
    if session.light_camera is not None:
        extra["light_camera"] = [float(x) for x in session.light_camera.cpu().tolist()]
    return extra


def _previous_mesh_info(out: Path) -> dict | None:
    try:
        return json.loads((out / "config.json").read_text()).get("mesh")
    except (OSError, ValueError, AttributeError):
        return None


def save_nerf_run(session: "NerfSession", out: str | os.PathLike | RunFolder, info: RunInfo | None = None, state: bool = True,
                  mesh: bool = True) -> Path:
    """Write field.pt, mesh.ply, config.json, losses.csv (and session.pt) for ``session`` through
    :class:`~studio.runfolder.RunFolder`, under its lock (one consistent iteration), each file
    atomically. Returns the folder.

    Extracting the mesh is a marching-cubes pass (15-50 s on the satellite at 0.5 px voxels on
    2 cores, cached per iteration): with ``mesh=False`` (the checkpoints during training) it is
    skipped, and a ``mesh.ply`` already in the folder stays with its record in config.json's
    ``"mesh"`` (whose ``"iteration"`` says which field it came from; None without one)."""
    folder = out if isinstance(out, RunFolder) else RunFolder(out)
    info = info if info is not None else RunInfo()
    with session.lock:
        norm = session.norm.as_dict()
        folder.write_torch(RunFolder.FIELD, field_payload(session.field, norm, field_extra(session, info.data)))
        if mesh:
            V, F = session.mesh_world()
            folder.write_mesh(V, F)
            mesh_record = {k: (float(v) if isinstance(v, float) else v) for k, v in session.mesh_info.items()}
            mesh_record["iteration"] = int(session.iteration)
        else:
            mesh_record = _previous_mesh_info(folder.root) if folder.path(RunFolder.MESH).is_file() else None
        folder.write_json(RunFolder.CONFIG, {
            "method": "nerf",
            "run": info.as_dict(),
            "iteration": int(session.iteration),
            "normalization": norm,
            "precision": session.precision_choice.as_dict(),
            "mesh": mesh_record,
            "running": session.state.as_dict(),
            "recon": nerf_config_to_dict(session.config),
        })
        folder.write_losses(session.history, LOSS_COLUMNS)  # the NeRF's own columns
        if state:
            folder.write_state(session.state_dict())
    return folder.root


def snapshot_from_checkpoint(data: dict, where: str = "field.pt", device: str | torch.device = "cpu") -> FieldSnapshot:
    """A :class:`FieldSnapshot` from a dict of ``read_field_checkpoint``; ValueError naming
    ``where`` when its normalization or occupancy grid is missing or damaged."""
    field = field_from_checkpoint(data, where).to(device)
    n, extra = data.get("normalization"), data.get("extra") or {}
    try:
        norm = Normalization.from_dict(n)
        grid = OccupancyGrid.from_state_dict(extra["grid"], device)
        step = float(extra["step"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{where}: no usable normalization / occupancy grid / step ({type(e).__name__}: {e})") from None
    lc = extra.get("light_camera")
    return FieldSnapshot(field, grid, norm, step, None if lc is None else torch.tensor(lc, dtype=torch.float32),
                         float(extra.get("early_stop", 1e-4)), float(extra.get("alpha_min", 1e-4)),
                         normal_min_weight=float(extra.get("normal_min_weight", 0.0)))


def is_nerf_run(root: str | os.PathLike) -> bool:
    """Whether ``root`` holds a NeRF run (``field.pt``, or ``"method": "nerf"`` in config.json)."""
    root = Path(root)
    if (root / "field.pt").is_file():
        return True
    try:
        return json.loads((root / "config.json").read_text()).get("method") == "nerf"
    except (OSError, ValueError, AttributeError):
        return False


def load_nerf_run(root: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[FieldSnapshot, dict]:
    """The run folder's field, ready to render, and its ``config.json`` as a dict.

    Raises:
        RunError: one line naming the file that is missing or corrupt.
    """
    root = Path(root)
    if not root.is_dir():
        raise RunError(f"{root}: not a run folder (no such directory)")
    cfg_path, field_path = root / "config.json", root / "field.pt"
    if not cfg_path.is_file():
        raise RunError(f"{cfg_path}: missing (is {root} a folder written by `studio reconstruct --method nerf`?)")
    try:
        config = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{cfg_path}: not valid JSON ({e})") from None
    if not isinstance(config, dict):
        raise RunError(f"{cfg_path}: not a run configuration (a JSON object expected)")
    if config.get("method", "nerf") != "nerf":
        raise RunError(f"{cfg_path}: a {config.get('method')!r} run, not a NeRF run")
    if not field_path.is_file():
        raise RunError(f"{field_path}: missing field checkpoint")
    try:
        snap = snapshot_from_checkpoint(read_field_checkpoint(field_path), str(field_path), device)
    except (ValueError, FileNotFoundError) as e:
        raise RunError(str(e).splitlines()[0] if str(e) else f"{field_path}: unreadable") from None
    return snap, config
