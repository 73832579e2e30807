"""The in-memory multi-view dataset every later stage consumes.

A :class:`Dataset` holds all images and masks of one capture as float32 tensors, one batch of
:class:`~studio.cameras.Cameras` (OpenCV convention, world units of the capture) and an
axis-aligned bounding box of the object in the same world units. Loading from disk lives in
:mod:`studio.data.loaders`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor

from studio.cameras import Cameras


class DatasetError(ValueError):
    """A dataset on disk is malformed. The message is one line and names the offending file."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(line.strip() for line in str(message).splitlines()))


@dataclasses.dataclass
class Dataset:
    """N calibrated views of one object.

    Attributes:
        images: [N, H, W, 3] float32 RGB in [0, 1]. NeRF-synthetic (and alpha-masked COLMAP)
            colour is composited onto black, ``rgb * alpha``; other layouts as stored.
        masks: [N, H, W] float32 object masks in [0, 1]; binary sources give exactly {0, 1},
            alpha masks stay soft.
        cameras: N cameras of size W x H, in the dataset's own world units.
        bbox: [2, 3] axis-aligned box around the object, rows (min corner, max corner), world units.
        names: N view names (image file stems), in loading order.
        format: detected layout: "nds", "idr", "blender" or "colmap".
        root: the dataset folder.
        bbox_source: where ``bbox`` came from, e.g. "bbox.txt" or "estimated from masks".
        view_ids: N indices of the views in the folder's full, ordered list of views.
        gt_mesh: ground-truth mesh file in the folder (``gt_mesh.ply`` etc.), if any.
        poses_json: ``poses.json`` in the folder, if any.
        heldout: views held out for evaluation by ``load_dataset(..., holdout=k)``; None otherwise.
        light_dirs: [N, 3] unit vectors towards each view's directional light (the sun), world
            axes, when the capture records them (``poses.json`` of ``studio synth``, or a
            ``light_dirs.txt``); None otherwise.
        light_source: where ``light_dirs`` came from ("" when None).
        pixel_offset: the pixel convention ``load_dataset`` corrected the principal points for
            (see ``studio.data.loaders``, "Pixel convention"); run folders record it.
    """

    images: Tensor
    masks: Tensor
    cameras: Cameras
    bbox: Tensor
    names: list[str]
    format: str
    root: Path
    bbox_source: str = ""
    view_ids: list[int] = dataclasses.field(default_factory=list)
    gt_mesh: Path | None = None
    poses_json: Path | None = None
    heldout: "Dataset | None" = None
    light_dirs: Tensor | None = None
    light_source: str = ""
    pixel_offset: float = 0.0

    def __post_init__(self) -> None:
        n, h, w = self.images.shape[:3]
        assert self.images.shape == (n, h, w, 3), self.images.shape
        assert self.masks.shape == (n, h, w), self.masks.shape
        assert len(self.cameras) == n and (self.cameras.width, self.cameras.height) == (w, h)
        assert self.bbox.shape == (2, 3), self.bbox.shape
        assert len(self.names) == n, (len(self.names), n)
        if not self.view_ids:
            self.view_ids = list(range(n))
        assert len(self.view_ids) == n
        assert self.light_dirs is None or self.light_dirs.shape == (n, 3), self.light_dirs.shape
        self.root = Path(self.root)

    def __len__(self) -> int:
        return self.images.shape[0]

    @property
    def width(self) -> int:
        return self.cameras.width

    @property
    def height(self) -> int:
        return self.cameras.height

    @property
    def device(self) -> torch.device:
        return self.images.device

    @property
    def cameras_recovered(self) -> bool:
        """Whether the cameras were recovered from the images by ``studio poses`` (its
        ``pose_report.json`` beside the views), not taken from a calibration."""
        return (self.root / "pose_report.json").is_file()

    def light_dir(self, i: int) -> Tensor | None:
        """[3] view ``i``'s light direction (world axes), or None when the capture records none."""
        return None if self.light_dirs is None else self.light_dirs[i]

    def subset(self, indices: Sequence[int]) -> "Dataset":
        """The views at ``indices`` (positions in this dataset), same bbox; ``heldout`` dropped."""
        idx = [int(i) for i in indices]
        if not idx:
            raise ValueError("a dataset subset needs at least one view")
        n = len(self)
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise ValueError(f"view indices {bad} out of range for a dataset of {n} views")
        it = torch.as_tensor(idx, dtype=torch.long, device=self.device)
        return dataclasses.replace(
            self,
            images=self.images[it],
            masks=self.masks[it],
            cameras=self.cameras[idx],
            names=[self.names[i] for i in idx],
            view_ids=[self.view_ids[i] for i in idx],
            heldout=None,
            light_dirs=None if self.light_dirs is None else self.light_dirs[it],
        )

    def split_holdout(self, k: int) -> tuple["Dataset", "Dataset"]:
        """Hold out every k-th view for evaluation: views with ``i % k == 0`` (i counted in this
        dataset), the LLFF / mip-NeRF 360 convention. Returns (train, heldout)."""
        if k < 2:
            raise ValueError(f"holdout must be >= 2 (every k-th view held out), got {k}")
        if len(self) < 2:
            raise ValueError("cannot hold out views from a dataset of one view")
        held = [i for i in range(len(self)) if i % k == 0]
        train = [i for i in range(len(self)) if i % k != 0]
        return self.subset(train), self.subset(held)

    def to(self, device) -> "Dataset":
        return dataclasses.replace(
            self,
            images=self.images.to(device),
            masks=self.masks.to(device),
            cameras=self.cameras.to(device),
            bbox=self.bbox.to(device),
            light_dirs=None if self.light_dirs is None else self.light_dirs.to(device),
            heldout=None if self.heldout is None else self.heldout.to(device),
        )
