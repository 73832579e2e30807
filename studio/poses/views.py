"""Reading the input: silhouettes in time order, calibration found beside them, the truth.

The first stage of :mod:`studio.poses`: :func:`load_views` reads ``views/*.png`` (RGBA, alpha = mask)
or ``images/`` + ``masks/`` into an :class:`ImageSequence`, with the true cameras
(:class:`Truth`, from ``poses.json``) when present. The image and text-matrix readers are the
dataset loaders' (:mod:`studio.data.images`); every error is a one-line
:class:`~studio.data.dataset.DatasetError` naming the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from studio.data.dataset import DatasetError
from studio.data.images import list_images, load_matrix, read_image

__all__ = ["ImageSequence", "Truth", "finite_matrix", "load_views"]


@dataclass
class Truth:
    """Known cameras (from ``poses.json`` or calibration files), for evaluation only.

    Attributes:
        K, R, t: [N, 3, 3], [N, 3, 3], [N, 3], in the order of the sequence's views.
        source: the file they came from.
        object_center: [3] the object's centre in the truth's world frame, when known.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    source: str
    object_center: np.ndarray | None = None


@dataclass
class ImageSequence:
    """Silhouettes of one object, in time order.

    Attributes:
        masks: [N, H, W] float32 in {0, 1}.
        names: view names (image stems).
        image_files: the image of each view.
        mask_files: the mask file of each view, or None when the mask is the image's alpha.
        root: the folder read.
        layout: "views" (RGBA PNGs) or "images+masks".
        K: [N, 3, 3] intrinsics found next to the images (``views/<stem>_k.txt``), else None.
        R, t: [N, 3, 3], [N, 3] cameras found there (``_r.txt``, ``_t.txt``), else None.
        truth: the true cameras (``poses.json``), else None.
    """

    masks: Tensor
    names: list[str]
    image_files: list[Path]
    mask_files: list[Path] | None
    root: Path
    layout: str
    K: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    truth: Truth | None = None

    def __len__(self) -> int:
        return self.masks.shape[0]

    @property
    def height(self) -> int:
        return int(self.masks.shape[1])

    @property
    def width(self) -> int:
        return int(self.masks.shape[2])


def _mask_from(path: Path, alpha: bool, size: tuple[int, int] | None) -> np.ndarray:
    """Binary mask of a view: its alpha channel or its first channel above half range."""
    a = read_image(path)  # [H, W, C] in [0, 1]
    if alpha:
        if a.shape[2] not in (2, 4):
            raise DatasetError(f"{path}: no alpha channel (views/ holds RGBA PNGs with the mask in alpha; or use images/ + masks/)")
        m = a[..., -1] > 0.5
    else:
        m = a[..., 0] > 0.5
    if size is not None and m.shape != size:
        raise DatasetError(f"{path}: size {m.shape[1]}x{m.shape[0]} differs from the first view's {size[1]}x{size[0]}")
    if not m.any():
        raise DatasetError(f"{path}: empty mask (no foreground pixel); a pose cannot be fitted to it")
    return m


