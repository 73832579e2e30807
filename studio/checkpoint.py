"""Checkpoint plumbing shared by every file a run folder holds: atomic writes (a temporary
file in the same folder, fsync, rename, so a crash never leaves a half-written file under the
real name) and the check that a payload holds only what ``torch.load(weights_only=True)``
reads back. No training code, no model: the shader, the NeRF field and ``studio.runfolder`` use it.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

__all__ = ["atomic_torch_save", "atomic_write_bytes", "check_plain"]

_SAFE_SCALARS = (type(None), bool, int, float, str)


def check_plain(obj: Any, where: str = "extra") -> None:
    """Raise TypeError (naming the entry, e.g. ``extra['grid'][2]``) unless ``obj`` holds only
    None/bool/int/float/str, tensors, and lists/tuples/dicts of them (scalar keys)."""
    if isinstance(obj, _SAFE_SCALARS) or isinstance(obj, Tensor):
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, _SAFE_SCALARS):
                raise TypeError(f"{where}: key {k!r} is not a plain Python scalar")
            check_plain(v, f"{where}[{k!r}]")
        return
    raise TypeError(
        f"{where} is a {type(obj).__name__}; checkpoint entries must be None/bool/int/float/str, "
        "tensors, or lists/tuples/dicts of them (convert numpy arrays with torch.from_numpy)"
    )


def _read_umask() -> int:
    """The process's umask (read by setting it and putting it back: once, at import, before
    any thread of ours could create a file in between)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The file gets the mode a plain ``open()`` would give it (0o666 less the umask), not
    ``mkstemp``'s private 0o600: run folders are shared (a studio served to others, a batch on
    a cluster) and read by other users' viewers."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        if hasattr(os, "fchmod"):  # POSIX
            os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_torch_save(payload: Any, path: str | os.PathLike) -> Path:
    """``torch.save(payload)`` to ``path`` atomically (:func:`atomic_write_bytes`)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())
