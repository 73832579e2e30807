"""Load a multi-view capture from disk, auto-detecting its layout.

The layouts (NDS, IDR/NeuS, NeRF-synthetic, COLMAP), how each is recognized and which of its
files are read are described in :mod:`studio.data.layouts`, which holds their readers; this
module decodes the pixels, checks the cameras and adds the lights and the bounding box.

Lighting (optional, any layout): each view's direction towards a directional light (the sun),
from a top-level ``light_dirs.txt`` (one row "x y z" per view in the views' sorted order, in
that view's camera frame: x right, y down, z forward) or else from the ``light_dir`` entries
(mesh frame) of the cameras in ``poses.json`` (``studio synth``). Either way it is held per view
in the camera frame and turned into world axes with the loaded rotation, so the light stays
right when the cameras are replaced by recovered ones (``studio poses``).

Pixel convention: a camera's pixel coordinates put the centre of the top-left pixel at (0, 0)
(OpenCV, IDR). Data whose images were resized after calibration by a centre-aligned filter
(PIL, OpenCV, torch with ``align_corners=False``) while the intrinsics were only multiplied by
the scale ``s`` do not: there the centre of the top-left pixel lies at ``0.5 - 0.5 s`` (0.375
for ../shared/data's DTU folders made from 1600 px wide originals at 400 px, 0.25 at 800 px).
``load_dataset(pixel_offset=...)`` (``--pixel-offset``) subtracts it from the principal point.

In every layout a top-level ``bbox.txt`` (2 rows: min corner, max corner) overrides the box;
without one (and without an IDR ``scale_mat_0``) the box is estimated from the masks
In every layout a top-level ``bbox.txt`` (2 rows: min corner, max corner) overrides the box;
without one (and without an IDR ``scale_mat_0``) the box is estimated from the masks
(:func:`studio.data.bbox.estimate_bbox`). NeRF-synthetic and alpha-masked COLMAP images are
composited onto black (``rgb * alpha``), since their colour under alpha = 0 is arbitrary; NDS
images are used as stored (NDS and ``studio.data.synth`` write the colour over black already,
antialiased edges included), as are images whose masks come from files.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch

from studio.cameras import Cameras
from studio.data.bbox import box_overlaps_image, estimate_bbox
from studio.data.dataset import Dataset, DatasetError
from studio.data.images import load_matrix, mask_values, read_image, resize_views, rgb
from studio.data.layouts import READERS, SUPPORTED_LAYOUTS, Views, detect_format

__all__ = [
    "MESH_SUFFIXES",
    "SUPPORTED_LAYOUTS",
    "camera_lights",
    "detect_format",
    "load_dataset",
    "resize_views",
]

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")


def _load_pixels(v: Views, ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Decode the views ``ids``: images [n, H, W, 3] and masks [n, H, W], float32."""
    images = masks = None
    for j, i in enumerate(ids):
        a = read_image(v.image_files[i])
        if images is None:
            H, W = a.shape[:2]
            if v.size is not None and (W, H) != v.size:
                raise DatasetError(
                    f"{v.image_files[i]}: image is {W}x{H} but its camera ({v.camera_refs[i]})"
                    f" is {v.size[0]}x{v.size[1]}"
                )
            images = np.empty((len(ids), H, W, 3), np.float32)
            masks = np.empty((len(ids), H, W), np.float32)
        elif a.shape[:2] != (H, W):
            raise DatasetError(f"{v.image_files[i]}: image is {a.shape[1]}x{a.shape[0]}, but {v.image_files[ids[0]].name} is {W}x{H}")
        if v.mask_files is None:
            if a.shape[2] not in (2, 4):
                raise DatasetError(f"{v.image_files[i]}: no alpha channel to take the mask from ({v.no_alpha_hint})")
            masks[j] = a[..., -1]
            images[j] = rgb(a) * masks[j][..., None] if v.composite else rgb(a)
        else:
            m = read_image(v.mask_files[i])
            if m.shape[:2] != (H, W):
                raise DatasetError(
                    f"{v.mask_files[i]}: mask is {m.shape[1]}x{m.shape[0]} but image {v.image_files[i].name} is {W}x{H}"
                )
            images[j] = rgb(a)
            masks[j] = mask_values(m)
    return images, masks


def _camera_ref(v: Views, i: int, part: str) -> str:
    """The file holding ``part`` ('k', 'r' or 't') of camera i (NDS keeps one file per part)."""
    return v.camera_refs[i].replace("[krt]", part)


