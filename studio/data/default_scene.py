"""The embedded default scene: the procedural satellite rendered by ``studio synth``, cached on disk.

It is a module of its own, above :mod:`studio.data.synth` (the renderer), which imports
:mod:`studio.data.procedural` (the meshes) for ``--procedural``; neither of those imports this
module, so the three form no import cycle.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from studio.data.synth import SynthConfig, synthesize

DEFAULT_SCENE_VERSION = "satellite-v1"
_MARKER = ".complete"


def default_cache_dir() -> Path:
    """``$NDS_STUDIO_CACHE/satellite-v1`` or ``~/.cache/nds-studio/satellite-v1``."""
    base = os.environ.get("NDS_STUDIO_CACHE")
    root = Path(base).expanduser() if base else Path.home() / ".cache" / "nds-studio"
    return root / DEFAULT_SCENE_VERSION


def default_scene(cache_dir: Path | None = None, config: SynthConfig | None = None) -> Path:
    """The embedded default scene as an NDS-layout folder, rendered once and then reused.

    Renders the procedural satellite with :func:`studio.data.synth.synthesize` (60 views,
    256 x 256, tumble, seed 0 unless ``config`` says otherwise) into ``cache_dir`` (default
    :func:`default_cache_dir`). The folder is reused when its marker file, written last, holds
    the hash of the same settings; otherwise it is rendered into a temporary sibling folder and
    moved into place, so an interrupted run never leaves a half-written scene behind.

    Args:
        cache_dir: the folder to hold the scene (outside the repository).
        config: a ``SynthConfig`` to use instead of the default one (its ``out`` is ignored).

    Returns:
        The scene folder (``views/``, ``bbox.txt``, ``gt_mesh.ply``, ``poses.json``, ``scene.json``).
    """
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    cfg = config if config is not None else SynthConfig(procedural="satellite")
    settings = {k: str(v) for k, v in sorted(dataclasses.asdict(cfg).items()) if k != "out"}
    digest = hashlib.sha256(json.dumps([DEFAULT_SCENE_VERSION, settings]).encode()).hexdigest()
    marker = folder / _MARKER
    if marker.is_file() and marker.read_text().strip() == digest:
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".tmp-", dir=folder.parent))
    try:
        synthesize(dataclasses.replace(cfg, out=tmp))
        (tmp / _MARKER).write_text(digest + "\n")
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return folder
