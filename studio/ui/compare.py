"""Two finished runs of the same data side by side: ``python app.py RUN_A --compare RUN_B``.

RUN_A opens as any inspected run (its mesh, frusta, clicked-view comparisons); RUN_B, of
either method, is only rendered: every novel view is split at its middle column, the left half
rendered by A and the right half by B from the same camera (two crops of one pinhole camera,
so the halves meet seamlessly and the depth still occludes the 3-D overlays), each half
labelled with its method and run folder. The "Compare" panel scores both runs on A's held-out
views alike (``studio.ui.runstats.mean_scores``).

The runs must be of one dataset (:func:`check_same_data`): the recorded data folders in their
``config.json`` are compared, and where they differ, the cameras of both folders.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from studio.cameras import Cameras
from studio.runfolder import Run, RunError, RunInfo

LABEL_BACKGROUND = (20, 20, 24)


def crop_camera(camera: Cameras, x0: int, x1: int) -> Cameras:
    """Columns [x0, x1) of a camera's image as a camera of its own (principal point moved)."""
    K = camera.K.clone()
    K[:, 0, 2] -= x0
    return Cameras(K, camera.R, camera.t, x1 - x0, camera.height)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def draw_labels(image: np.ndarray, left: str, right: str, split: int) -> np.ndarray:
    """[H, W, 3] float image with ``left`` / ``right`` written at the top of each half (shrunk,
    then shortened, to fit its half) and a line at column ``split``."""
    from PIL import Image, ImageDraw

    img = Image.fromarray((np.clip(image, 0, 1) * 255).astype(np.uint8))
    d = ImageDraw.Draw(img)
    d.line([(split, 0), (split, img.height)], fill=(200, 200, 200), width=1)
    for text, x0, x1 in ((left, 0, split), (right, split + 1, img.width)):
        size = max(8, img.height // 28)
        pad = max(2, size // 4)
        room = x1 - x0 - 3 * pad
        font = _font(size)
        while size > 8 and d.textlength(text, font=font) > room:
            size -= 1
            font = _font(size)
        while len(text) > 1 and d.textlength(text, font=font) > room:
            text = text[:-2] + "…"
        box = d.textbbox((x0 + pad, pad), text, font=font)
        d.rectangle((box[0] - pad, box[1] - pad, min(box[2] + pad, x1 - 1), box[3] + pad), fill=LABEL_BACKGROUND)
        d.text((x0 + pad, pad), text, fill=(240, 240, 240), font=font)
    return np.asarray(img, dtype=np.float32) / 255.0


def _same_cameras(a: Cameras, b: Cameras) -> bool:
    if len(a) != len(b) or (a.width, a.height) != (b.width, b.height):
        return False
    scale = float(a.t.abs().max().clamp(min=1e-9))
    return (torch.allclose(a.K, b.K, rtol=1e-4, atol=1e-3) and torch.allclose(a.R, b.R, atol=1e-5)
            and torch.allclose(a.t, b.t, atol=1e-5 * scale))


def check_same_data(dir_a: Path, info_a: RunInfo, dir_b: Path, info_b: RunInfo) -> list[str]:
    """Warnings about comparing run B with run A (A's dataset: ``info_a.data``, as opened).

    Raises:
        RunError: naming B's ``config.json`` when its data are not A's (another folder whose
            cameras differ or that is not there, another scale or pixel convention).
    """
    where = Path(dir_b) / "config.json"
    if not info_b.data:
        raise RunError(f"{where}: no dataset recorded, so it cannot be checked to be the data of {dir_a}")
    a, b = Path(info_a.data).resolve(), Path(info_b.data).resolve()
    loading_a = (float(info_a.downscale), float(info_a.pixel_offset))
    loading_b = (float(info_b.downscale or 1.0), float(info_b.pixel_offset or 0.0))
    warnings = []
    if a != b or loading_a != loading_b:
        if not b.exists():
            raise RunError(f"{where}: run B was trained on {b}, run A ({dir_a}) on {a}; B's data is not there to compare "
                           "their cameras: compare runs of one dataset")
        from studio.data import load_dataset

        cams_a = load_dataset(a, downscale=loading_a[0], pixel_offset=loading_a[1]).cameras
        cams_b = load_dataset(b, downscale=loading_b[0], pixel_offset=loading_b[1]).cameras
        if not _same_cameras(cams_a, cams_b):
            raise RunError(f"{where}: run B was trained on {b} (downscale {loading_b[0]:g}, pixel offset {loading_b[1]:g}), "
                           f"run A ({dir_a}) on {a} (downscale {loading_a[0]:g}, pixel offset {loading_a[1]:g}), and their "
                           "cameras differ: not the same data; compare runs of one dataset")
        warnings.append(f"the runs name different data folders ({a} and {b}) with the same cameras")
    if int(info_b.holdout or 0) != int(info_a.holdout or 0):
        warnings.append(f"run B held out every {info_b.holdout or 0}-th view, run A every {info_a.holdout or 0}-th: "
                        "both are scored on A's held-out views, some of which B may have trained on")
    return warnings


@dataclass
class Comparison:
    """Run B of a side-by-side view (see the module doc); A renders through the studio's runner."""

    label_a: str
    label_b: str
    snap_b: object
    """B's render snapshot (``RenderSnapshot`` or ``FieldSnapshot``: the same contract)."""
    run_b: Run
    """B's run record (its ``mesh.ply`` for the overlay)."""
    warnings: list[str] = field(default_factory=list)

    def render(self, camera: Cameras, mode: str, light_dir: torch.Tensor | None,
               render_a: Callable[[Cameras], dict]) -> dict:
        """``RenderSnapshot.render``'s result for one camera: left half A (``render_a``), right half B."""
        W = camera.width
        split = max(1, W // 2) if W > 1 else W
        a = render_a(crop_camera(camera, 0, split))
        if split >= W:
            return a
        b = self.snap_b.render(crop_camera(camera, split, W), mode, light_dir=light_dir)
        out = {k: np.concatenate([a[k], b[k]], 1) for k in ("image", "mask", "depth")}
        out["image"] = draw_labels(out["image"], f"A: {self.label_a}", f"B: {self.label_b}", split)
        return out


def open_comparison(dir_a: str | Path, info_a: RunInfo, method_a: str, dir_b: str | Path,
                    device: str = "cpu") -> Comparison:
    """Run B ready to render beside run A (opened with ``info_a``); RunError naming the file when
    B cannot be read or is not of A's data."""
    from studio.evaluation import run_and_snapshot
    from studio.ui.inspect import is_run_folder, run_method

    dir_a, dir_b = Path(dir_a), Path(dir_b)
    if not is_run_folder(dir_b):
        raise RunError(f"{dir_b}: not a run folder (needs mesh.ply and config.json) to compare with {dir_a}")
    run_b, snap_b = run_and_snapshot(dir_b, device)
    warnings = check_same_data(dir_a, info_a, dir_b, run_b.info)
    return Comparison(f"{method_a} · {dir_a.resolve().name}", f"{run_method(dir_b)} · {dir_b.resolve().name}", snap_b,
                      run_b, warnings)
