"""What the studio hands out: mesh files, the shader checkpoint and run folders.

A run folder holds ``mesh.ply`` (world units), ``shader.pt`` (:func:`studio.shader.save_shader`
with the scene normalization in ``extra``), ``config.json`` (the reconstruction config plus
the dataset path, iteration and normalization) and ``history.json`` (loss curves), the layout
``python -m studio evaluate`` and ``render`` read.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np

from studio.reconstruct import ReconstructionSession, config_to_dict
from studio.runio import normalization_dict, shader_extra
from studio.shader import save_shader

MeshFormat = Literal["ply", "obj", "glb"]


def mesh_bytes(V: np.ndarray, F: np.ndarray, fmt: MeshFormat) -> bytes:
    """A triangle mesh (V [V, 3], F [F, 3]) encoded as a PLY (binary), OBJ or GLB file."""
    import trimesh

    assert V.ndim == 2 and V.shape[1] == 3, V.shape
    assert F.ndim == 2 and F.shape[1] == 3, F.shape
    mesh = trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F, np.int64), process=False)
    if fmt not in ("ply", "obj", "glb"):
        raise ValueError(f"unknown mesh format {fmt!r}; use ply, obj or glb")
    data = mesh.export(file_type=fmt)
    return data.encode() if isinstance(data, str) else bytes(data)


def shader_bytes(session: ReconstructionSession, dataset_path: str | os.PathLike | None = None) -> bytes:
    """The shader checkpoint (``save_shader`` format) as bytes, for a browser download."""
    with session.lock, tempfile.TemporaryDirectory() as tmp:
        path = save_shader(session.shader, Path(tmp) / "shader.pt", extra=shader_extra(session, dataset_path))
        return path.read_bytes()


from studio.runio import atomic_write_bytes  # noqa: E402


def save_run(session: ReconstructionSession, dataset_path: str | os.PathLike | None, out_dir: str | os.PathLike) -> Path:
    """Write the session's current state as a run folder; returns the folder.

    Files: ``mesh.ply`` (world units), ``shader.pt`` (extra: ``normalization`` {center, scale},
    ``iteration``, ``dataset``), ``config.json`` (``config_to_dict`` of the session's config plus
    top-level ``dataset``, ``iteration``, ``normalization``, ``running_weights``,
    ``lr_vertices``) and ``history.json``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with session.lock:
        V, F = session.mesh_world()
        (out / "mesh.ply").write_bytes(mesh_bytes(V, F, "ply"))
        save_shader(session.shader, out / "shader.pt", extra=shader_extra(session, dataset_path))
        cfg = config_to_dict(session.config)
        cfg.update(
            dataset=None if dataset_path is None else str(Path(dataset_path).resolve()),
            iteration=int(session.iteration),
            normalization=normalization_dict(session),
            running_weights=dataclasses.asdict(session.weights),
            lr_vertices=float(session.lr_vertices),
        )
        # what `studio evaluate` / `render` read to find the data (as `reconstruct` writes it)
        cfg["run"] = {"data": cfg["dataset"], "holdout": int(session.holdout), "pixel_offset": float(session.pixel_offset)}
        history = {k: list(v) for k, v in session.history.items()}
        state = session.state_dict()  # for `reconstruct --resume DIR` and the studio's Resume
    import io

    import torch

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(out / "session.pt", buf.getvalue())
    _write_text(out / "config.json", json.dumps(cfg, indent=2))
    _write_text(out / "history.json", json.dumps(history))
    return out


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
