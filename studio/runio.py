"""Run folders: what ``reconstruct`` writes and ``evaluate`` / ``render`` / the studio read.

Layout of ``DIR``::

    mesh.ply        the reconstructed mesh, world units (the dataset's own)
    shader.pt       self-describing shader checkpoint; extra = {"normalization": {...}}
    config.json     everything needed to rerun: data path, options, the full ReconConfig
    losses.csv      per-iteration loss terms
    snapshots/      mesh_NNNNN.ply every N iterations
    session.pt      full session state for --resume (atomic)
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from studio.reconstruct import Normalization, ReconstructionSession, config_to_dict
from studio.shader import NeuralShader, load_shader, read_shader_checkpoint, save_shader


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temporary file in the same folder and rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def mesh_bytes(V: np.ndarray, F: np.ndarray, file_type: str = "ply") -> bytes:
    m = trimesh.Trimesh(vertices=np.asarray(V, dtype=np.float64), faces=np.asarray(F), process=False)
    return m.export(file_type=file_type)


def save_mesh(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    atomic_write_bytes(Path(path), mesh_bytes(V, F, Path(path).suffix.lstrip(".") or "ply"))


def write_losses_csv(path: Path, history: dict[str, list[float]]) -> None:
    keys = ["iteration", "total", "mask", "shading", "laplacian", "normal", "edge"]
    n = len(history["iteration"])
    rows = zip(*[history.get(k, [0.0] * n) for k in keys])
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(keys)
    for r in rows:
        w.writerow([int(r[0])] + [f"{x:.6g}" for x in r[1:]])
    atomic_write_bytes(Path(path), buf.getvalue().encode())


def normalization_dict(session: ReconstructionSession) -> dict:
    """``{"center": [x, y, z], "scale": s}`` with ``X_world = scale * X_norm + center``."""
    return {"center": [float(c) for c in session.norm.center.cpu().tolist()], "scale": float(session.norm.scale)}


def shader_extra(session: ReconstructionSession, dataset_path: str | os.PathLike | None = None) -> dict:
    """The ``extra`` of a run's shader checkpoint: the scene normalization, the iteration, the
    dataset, and for light-aware shaders the default light of novel views (camera axes)."""
    extra = {
        "normalization": normalization_dict(session),
        "iteration": int(session.iteration),
        "dataset": None if dataset_path is None else str(dataset_path),
    }
    if session.light_camera is not None:
        extra["light_camera"] = [float(x) for x in session.light_camera.cpu().tolist()]
    return extra


def save_run(session: ReconstructionSession, out: Path, run_info: dict | None = None, state: bool = True) -> None:
    """Write mesh.ply, shader.pt, config.json, losses.csv (and session.pt) for ``session``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with session.lock:
        V, F = session.mesh_world()
        norm = normalization_dict(session)
        save_mesh(out / "mesh.ply", V, F)
        save_shader(session.shader, out / "shader.pt", extra=shader_extra(session, (run_info or {}).get("data")))
        cfg = {"run": run_info or {}, "iteration": session.iteration, "normalization": norm,
               "precision": session.precision_choice.as_dict(), "recon": config_to_dict(session.config)}
        atomic_write_bytes(out / "config.json", json.dumps(cfg, indent=2).encode())
        write_losses_csv(out / "losses.csv", session.history)
        if state:
            import io

            buf = io.BytesIO()
            torch.save(session.state_dict(), buf)
            atomic_write_bytes(out / "session.pt", buf.getvalue())


class RunError(ValueError):
    """A run folder is missing something or is corrupt (one-line message naming the file)."""


@dataclass
class Run:
    root: Path
    vertices: np.ndarray  # [V, 3] world units
    faces: np.ndarray  # [F, 3]
    shader: NeuralShader | None
    norm: Normalization
    config: dict
    light_camera: torch.Tensor | None = None  # [3] default light of novel views (light-aware shaders)

    @property
    def data(self) -> str | None:
        return self.config.get("run", {}).get("data")

    @property
    def holdout(self) -> int:
        return int(self.config.get("run", {}).get("holdout", 0) or 0)

    @property
    def downscale(self) -> float:
        return float(self.config.get("run", {}).get("downscale", 1.0) or 1.0)

    @property
    def precision(self) -> str:
        """The shader precision the run asked for ("auto" for runs recorded before it existed):
        resolved again on the machine that renders it (``studio.precision``). Runs written before
        the choice was recorded (no ``precision`` entry) stored the old default "bf16" whether or
        not anyone asked for it; they get "auto" too."""
        if "precision" not in self.config:
            return "auto"
        return str(self.config.get("recon", {}).get("optim", {}).get("precision", "auto"))

    @property
    def pixel_offset(self) -> float:
        """The pixel convention the run's data was loaded with (``load_dataset(pixel_offset=...)``)."""
        return float(self.config.get("run", {}).get("pixel_offset", 0.0) or 0.0)


def load_run(root: Path, need_shader: bool = True) -> Run:
    root = Path(root)
    mesh_path = root / "mesh.ply"
    if not root.is_dir():
        raise RunError(f"{root}: not a run folder (no such directory)")
    if not mesh_path.exists():
        raise RunError(f"{mesh_path}: missing (is {root} a folder written by `studio reconstruct`?)")
    try:
        m = trimesh.load(mesh_path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on corrupt files
        raise RunError(f"{mesh_path}: unreadable mesh ({type(e).__name__}: {e})") from None
    cfg_path = root / "config.json"
    config = {}
    if cfg_path.exists():
        try:
            config = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as e:
            raise RunError(f"{cfg_path}: not valid JSON ({e})") from None
    shader, norm, light_camera = None, None, None
    sp = root / "shader.pt"
    if sp.exists():
        try:
            shader = load_shader(sp)
            extra = read_shader_checkpoint(sp).get("extra") or {}
        except ValueError as e:
            raise RunError(str(e)) from None
        if extra.get("light_camera") is not None:
            light_camera = torch.tensor(extra["light_camera"], dtype=torch.float32)
        n = extra.get("normalization") or config.get("normalization")
        if n:
            norm = Normalization(torch.tensor(n["center"], dtype=torch.float32), float(n["scale"]))
    elif need_shader:
        raise RunError(f"{sp}: missing shader checkpoint")
    if norm is None:
        V = np.asarray(m.vertices)
        bb = torch.tensor(np.stack([V.min(0), V.max(0)]), dtype=torch.float32)
        norm = Normalization.from_bbox(bb)
    return Run(root, np.asarray(m.vertices, dtype=np.float32), np.asarray(m.faces, dtype=np.int64), shader, norm, config, light_camera)