def _check_cameras(v: Views) -> None:
    for i in range(len(v.names)):
        K, R, t = v.K[i], v.R[i], v.t[i]
        for part, M in (("k", K), ("r", R), ("t", t)):
            if not np.isfinite(M).all():
                raise DatasetError(f"{_camera_ref(v, i, part)}: non-finite camera for view {v.names[i]}")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise DatasetError(
                f"{_camera_ref(v, i, 'k')}: focal lengths must be positive for view {v.names[i]}"
                f" (got {K[0, 0]:g}, {K[1, 1]:g})"
            )
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise DatasetError(f"{_camera_ref(v, i, 'r')}: rotation of view {v.names[i]} is not a proper rotation matrix")


# ------------------------------------------------------------------------------ entry point
def _find_extras(root: Path) -> tuple[Path | None, Path | None]:
    gt = next((root / f"gt_mesh{s}" for s in MESH_SUFFIXES if (root / f"gt_mesh{s}").is_file()), None)
    poses = root / "poses.json"
    return gt, poses if poses.is_file() else None


def camera_lights(root: Path, names: list[str]) -> tuple[np.ndarray | None, str]:
    """Per-view unit light directions in each view's camera axes [N, 3] and their source
    (see the module doc), or (None, "") when the folder records none."""
    root = Path(root)
    txt = root / "light_dirs.txt"
    if txt.is_file():
        l_cam = load_matrix(txt, (len(names), 3), f"light directions (one row x y z per view, {len(names)} views)")
        source = "light_dirs.txt"
    else:
        pj = root / "poses.json"
        if not pj.is_file():
            return None, ""
        try:
            meta = json.loads(pj.read_text())
            cams = meta.get("cameras", []) if isinstance(meta, dict) else meta
            by_name = {str(c["name"]): c for c in cams if isinstance(c, dict) and "light_dir" in c and "name" in c}
        except (json.JSONDecodeError, TypeError, KeyError, AttributeError) as e:
            raise DatasetError(f"{pj}: unreadable ({type(e).__name__}: {e})") from None
        if not by_name or any(n not in by_name for n in names):
            return None, ""  # no lights recorded (or not for every view): NDS's object-fixed lighting
        try:
            l_cam = np.stack([np.asarray(by_name[n]["R"], np.float64) @ np.asarray(by_name[n]["light_dir"], np.float64) for n in names])
        except (KeyError, ValueError) as e:
            raise DatasetError(f"{pj}: camera entries with light_dir need a 3x3 R and a 3-vector light_dir ({e})") from None
        source, txt = "poses.json", pj
    norms = np.linalg.norm(l_cam, axis=1)
    if not np.isfinite(l_cam).all() or (norms < 1e-6).any():
        bad = [names[i] for i in np.nonzero(~np.isfinite(norms) | (norms < 1e-6))[0][:5]]
        raise DatasetError(f"{txt}: light directions must be finite and non-zero (views {bad})")
    return l_cam / norms[:, None], source


def _read_bbox_txt(path: Path) -> np.ndarray:
    b = load_matrix(path, (2, 3), "bounding box (2 rows: min corner, max corner)")
    if not np.isfinite(b).all() or not (b[1] > b[0]).all():
        raise DatasetError(f"{path}: bounding box must be finite with max > min on every axis, got {b.tolist()}")
    return b


def _check_arguments(downscale: float, holdout: int, pixel_offset: float) -> None:
    """ValueError naming the first invalid argument of :func:`load_dataset`."""
    if not (isinstance(downscale, (int, float)) and math.isfinite(downscale) and downscale >= 1):
        raise ValueError(f"downscale must be a number >= 1, got {downscale!r}")
    if holdout < 0 or holdout == 1:
        raise ValueError(f"holdout must be 0 (none) or >= 2 (every k-th view), got {holdout}")
    if not (isinstance(pixel_offset, (int, float)) and math.isfinite(pixel_offset) and abs(pixel_offset) <= 1):
        raise ValueError(f"pixel_offset must be a number of pixels in [-1, 1], got {pixel_offset!r}")


def _view_ids(views: list[int] | None, n_all: int, holdout: int) -> list[int]:
    """The indices of the views to load (all of the ``n_all`` when None), checked."""
    ids = list(range(n_all)) if views is None else [int(i) for i in views]
    if not ids:
        raise ValueError("views must name at least one view")
    if len(set(ids)) != len(ids) or not all(0 <= i < n_all for i in ids):
        raise ValueError(f"views must be distinct indices in [0, {n_all}), got {list(views or [])}")
    if holdout and len(ids) < 2:
        raise ValueError("holdout needs at least two views")
    return ids