def finite_matrix(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    """:func:`studio.data.images.load_matrix` that also rejects non-finite values."""
    a = load_matrix(path, shape, what)
    if not np.isfinite(a).all():
        raise DatasetError(f"{path}: non-finite values in the {what}")
    return a


def _read_truth(path: Path, names: list[str]) -> Truth:
    """``poses.json``: ``{"cameras": [{name, K, R, t}, ...]}`` (``studio synth``) or a bare list."""
    try:
        d = json.loads(path.read_text())
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: unreadable JSON ({e})") from e
    cams = d.get("cameras") if isinstance(d, dict) else d
    if not isinstance(cams, list) or not cams:
        raise DatasetError(f"{path}: no camera list (expected {{'cameras': [{{name, K, R, t}}, ...]}})")
    by_name = {}
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not {"K", "R", "t"} <= set(c):
            raise DatasetError(f"{path}: camera {i} lacks K, R or t")
        by_name[str(c.get("name", i))] = c
    if all(n in by_name for n in names):
        chosen = [by_name[n] for n in names]
    elif len(cams) == len(names):
        chosen = cams
    else:
        raise DatasetError(f"{path}: {len(cams)} cameras whose names do not match the {len(names)} views")
    try:
        K = np.array([c["K"] for c in chosen], dtype=np.float64).reshape(-1, 3, 3)
        R = np.array([c["R"] for c in chosen], dtype=np.float64).reshape(-1, 3, 3)
        t = np.array([c["t"] for c in chosen], dtype=np.float64).reshape(-1, 3)
    except (ValueError, TypeError) as e:
        raise DatasetError(f"{path}: K, R, t must be 3x3, 3x3 and 3 numbers ({e})") from e
    center = None
    if isinstance(d, dict):
        c = (d.get("trajectory") or {}).get("center")
        if c is not None and len(c) == 3:
            center = np.asarray(c, dtype=np.float64)
    return Truth(K, R, t, str(path), center)


def load_views(root: str | Path, truth: str | Path | None = None) -> ImageSequence:
    """Read silhouettes without cameras.

    Layouts: ``root/views/*.png`` (RGBA, alpha = mask; calibration files next to them are read
    but not required) or ``root/images/*`` with ``root/masks/*`` (paired by stem, else by sorted
    order; foreground above half range). Views are in natural sort order (``2`` before ``10``),
    which is taken as time order. ``root/poses.json`` (or ``truth``) gives the true cameras.

    Raises:
        DatasetError: one line naming the file: no images, an image without alpha, mismatched
            mask count, an empty mask, differing sizes, unreadable files.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder")
    vdir, idir, mdir = root / "views", root / "images", root / "masks"
    if vdir.is_dir():
        files = list_images(vdir, (".png",))
        if not files:
            raise DatasetError(f"{vdir}: no .png images")
        masks, size = [], None
        for p in files:
            masks.append(_mask_from(p, True, size))
            size = masks[0].shape
        mask_files, layout = None, "views"
    elif idir.is_dir():
        files = list_images(idir)
        if not files:
            raise DatasetError(f"{idir}: no images (.png, .jpg)")
        if not mdir.is_dir():
            raise DatasetError(f"{mdir}: missing mask folder (images/ needs masks/ beside it)")
        mfiles = list_images(mdir)
        by_stem = {p.stem: p for p in mfiles}
        if all(p.stem in by_stem for p in files):
            mask_files = [by_stem[p.stem] for p in files]
        elif len(mfiles) == len(files):
            mask_files = mfiles
        else:
            raise DatasetError(f"{mdir}: {len(mfiles)} masks for {len(files)} images in {idir}")
        masks, size = [], None
        for img, mp in zip(files, mask_files):
            m = _mask_from(mp, False, size)
            size = m.shape
            masks.append(m)
            h, w = read_image(img).shape[:2]
            if (h, w) != size:
                raise DatasetError(f"{img}: size {w}x{h} differs from its mask's {size[1]}x{size[0]} ({mp.name})")
        layout = "images+masks"
    else:
        raise DatasetError(f"{root}: no views/ folder (RGBA PNGs, alpha = mask) and no images/ + masks/ folders")

    names = [p.stem for p in files]
    seq = ImageSequence(torch.from_numpy(np.stack(masks).astype(np.float32)), names, files, mask_files, root, layout)
    if layout == "views":
        kf = [vdir / f"{s}_k.txt" for s in names]
        if all(p.is_file() for p in kf):
            K = np.stack([finite_matrix(p, (3, 3), "camera intrinsics") for p in kf])
            seq.K = K / K[:, 2:3, 2:3]
        rf, tf = [vdir / f"{s}_r.txt" for s in names], [vdir / f"{s}_t.txt" for s in names]
        if all(p.is_file() for p in rf + tf):
            seq.R = np.stack([finite_matrix(p, (3, 3), "camera rotation") for p in rf])
            seq.t = np.stack([finite_matrix(p, (3,), "camera translation") for p in tf])
    tp = Path(truth) if truth is not None else root / "poses.json"
    if truth is not None and not tp.is_file():
        raise DatasetError(f"{tp}: truth file not found")
    if tp.is_file():
        seq.truth = _read_truth(tp, names)
    return seq
