"""Run folders: :class:`RunFolder` names every file of a run and is the only code that writes
one; :func:`load_run` and :func:`load_session_state` read them back. ``reconstruct``, the
studio's "Save run" / "Resume" / autosave, ``evaluate``, ``render``, batch tasks,
``app.py RUN_DIR`` and the benchmarks all go through here.

Layout of a run folder ``DIR`` (either method; a file only the other method writes is absent)::

    config.json     {"method", "run": RunInfo, "iteration", "normalization", "precision",
                     "running": the run's state as it ended (iterations, schedule, weights and
                     step sizes set live or moved by the remeshes; studio.nds.state),
                     "mesh" (nerf: the extraction record), "recon": the full config}
    mesh.ply        the reconstructed mesh, world units (the dataset's own)
    shader.pt       mesh method: self-describing shader checkpoint, extra = {"normalization", ...}
    field.pt        nerf: self-describing radiance-field checkpoint (studio.nerf.load_field)
    mesh.glb        the textured mesh: glTF 2.0, base-colour texture embedded   (texture stage)
    mesh.obj, mesh.mtl, mesh.png   the same as OBJ + MTL + PNG                 (texture stage)
    appearance.pt   the texture's view-dependent part, self-describing         (texture stage)
    losses.csv      per-iteration loss terms
    snapshots/      mesh_NNNNN.ply every N iterations (``reconstruct --snapshot-every``)
    session.pt      full session state for ``--resume`` and the studio's Resume
    log.txt         the run's messages (``reconstruct``, batch tasks)
    profile.json    the timing table (``reconstruct --profile``)
    metrics.json    held-out scores (``evaluate``), heldout.png: true | rendered | error
    task.json       a batch task's process, host, status and time (``studio batch``)
    access.log      the studio's client connections and control actions (appended by the
                    ``studio.access`` logger's handler, ``studio.ui.auth``)

Every file is written atomically (a temporary file in the same folder, then a rename), so a
run killed at any moment leaves the previous complete version of each file.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Sequence

import numpy as np
import torch

from studio.checkpoint import atomic_write_bytes
from studio.overrides import config_to_dict
from studio.nds.shader import NeuralShader, load_shader, read_shader_checkpoint, shader_payload
from studio.nds.snapshot import LOSS_TERMS
from studio.normalization import Normalization

if TYPE_CHECKING:
    from studio.nds.session import ReconstructionSession

MeshFormat = Literal["ply", "obj", "glb"]


@dataclass
class RunInfo:
    """Where a run's training views came from: what ``evaluate`` and ``render`` need to load the
    same views again (``config.json``'s ``run`` entry)."""

    data: str | None = None
    """Dataset folder (absolute), or None for views that came from memory."""
    holdout: int = 0
    """Every k-th view was held out of training (0: none)."""
    downscale: float = 1.0
    """The views were loaded at 1/downscale of their resolution."""
    pixel_offset: float = 0.0
    """The dataset's pixel convention (``load_dataset(pixel_offset=...)``)."""
    device: str = "cpu"
    """Torch device it trained on."""
    command: str = ""
    """The command line that started it (empty for the studio)."""

    @staticmethod
    def from_dict(d: dict | None) -> "RunInfo":
        known = {f.name for f in dataclasses.fields(RunInfo)}
        vals = {k: v for k, v in (d or {}).items() if k in known}
        if vals.get("data") is not None:
            vals["data"] = str(vals["data"])
        return RunInfo(**vals)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def mesh_bytes(V: np.ndarray, F: np.ndarray, fmt: MeshFormat = "ply") -> bytes:
    """A triangle mesh (V [V, 3], F [F, 3]) encoded as a PLY (binary), OBJ or GLB file."""
    assert V.ndim == 2 and V.shape[1] == 3, V.shape
    assert F.ndim == 2 and F.shape[1] == 3, F.shape
    if fmt not in ("ply", "obj", "glb"):
        raise ValueError(f"unknown mesh format {fmt!r}; use ply, obj or glb")
    import trimesh  # here, not at the top: 0.5-0.8 s of every CLI start that writes no mesh

    m = trimesh.Trimesh(vertices=np.asarray(V, dtype=np.float64), faces=np.asarray(F, np.int64), process=False)
    data = m.export(file_type=fmt)
    return data.encode() if isinstance(data, str) else bytes(data)


def losses_csv_bytes(history: dict[str, list[float]], columns: Sequence[str] = LOSS_TERMS) -> bytes:
    """losses.csv of a history: ``iteration`` and ``columns`` (the mesh method's loss terms by
    default; a NeRF run passes its own), one row per iteration, a missing column as zeros."""
    keys = ["iteration", *columns]
    n = len(history.get("iteration", []))
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(keys)
    for r in zip(*[history.get(k, [0.0] * n) for k in keys]):
        w.writerow([int(r[0])] + [f"{x:.6g}" for x in r[1:]])
    return buf.getvalue().encode()


def shader_extra(session: "ReconstructionSession", dataset_path: str | os.PathLike | None = None) -> dict:
    """The ``extra`` of a run's shader checkpoint: the scene normalization, the iteration, the
    dataset, and for light-aware shaders the default light of novel views (camera axes)."""
    extra = {
        "normalization": session.norm.as_dict(),
        "iteration": int(session.iteration),
        "dataset": None if dataset_path is None else str(dataset_path),
    }
    if session.light_camera is not None:
        extra["light_camera"] = [float(x) for x in session.light_camera.cpu().tolist()]
    return extra


def shader_bytes(session: "ReconstructionSession", info: RunInfo | None = None) -> bytes:
    """The shader checkpoint (as in ``shader.pt``) as bytes, for a download."""
    with session.lock:
        buf = io.BytesIO()
        torch.save(shader_payload(session.shader, shader_extra(session, (info or RunInfo()).data)), buf)
        return buf.getvalue()


class RunFolder:
    """One run folder (see the module doc for its layout): the names of its files, and the only
    writer of them. Every ``write_*`` is atomic and creates the folder when needed."""

    CONFIG = "config.json"
    MESH = "mesh.ply"
    SHADER = "shader.pt"
    FIELD = "field.pt"
    GLB = "mesh.glb"
    OBJ = "mesh.obj"
    MTL = "mesh.mtl"
    TEXTURE = "mesh.png"
    APPEARANCE = "appearance.pt"
    LOSSES = "losses.csv"
    SNAPSHOTS = "snapshots"
    STATE = "session.pt"
    LOG = "log.txt"
    PROFILE = "profile.json"
    METRICS = "metrics.json"
    HELDOUT = "heldout.png"
    TASK = "task.json"
    ACCESS_LOG = "access.log"

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def __fspath__(self) -> str:
        return str(self.root)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.root)!r})"

    def path(self, name: str) -> Path:
        return self.root / name

    def snapshot_path(self, iteration: int) -> Path:
        return self.root / self.SNAPSHOTS / f"mesh_{int(iteration):05d}.ply"

    def has_state(self) -> bool:
        return self.path(self.STATE).is_file()

    # ------------------------------------------------------------------ writers
    def write_bytes(self, name: str, data: bytes) -> Path:
        """``data`` as the file ``name`` (a name of the layout, or ``snapshots/...``)."""
        return atomic_write_bytes(self.root / name, data)

    def write_json(self, name: str, obj) -> Path:
        return self.write_bytes(name, json.dumps(obj, indent=2).encode())

    def write_torch(self, name: str, payload) -> Path:
        buf = io.BytesIO()
        torch.save(payload, buf)
        return self.write_bytes(name, buf.getvalue())

    def write_mesh(self, V: np.ndarray, F: np.ndarray, name: str = MESH) -> Path:
        return self.write_bytes(name, mesh_bytes(V, F, Path(name).suffix.lstrip(".") or "ply"))

    def write_snapshot(self, iteration: int, V: np.ndarray, F: np.ndarray) -> Path:
        return self.write_mesh(V, F, str(self.snapshot_path(iteration).relative_to(self.root)))

    def write_losses(self, history: dict[str, list[float]], columns: Sequence[str] = LOSS_TERMS) -> Path:
        return self.write_bytes(self.LOSSES, losses_csv_bytes(history, columns))

    def write_state(self, state: dict) -> Path:
        return self.write_torch(self.STATE, state)

    def write_log(self, lines: Sequence[str]) -> Path:
        return self.write_bytes(self.LOG, ("\n".join(lines) + "\n").encode())

    def write_metrics(self, metrics: dict) -> Path:
        return self.write_json(self.METRICS, metrics)

    def write_image(self, name: str, image: np.ndarray) -> Path:
        """An [H, W, 3 or 4] uint8 image as PNG."""
        import imageio.v3 as iio

        return self.write_bytes(name, iio.imwrite("<bytes>", np.asarray(image), extension=".png"))

    def write_textured(self, files: dict[str, bytes]) -> list[Path]:
        """The textured mesh's files (``studio.texture.export.textured_files``: mesh.glb,
        mesh.obj, mesh.mtl, mesh.png, appearance.pt); returns their paths."""
        known = {self.GLB, self.OBJ, self.MTL, self.TEXTURE, self.APPEARANCE}
        if set(files) - known:
            raise ValueError(f"not files of a textured mesh: {sorted(set(files) - known)}")
        # the PNG and the MTL before the OBJ and the GLB: a reader never finds one without its texture
        order = [n for n in (self.TEXTURE, self.MTL, self.APPEARANCE, self.OBJ, self.GLB) if n in files]
        return [self.write_bytes(n, files[n]) for n in order]

    def write_mesh_run(self, session: "ReconstructionSession", info: RunInfo | None = None, state: bool = True) -> Path:
        """The mesh method's files: mesh.ply, shader.pt, config.json, losses.csv (and session.pt),
        taken under ``session.lock`` (one consistent iteration). Returns the folder."""
        info = info if info is not None else RunInfo()
        with session.lock:
            V, F = session.mesh_world()
            self.write_mesh(V, F)
            self.write_torch(self.SHADER, shader_payload(session.shader, shader_extra(session, info.data)))
            self.write_json(self.CONFIG, {
                "method": "mesh",
                "run": info.as_dict(),
                "iteration": int(session.iteration),
                "normalization": session.norm.as_dict(),
                "precision": session.precision_choice.as_dict(),
                "running": session.state.as_dict(),
                "recon": config_to_dict(session.config),
            })
            self.write_losses(session.history)
            if state:
                self.write_state(session.state_dict())
        return self.root

    # ------------------------------------------------------------------ readers
    def read_config(self) -> dict:
        """``config.json`` as a dict; RunError naming it when missing or not a JSON object."""
        path = self.path(self.CONFIG)
        try:
            cfg = json.loads(path.read_text())
        except FileNotFoundError:
            raise RunError(f"{path}: missing (is {self.root} a run folder?)") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RunError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(cfg, dict):
            raise RunError(f"{path}: not a run configuration (a JSON object expected)")
        return cfg

    def load_state(self, device: str | torch.device = "cpu") -> dict:
        return load_session_state(self.root, device)