def _views_and_cameras(
    v: Views, ids: list[int], pixel_offset: float, downscale: float
) -> tuple[torch.Tensor, torch.Tensor, Cameras, Path]:
    """Images [N, H, W, 3], masks [N, H, W] and cameras of the views ``ids``, resized by ``downscale``
    (principal points moved by ``pixel_offset``), and the folder the masks came from."""
    images_np, masks_np = _load_pixels(v, ids)
    images = torch.from_numpy(images_np)
    masks = torch.from_numpy(masks_np)
    N, H, W = masks.shape
    mask_src = (v.mask_files or v.image_files)[ids[0]].parent
    if not bool((masks > 0.5).any()):
        raise DatasetError(f"{mask_src}: the mask is empty in every view")
    K = np.array(v.K[ids], dtype=np.float64)
    K[:, :2, 2] -= float(pixel_offset)
    cameras = Cameras(K, v.R[ids], v.t[ids], W, H)
    if downscale != 1:
        w2, h2 = max(1, round(W / downscale)), max(1, round(H / downscale))
        binary = v.mask_files is not None
        images, masks, cameras = resize_views(images, masks, cameras, w2, h2, binary_masks=binary)
    return images, masks, cameras, mask_src


def _world_lights(root: Path, v: Views) -> tuple[np.ndarray | None, str]:
    """Unit light directions of all the layout's views in world axes [N, 3] (None: none recorded), their source."""
    lights, light_source = camera_lights(root, v.names)
    if lights is not None:
        lights = np.einsum("nji,nj->ni", np.asarray(v.R, np.float64), lights)  # world = R^T camera
    return lights, light_source


def _bounding_box(root: Path, v: Views, cameras: Cameras, train: Dataset, holdout: int, mask_src: Path) -> tuple[torch.Tensor, str]:
    """The box [2, 3] and where it came from: bbox.txt, the layout's, or estimated from the training masks."""
    if (root / "bbox.txt").is_file():
        bbox, source, bbox_file = _read_bbox_txt(root / "bbox.txt"), "bbox.txt", root / "bbox.txt"
    elif v.bbox is not None:
        bbox, source, bbox_file = v.bbox, v.bbox_source, v.bbox_file
    else:
        bbox = source = bbox_file = None
    if bbox is not None:
        bbox = torch.as_tensor(bbox, dtype=torch.float32)
        if not bool(box_overlaps_image(cameras, bbox).any()):
            raise DatasetError(f"{bbox_file}: the bounding box {bbox.tolist()} projects outside every image")
        return bbox, source
    try:
        bbox = estimate_bbox(train.cameras, train.masks)
    except ValueError as e:
        raise DatasetError(f"{mask_src}: cannot estimate a bounding box from the masks: {e}; add a bbox.txt") from e
    return bbox, "estimated from masks" + (" of the training views" if holdout else "")


def load_dataset(
    path: str | Path,
    downscale: int | float = 1,
    views: list[int] | None = None,
    holdout: int = 0,
    pixel_offset: float = 0.0,
) -> Dataset:
    """Load every image, mask and camera of a capture (the layout auto-detected: see
    :mod:`studio.data.layouts`).

    Args:
        path: the dataset folder (or, for NeRF-synthetic, one ``transforms_*.json``).
        downscale: divide the image size by this factor (>= 1); images and masks are resampled
            with an antialiased filter, the intrinsics follow (:meth:`Cameras.scaled`).
        views: indices into the folder's ordered list of views to load (all when None).
        holdout: when k >= 2, hold out every k-th loaded view (``i % k == 0``) for evaluation:
            the result holds the training views and ``result.heldout`` the others. An estimated
            bbox then uses the training views only.
        pixel_offset: where the cameras put the centre of the top-left pixel, in pixels (x and y
            alike; 0 for calibrated originals), subtracted from every principal point; see the
            module doc ("Pixel convention") for resized data such as DTU at 400x300 (0.375).

    Raises:
        DatasetError: malformed data; the one-line message names the file and the problem.
        ValueError: invalid arguments.
    """
    _check_arguments(downscale, holdout, pixel_offset)
    fmt, src = detect_format(path)
    root = src.parent if src.is_file() else src
    v = READERS[fmt](src)
    _check_cameras(v)
    ids = _view_ids(views, len(v.names), holdout)
    images, masks, cameras, mask_src = _views_and_cameras(v, ids, pixel_offset, downscale)
    gt_mesh, poses_json = _find_extras(root)
    lights, light_source = _world_lights(root, v)
    ds = Dataset(
        images=images, masks=masks, cameras=cameras, bbox=torch.zeros(2, 3), names=[v.names[i] for i in ids],
        format=fmt, root=root, view_ids=ids, gt_mesh=gt_mesh, poses_json=poses_json,
        light_dirs=None if lights is None else torch.as_tensor(lights[ids], dtype=torch.float32), light_source=light_source,
        pixel_offset=float(pixel_offset),
    )
    train, held = ds.split_holdout(holdout) if holdout else (ds, None)
    bbox, source = _bounding_box(root, v, cameras, train, holdout, mask_src)
    train = dataclasses.replace(train, bbox=bbox, bbox_source=source)
    if held is not None:
        held = dataclasses.replace(held, bbox=bbox, bbox_source=source)
        train.heldout = held
    return train
