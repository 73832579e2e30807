"""Image and text-matrix helpers shared by the dataset loaders, pose recovery and the studio.

Every reader raises :class:`~studio.data.dataset.DatasetError` naming the file and the problem.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Sequence

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn.functional as F

from studio.cameras import Cameras
from studio.data.dataset import DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def natural_key(p: Path) -> list:
    """Sort key of a file name with its digit runs as numbers ("view2" before "view10")."""
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def list_images(folder: Path, suffixes: Sequence[str] = IMAGE_SUFFIXES) -> list[Path]:
    """The image files directly in ``folder``, in natural order."""
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes), key=natural_key)


def load_matrix(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A whitespace-separated text file of ``prod(shape)`` numbers as float64 of ``shape``;
    ``what`` names the content in the error messages ("camera rotation")."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing {what} file")
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except Exception as e:  # noqa: BLE001 - numpy raises several types for bad text
        raise DatasetError(f"{path}: unreadable {what} ({e})") from e
    if a.size != math.prod(shape):
        raise DatasetError(f"{path}: expected {'x'.join(map(str, shape))} values for the {what}, got {a.size}")
    return a.reshape(shape)


def image_size(path: Path) -> tuple[int, int]:
    """(H, W) without decoding the pixels."""
    try:
        shape = iio.improps(path).shape
    except Exception as e:  # noqa: BLE001 - imageio raises plugin-specific errors
        raise DatasetError(f"{path}: unreadable image ({type(e).__name__}: {e})") from e
    return int(shape[0]), int(shape[1])


def read_image(path: Path) -> np.ndarray:
    """[H, W, C] float32 in [0, 1], C in {1, 2, 3, 4}."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing image")
    try:
        a = iio.imread(path)
    except Exception as e:  # noqa: BLE001 - imageio raises plugin-specific errors
        raise DatasetError(f"{path}: unreadable image ({type(e).__name__}: {e})") from e
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] > 4:
        raise DatasetError(f"{path}: not a single 2D image (array shape {a.shape})")
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float32) / float(np.iinfo(a.dtype).max)
    if a.dtype == bool:
        return a.astype(np.float32)
    return np.clip(a.astype(np.float32), 0.0, 1.0)


def rgb(a: np.ndarray) -> np.ndarray:
    c = a.shape[2]
    return np.repeat(a[..., :1], 3, 2) if c <= 2 else a[..., :3]


def mask_values(a: np.ndarray) -> np.ndarray:
    """A mask file's foreground as {0, 1}: grey level (mean of RGB) > 0.5 (127 of 255)."""
    g = a[..., 0] if a.shape[2] <= 2 else a[..., :3].mean(2)
    return (g > 0.5).astype(np.float32)


def resize_views(images: torch.Tensor, masks: torch.Tensor, cameras: Cameras, width: int, height: int,
                 binary_masks: bool) -> tuple[torch.Tensor, torch.Tensor, Cameras]:
    """Resize images [N, H, W, 3] and masks [N, H, W] with antialiased (area-like) filtering and
    rescale the intrinsics to match. Binary masks are thresholded at 0.5 after filtering."""
    size = (height, width)
    img = F.interpolate(images.permute(0, 3, 1, 2), size=size, mode="bilinear", antialias=True, align_corners=False)
    msk = F.interpolate(masks[:, None], size=size, mode="bilinear", antialias=True, align_corners=False)[:, 0]
    msk = (msk > 0.5).float() if binary_masks else msk.clamp(0, 1)
    return img.permute(0, 2, 3, 1).clamp(0, 1).contiguous(), msk.contiguous(), cameras.scaled(width, height)


def shrink_views(images: torch.Tensor, masks: torch.Tensor, cameras: Cameras,
                 long_side: int) -> tuple[torch.Tensor, torch.Tensor, Cameras]:
    """Area-downsample images [N, H, W, 3] and masks [N, H, W] (and the cameras) so that the
    long side is at most ``long_side``; smaller views are returned unchanged (the studio's
    thumbnails, comparisons and held-out renders)."""
    H, W = images.shape[1:3]
    s = long_side / max(H, W)
    if s >= 1:
        return images, masks, cameras
    h, w = max(1, round(H * s)), max(1, round(W * s))
    img = F.interpolate(images.permute(0, 3, 1, 2), size=(h, w), mode="area").permute(0, 2, 3, 1)
    msk = F.interpolate(masks[:, None], size=(h, w), mode="area")[:, 0]
    return img, msk, cameras.scaled(w, h)