def load_session_state(root: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """``session.pt`` of a run folder, for ``ReconstructionSession.load_state_dict``."""
    path = Path(root) / "session.pt"
    if not path.is_file():
        raise RunError(f"{path}: nothing to resume from (no saved session; save a run or run `studio reconstruct` first)")
    try:
        return torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds on a corrupt file
        raise RunError(f"{path}: unreadable session state ({type(e).__name__}: {e})") from None


class RunError(ValueError):
    """A run folder is missing something or is corrupt (one-line message naming the file)."""


@dataclass
class Run:
    """A finished (or checkpointed) run folder, read back by :func:`load_run`."""

    root: Path
    vertices: np.ndarray  # [V, 3] world units
    faces: np.ndarray  # [F, 3]
    shader: NeuralShader | None
    norm: Normalization
    config: dict
    light_camera: torch.Tensor | None = None  # [3] default light of novel views (light-aware shaders)

    @property
    def info(self) -> RunInfo:
        """Where its training views came from (``config.json``'s ``run``)."""
        return RunInfo.from_dict(self.config.get("run"))

    @property
    def data(self) -> str | None:
        return self.info.data

    @property
    def holdout(self) -> int:
        return int(self.info.holdout or 0)

    @property
    def downscale(self) -> float:
        return float(self.info.downscale or 1.0)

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
        return float(self.info.pixel_offset or 0.0)


def load_run(root: Path, need_shader: bool = True) -> Run:
    root = Path(root)
    mesh_path = root / "mesh.ply"
    if not root.is_dir():
        raise RunError(f"{root}: not a run folder (no such directory)")
    if not mesh_path.exists():
        raise RunError(f"{mesh_path}: missing (is {root} a folder written by `studio reconstruct`?)")
    import trimesh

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
            norm = Normalization.from_dict(n)
    elif need_shader:
        raise RunError(f"{sp}: missing shader checkpoint")
    if norm is None:
        V = np.asarray(m.vertices)
        bb = torch.tensor(np.stack([V.min(0), V.max(0)]), dtype=torch.float32)
        norm = Normalization.from_bbox(bb)
    return Run(root, np.asarray(m.vertices, dtype=np.float32), np.asarray(m.faces, dtype=np.int64), shader, norm, config, light_camera)
