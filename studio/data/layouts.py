"""The layout readers of :func:`studio.data.loaders.load_dataset`: :func:`detect_format` names a
dataset's layout, and its reader (:data:`READERS`) lists the files and reads the full-resolution
cameras into a :class:`Views`, decoding no pixels.

Supported layouts (checked in this order; the first that matches wins):

``nds``
    ``views/<stem>.png`` (RGBA, alpha = mask) with ``views/<stem>_k.txt`` (3x3 K),
    ``views/<stem>_r.txt`` (3x3 ``R_camera_world``) and ``views/<stem>_t.txt`` (3 values).
``idr``
    IDR / NeuS: ``image/*.png``, ``mask/*.png`` (foreground > 127, paired by sorted order) and
    ``cameras_sphere.npz`` (or ``cameras.npz``). The cameras stay in world units:
    ``world_mat_i`` alone is decomposed, and the bbox is the cube [-1, 1]^3 mapped by
    ``scale_mat_0`` (``world_mat_i @ scale_mat_i`` would be the normalized unit-sphere space).
``blender``
    NeRF-synthetic: ``transforms_train.json`` (else ``transforms.json``, ``transforms_val.json``,
    ``transforms_test.json``; or pass the json file itself to pick a split),
    ``camera_angle_x`` (horizontal field of view), ``frames[i].file_path`` (``.png`` appended
    when missing) and ``frames[i].transform_matrix`` (OpenGL camera-to-world). RGBA images,
    alpha = mask; the principal point is the image centre, ((W - 1) / 2, (H - 1) / 2).
``colmap``
    COLMAP text model ``cameras.txt`` + ``images.txt`` (in the folder, ``sparse/0/`` or
    ``sparse/``), images in ``images/``, masks in ``masks/`` (``<name>``, ``<name>.png`` or
    ``<stem>.png``; without ``masks/`` the images' alpha is the mask). PINHOLE and
    SIMPLE_PINHOLE cameras; SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV only with all distortion
    coefficients 0. COLMAP puts the centre of the top-left pixel at (0.5, 0.5), so 0.5 is
    subtracted from its principal point to reach our convention (centre at (0, 0)).

How the pixels are decoded (alpha masks, compositing onto black), the lights, the pixel
convention and the bounding box: :mod:`studio.data.loaders`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from studio.cameras import Cameras, decompose_projection, wxyz_to_rotmat
from studio.data.dataset import DatasetError
from studio.data.images import IMAGE_SUFFIXES, image_size, list_images, load_matrix, natural_key

SUPPORTED_LAYOUTS = (
    "NDS (views/*.png + views/<stem>_k.txt, _r.txt, _t.txt), "
    "IDR/NeuS (image/, mask/, cameras_sphere.npz), "
    "NeRF-synthetic (transforms_train.json), "
    "COLMAP text model (cameras.txt + images.txt in ., sparse/0/ or sparse/; images/, masks/)"
)


@dataclasses.dataclass
class Views:
    """What a layout reader finds: files and full-resolution cameras, nothing decoded yet."""

    names: list[str]
    image_files: list[Path]
    mask_files: list[Path] | None  # None: the mask is the image's alpha channel
    K: np.ndarray  # [N, 3, 3]
    R: np.ndarray  # [N, 3, 3]
    t: np.ndarray  # [N, 3]
    camera_refs: list[str]  # per view, the camera's file (and entry) for error messages
    size: tuple[int, int] | None = None  # (W, H) the cameras are calibrated for, when stated
    bbox: np.ndarray | None = None
    bbox_source: str = ""
    bbox_file: Path | None = None
    no_alpha_hint: str = ""
    composite: bool = False  # alpha masks: multiply the colour by alpha (onto black)


# ------------------------------------------------------------------------- layout readers
def _read_nds(root: Path) -> Views:
    vdir = root / "views"
    images = list_images(vdir, (".png",))
    cam_stems = {p.name[: -len("_k.txt")] for p in vdir.glob("*_k.txt")}
    img_stems = {p.stem for p in images}
    orphans = sorted(cam_stems - img_stems)
    if orphans:
        first = vdir / (orphans[0] + "_k.txt")
        raise DatasetError(f"{first}: camera without an image {orphans[0]}.png ({len(orphans)} such)")
    if not images:
        raise DatasetError(f"{vdir}: no .png images")
    K, R, t, refs = [], [], [], []
    for p in images:
        s = p.stem
        k = load_matrix(vdir / f"{s}_k.txt", (3, 3), "camera intrinsics")
        if not np.isfinite(k).all() or abs(k[2, 2]) < 1e-12:
            raise DatasetError(f"{vdir / (s + '_k.txt')}: invalid intrinsics (non-finite or K[2,2] = 0)")
        K.append(k / k[2, 2])
        R.append(load_matrix(vdir / f"{s}_r.txt", (3, 3), "camera rotation"))
        t.append(load_matrix(vdir / f"{s}_t.txt", (3,), "camera translation"))
        refs.append(str(vdir / f"{s}_[krt].txt"))
    return Views([p.stem for p in images], images, None, np.stack(K), np.stack(R), np.stack(t), refs,
                  no_alpha_hint="the NDS layout stores the mask in alpha")


def _idr_npz(root: Path) -> Path | None:
    for name in ("cameras_sphere.npz", "cameras.npz"):
        if (root / name).is_file():
            return root / name
    return None


def _read_idr(root: Path) -> Views:
    npz_path = _idr_npz(root)
    assert npz_path is not None
    images = list_images(root / "image")
    if not images:
        raise DatasetError(f"{root / 'image'}: no images")
    if not (root / "mask").is_dir():
        raise DatasetError(f"{root / 'mask'}: missing mask folder (IDR/NeuS layout needs image/ and mask/)")
    masks = list_images(root / "mask")
    if len(masks) != len(images):
        raise DatasetError(f"{root / 'mask'}: {len(masks)} masks for {len(images)} images in {root / 'image'}")
    try:
        with np.load(npz_path) as z:
            mats = {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
    except Exception as e:  # noqa: BLE001 - zipfile/pickle errors vary
        raise DatasetError(f"{npz_path}: unreadable camera file ({e})") from e
    n_cams = len([k for k in mats if re.fullmatch(r"world_mat_\d+", k)])
    if n_cams != len(images):
        raise DatasetError(f"{npz_path}: {n_cams} cameras (world_mat_*) for {len(images)} images in {root / 'image'}")
    K, R, t, refs = [], [], [], []
    for i, img in enumerate(images):
        key = f"world_mat_{i}"
        if key not in mats:
            raise DatasetError(f"{npz_path}: no {key} for {img.name}")
        P = mats[key]
        if P.shape not in ((4, 4), (3, 4)) or not np.isfinite(P).all():
            raise DatasetError(f"{npz_path}: {key} is not a finite 3x4 or 4x4 matrix")
        k, r, tt = decompose_projection(P[:3])
        K.append(k), R.append(r), t.append(tt), refs.append(f"{npz_path} ({key})")
    views = Views([p.stem for p in images], images, masks, np.stack(K), np.stack(R), np.stack(t), refs)
    if "scale_mat_0" in mats:
        S = mats["scale_mat_0"]
        if S.shape != (4, 4) or not np.isfinite(S).all():
            raise DatasetError(f"{npz_path}: scale_mat_0 is not a finite 4x4 matrix")
        cube = np.array([[x, y, z, 1.0] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        c = cube @ S.T
        c = c[:, :3] / c[:, 3:]
        views.bbox = np.stack([c.min(0), c.max(0)])
        views.bbox_source = f"cube [-1,1]^3 mapped by scale_mat_0 of {npz_path.name}"
        views.bbox_file = npz_path
    return views


def _blender_json(root: Path) -> Path | None:
    if root.is_file():
        return root
    for name in ("transforms_train.json", "transforms.json", "transforms_val.json", "transforms_test.json"):
        if (root / name).is_file():
            return root / name
    others = sorted(root.glob("transforms*.json"))
    return others[0] if others else None


def _read_blender(json_path: Path) -> Views:
    root = json_path.parent
    try:
        meta = json.loads(json_path.read_text())
    except Exception as e:  # noqa: BLE001 - OSError, UnicodeError, JSONDecodeError
        raise DatasetError(f"{json_path}: unreadable JSON ({e})") from e
    if not isinstance(meta, dict) or "camera_angle_x" not in meta:
        raise DatasetError(f"{json_path}: no camera_angle_x (horizontal field of view)")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{json_path}: no frames")
    files, c2w = [], []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or "file_path" not in fr:
            raise DatasetError(f"{json_path}: frame {i} has no file_path")
        rel = str(fr["file_path"])
        p = root / rel
        if not p.is_file() and p.suffix.lower() not in IMAGE_SUFFIXES:
            p = root / (rel + ".png")
        if not p.is_file():
            raise DatasetError(f"{json_path}: frame {i} image {rel} not found ({p})")
        try:
            m = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{json_path}: frame {i} ({rel}) has no valid transform_matrix") from e
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise DatasetError(f"{json_path}: frame {i} ({rel}) transform_matrix is not a finite 4x4 matrix")
        files.append(p), c2w.append(m)
    H, W = image_size(files[0])
    fov_x = _finite_float(meta["camera_angle_x"], json_path, "camera_angle_x")
    fx = 0.5 * W / math.tan(0.5 * fov_x)
    fy = fx
    if "camera_angle_y" in meta:
        fy = 0.5 * H / math.tan(0.5 * _finite_float(meta["camera_angle_y"], json_path, "camera_angle_y"))
    if not (fov_x > 0 and fx > 0 and fy > 0):
        raise DatasetError(f"{json_path}: invalid field of view (camera_angle_x = {fov_x})")
    K = np.array([[fx, 0, (W - 1) / 2], [0, fy, (H - 1) / 2], [0, 0, 1]])
    cams = Cameras.from_opengl_c2w(torch.as_tensor(np.stack(c2w)), torch.as_tensor(K), W, H)
    refs = [f"{json_path} (frame {i})" for i in range(len(files))]
    names = [p.stem for p in files]
    return Views(names, files, None, cams.K.numpy(), cams.R.numpy(), cams.t.numpy(), refs,
                  no_alpha_hint="NeRF-synthetic images store the mask in alpha", composite=True)


def _finite_float(x, path: Path, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        v = float("nan")
    if not math.isfinite(v):
        raise DatasetError(f"{path}: {what} is not a finite number")
    return v


# COLMAP camera models: number of (focal, principal point) parameters, number of distortion ones.
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": (3, 0),
    "PINHOLE": (4, 0),
    "SIMPLE_RADIAL": (3, 1),
    "RADIAL": (3, 2),
    "OPENCV": (4, 4),
    "FULL_OPENCV": (4, 8),
}


def _colmap_model_dir(root: Path) -> Path | None:
    for d in (root, root / "sparse" / "0", root / "sparse"):
        if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
            return d
    return None


def _colmap_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: unreadable ({e})") from e
    return [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if not ln.lstrip().startswith("#")]


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _colmap_camera(tok: list[str], where: str) -> tuple[int, np.ndarray, int, int]:
    """One line of cameras.txt, split: camera id, K [3, 3] in our pixel convention, width, height."""
    if len(tok) < 4:
        raise DatasetError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
    model = tok[1].upper()
    if model not in _COLMAP_MODELS:
        raise DatasetError(
            f"{where}: camera model {model} is not supported (use PINHOLE; run `colmap image_undistorter` first)"
        )
    n_k, n_dist = _COLMAP_MODELS[model]
    try:
        cid, w, h = int(tok[0]), int(tok[2]), int(tok[3])
        params = np.array([float(x) for x in tok[4:]])
    except ValueError as e:
        raise DatasetError(f"{where}: unreadable camera line ({e})") from e
    if len(params) != n_k + n_dist:
        raise DatasetError(f"{where}: {model} needs {n_k + n_dist} parameters, got {len(params)}")
    if not np.isfinite(params).all():
        raise DatasetError(f"{where}: non-finite camera parameters")
    if np.any(params[n_k:] != 0):
        raise DatasetError(
            f"{where}: {model} camera has non-zero distortion;"
            " run `colmap image_undistorter` first and load its output (PINHOLE)"
        )
    if n_k == 3:
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    else:
        fx, fy, cx, cy = params[:4]
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])  # COLMAP pixel centres at +0.5
    return cid, K, w, h


def _colmap_cameras(cam_path: Path) -> dict[int, tuple[np.ndarray, int, int]]:
    """cameras.txt: camera id -> (K [3, 3] in our pixel convention, width, height)."""
    cams: dict[int, tuple[np.ndarray, int, int]] = {}
    for lineno, ln in _colmap_lines(cam_path):
        tok = ln.split()
        if not tok:
            continue
        cid, K, w, h = _colmap_camera(tok, f"{cam_path} line {lineno}")
        cams[cid] = (K, w, h)
    if not cams:
        raise DatasetError(f"{cam_path}: no cameras")
    return cams


def _colmap_images(img_path: Path, cams: dict, cam_path: Path) -> list[tuple[str, np.ndarray, np.ndarray, int, str]]:
    """images.txt: per image (name, R [3, 3], t [3], camera id, the line for messages), in natural name order."""
    entries = []
    expect_points = False
    for lineno, ln in _colmap_lines(img_path):
        tok = ln.split()
        if expect_points:  # the POINTS2D line, possibly empty; all numbers, unlike an image line
            expect_points = False
            if not tok or _is_number(tok[-1]):
                continue
        if not tok:
            continue
        where = f"{img_path} line {lineno}"
        if len(tok) < 10:
            raise DatasetError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        try:
            q = np.array([float(x) for x in tok[1:5]])
            tt = np.array([float(x) for x in tok[5:8]])
            cid = int(tok[8])
        except ValueError as e:
            raise DatasetError(f"{where}: unreadable image line ({e})") from e
        name = " ".join(tok[9:])
        if cid not in cams:
            raise DatasetError(f"{where}: image {name} uses camera {cid}, which is not in {cam_path.name}")
        if not (np.isfinite(q).all() and np.isfinite(tt).all()) or np.linalg.norm(q) < 1e-12:
            raise DatasetError(f"{where}: image {name} has a non-finite pose")
        entries.append((name, wxyz_to_rotmat(q), tt, cid, where))
        expect_points = True
    if not entries:
        raise DatasetError(f"{img_path}: no images")
    entries.sort(key=lambda e: natural_key(Path(e[0])))
    return entries


def _colmap_image_files(idir: Path, entries: list, img_path: Path) -> list[Path]:
    """The image of every entry in ``idir``; no image on disk may lack a camera (never a silently partial dataset)."""
    if not idir.is_dir():
        raise DatasetError(f"{idir}: missing image folder (COLMAP layout needs images/)")
    files = []
    for name, _, _, _, where in entries:
        p = idir / name
        if not p.is_file():
            raise DatasetError(f"{p}: missing image listed in {where}")
        files.append(p)
    listed = {p.resolve() for p in files}
    on_disk = (p for p in idir.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    extra = sorted(p for p in on_disk if p.resolve() not in listed)
    if extra:
        raise DatasetError(
            f"{extra[0]}: image without a camera in {img_path} ({len(extra)} such); remove unregistered images"
        )
    return files


def _colmap_mask_files(mdir: Path, entries: list, img_path: Path) -> list[Path]:
    """The mask of every entry in ``mdir`` (``<name>``, ``<name>.png`` or ``<stem>.png``), one per image."""
    masks = []
    for name, *_ in entries:
        cands = [mdir / name, mdir / (name + ".png"), (mdir / name).with_suffix(".png")]
        m = next((c for c in cands if c.is_file()), None)
        if m is None:
            looked = ", ".join(c.name for c in cands)
            raise DatasetError(f"{cands[1]}: missing mask for image {name} (looked for {looked})")
        masks.append(m)
    n_masks = sum(1 for p in mdir.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if n_masks != len(entries):
        raise DatasetError(f"{mdir}: {n_masks} masks for {len(entries)} images in {img_path}")
    return masks


def _read_colmap(root: Path) -> Views:
    mdir = _colmap_model_dir(root)
    assert mdir is not None
    cam_path, img_path = mdir / "cameras.txt", mdir / "images.txt"
    cams = _colmap_cameras(cam_path)
    entries = _colmap_images(img_path, cams, cam_path)
    sizes = {(cams[e[3]][1], cams[e[3]][2]) for e in entries}
    if len(sizes) > 1:
        raise DatasetError(
            f"{cam_path}: the images' cameras have different sizes {sorted(sizes)}; one image size is supported"
        )
    files = _colmap_image_files(root / "images", entries, img_path)
    masks = _colmap_mask_files(root / "masks", entries, img_path) if (root / "masks").is_dir() else None
    names = [Path(e[0]).stem for e in entries]
    K = np.stack([cams[e[3]][0] for e in entries])
    return Views(names, files, masks, K, np.stack([e[1] for e in entries]), np.stack([e[2] for e in entries]),
                  [e[4] for e in entries], size=sizes.pop(),
                  no_alpha_hint="there is no masks/ folder, so the mask must be the alpha channel",
                  composite=True)


# ------------------------------------------------------------------------------ detection
def detect_format(path: str | Path) -> tuple[str, Path]:
    """(layout name, the folder or file to read) for a dataset path; DatasetError if unknown."""
    root = Path(path)
    if root.is_file() and root.suffix == ".json":
        return "blender", root
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder")
    if (root / "views").is_dir() and any((root / "views").glob("*_k.txt")):
        return "nds", root
    if (root / "image").is_dir() and _idr_npz(root) is not None:
        return "idr", root
    js = _blender_json(root)
    if js is not None:
        return "blender", js
    if _colmap_model_dir(root) is not None:
        return "colmap", root
    # Near misses get a specific message.
    for d in (root, root / "sparse" / "0", root / "sparse"):
        if (d / "cameras.bin").is_file() or (d / "images.bin").is_file():
            raise DatasetError(
                f"{d / 'cameras.bin'}: binary COLMAP model; convert it with"
                f" `colmap model_converter --input_path {d} --output_path {d} --output_type TXT`"
            )
    if (root / "views").is_dir():
        raise DatasetError(
            f"{root / 'views'}: no camera files <stem>_k.txt (NDS layout); supported layouts: {SUPPORTED_LAYOUTS}"
        )
    if (root / "image").is_dir():
        raise DatasetError(
            f"{root / 'cameras_sphere.npz'}: missing (IDR/NeuS layout); supported layouts: {SUPPORTED_LAYOUTS}"
        )
    if (root / "images").is_dir():
        raise DatasetError(
            f"{root / 'cameras.txt'}: no COLMAP text model in ., sparse/0/ or sparse/;"
            f" supported layouts: {SUPPORTED_LAYOUTS}"
        )
    found = ", ".join(sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir())[:8]) or "nothing"
    raise DatasetError(f"{root}: unknown dataset layout (found {found}); supported layouts: {SUPPORTED_LAYOUTS}")


READERS: dict[str, Callable[[Path], Views]] = {
    "nds": _read_nds, "idr": _read_idr, "blender": _read_blender, "colmap": _read_colmap,
}
"""Layout name (as :func:`detect_format` returns it) -> reader of the folder or file it returns."""
