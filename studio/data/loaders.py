"""Load a multi-view capture from disk, auto-detecting its layout.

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
(:func:`studio.data.bbox.estimate_bbox`). NeRF-synthetic and alpha-masked COLMAP images are
composited onto black (``rgb * alpha``), since their colour under alpha = 0 is arbitrary; NDS
images are used as stored (NDS and ``studio.data.synth`` write the colour over black already,
antialiased edges included), as are images whose masks come from files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Sequence

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn.functional as F

from studio.cameras import Cameras, decompose_projection, wxyz_to_rotmat
from studio.data.bbox import box_overlaps_image, estimate_bbox
from studio.data.dataset import Dataset, DatasetError

SUPPORTED_LAYOUTS = (
    "NDS (views/*.png + views/<stem>_k.txt, _r.txt, _t.txt), "
    "IDR/NeuS (image/, mask/, cameras_sphere.npz), "
    "NeRF-synthetic (transforms_train.json), "
    "COLMAP text model (cameras.txt + images.txt in ., sparse/0/ or sparse/; images/, masks/)"
)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")


@dataclasses.dataclass
class _Views:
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


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def _list_images(folder: Path, suffixes: Sequence[str] = IMAGE_SUFFIXES) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes), key=_natural_key)


def _loadtxt(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing {what} file")
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except Exception as e:  # noqa: BLE001 - numpy raises several types for bad text
        raise DatasetError(f"{path}: unreadable {what} ({e})") from e
    if a.size != math.prod(shape):
        raise DatasetError(f"{path}: expected {'x'.join(map(str, shape))} values for the {what}, got {a.size}")
    return a.reshape(shape)


# ------------------------------------------------------------------------- layout readers
def _read_nds(root: Path) -> _Views:
    vdir = root / "views"
    images = _list_images(vdir, (".png",))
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
        k = _loadtxt(vdir / f"{s}_k.txt", (3, 3), "camera intrinsics")
        if not np.isfinite(k).all() or abs(k[2, 2]) < 1e-12:
            raise DatasetError(f"{vdir / (s + '_k.txt')}: invalid intrinsics (non-finite or K[2,2] = 0)")
        K.append(k / k[2, 2])
        R.append(_loadtxt(vdir / f"{s}_r.txt", (3, 3), "camera rotation"))
        t.append(_loadtxt(vdir / f"{s}_t.txt", (3,), "camera translation"))
        refs.append(str(vdir / f"{s}_[krt].txt"))
    return _Views([p.stem for p in images], images, None, np.stack(K), np.stack(R), np.stack(t), refs,
                  no_alpha_hint="the NDS layout stores the mask in alpha")


def _idr_npz(root: Path) -> Path | None:
    for name in ("cameras_sphere.npz", "cameras.npz"):
        if (root / name).is_file():
            return root / name
    return None


def _read_idr(root: Path) -> _Views:
    npz_path = _idr_npz(root)
    assert npz_path is not None
    images = _list_images(root / "image")
    if not images:
        raise DatasetError(f"{root / 'image'}: no images")
    if not (root / "mask").is_dir():
        raise DatasetError(f"{root / 'mask'}: missing mask folder (IDR/NeuS layout needs image/ and mask/)")
    masks = _list_images(root / "mask")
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
    views = _Views([p.stem for p in images], images, masks, np.stack(K), np.stack(R), np.stack(t), refs)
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


def _read_blender(json_path: Path) -> _Views:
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
    H, W = _image_size(files[0])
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
    return _Views(names, files, None, cams.K.numpy(), cams.R.numpy(), cams.t.numpy(), refs,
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


def _read_colmap(root: Path) -> _Views:
    mdir = _colmap_model_dir(root)
    assert mdir is not None
    cam_path, img_path = mdir / "cameras.txt", mdir / "images.txt"
    cams: dict[int, tuple[np.ndarray, int, int]] = {}
    for lineno, ln in _colmap_lines(cam_path):
        tok = ln.split()
        if not tok:
            continue
        where = f"{cam_path} line {lineno}"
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
        cams[cid] = (K, w, h)
    if not cams:
        raise DatasetError(f"{cam_path}: no cameras")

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
    entries.sort(key=lambda e: _natural_key(Path(e[0])))

    sizes = {(cams[e[3]][1], cams[e[3]][2]) for e in entries}
    if len(sizes) > 1:
        raise DatasetError(
            f"{cam_path}: the images' cameras have different sizes {sorted(sizes)}; one image size is supported"
        )
    idir, mdir_ = root / "images", root / "masks"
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
    if extra:  # never a silently partial dataset
        raise DatasetError(
            f"{extra[0]}: image without a camera in {img_path} ({len(extra)} such); remove unregistered images"
        )
    masks = None
    if mdir_.is_dir():
        masks = []
        for name, *_ in entries:
            cands = [mdir_ / name, mdir_ / (name + ".png"), (mdir_ / name).with_suffix(".png")]
            m = next((c for c in cands if c.is_file()), None)
            if m is None:
                looked = ", ".join(c.name for c in cands)
                raise DatasetError(f"{cands[1]}: missing mask for image {name} (looked for {looked})")
            masks.append(m)
        n_masks = sum(1 for p in mdir_.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if n_masks != len(entries):
            raise DatasetError(f"{mdir_}: {n_masks} masks for {len(entries)} images in {img_path}")
    names = [Path(e[0]).stem for e in entries]
    K = np.stack([cams[e[3]][0] for e in entries])
    return _Views(names, files, masks, K, np.stack([e[1] for e in entries]), np.stack([e[2] for e in entries]),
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


# ------------------------------------------------------------------------------ images
def _image_size(path: Path) -> tuple[int, int]:
    """(H, W) without decoding the pixels."""
    try:
        shape = iio.improps(path).shape
    except Exception as e:  # noqa: BLE001 - imageio raises plugin-specific errors
        raise DatasetError(f"{path}: unreadable image ({type(e).__name__}: {e})") from e
    return int(shape[0]), int(shape[1])


def _read_image(path: Path) -> np.ndarray:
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


def _rgb(a: np.ndarray) -> np.ndarray:
    c = a.shape[2]
    return np.repeat(a[..., :1], 3, 2) if c <= 2 else a[..., :3]


def _mask_values(a: np.ndarray) -> np.ndarray:
    """A mask file's foreground as {0, 1}: grey level (mean of RGB) > 0.5 (127 of 255)."""
    g = a[..., 0] if a.shape[2] <= 2 else a[..., :3].mean(2)
    return (g > 0.5).astype(np.float32)


def _load_pixels(v: _Views, ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Decode the views ``ids``: images [n, H, W, 3] and masks [n, H, W], float32."""
    images = masks = None
    for j, i in enumerate(ids):
        a = _read_image(v.image_files[i])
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
            images[j] = _rgb(a) * masks[j][..., None] if v.composite else _rgb(a)
        else:
            m = _read_image(v.mask_files[i])
            if m.shape[:2] != (H, W):
                raise DatasetError(
                    f"{v.mask_files[i]}: mask is {m.shape[1]}x{m.shape[0]} but image {v.image_files[i].name} is {W}x{H}"
                )
            images[j] = _rgb(a)
            masks[j] = _mask_values(m)
    return images, masks


def _camera_ref(v: _Views, i: int, part: str) -> str:
    """The file holding ``part`` ('k', 'r' or 't') of camera i (NDS keeps one file per part)."""
    return v.camera_refs[i].replace("[krt]", part)


def _check_cameras(v: _Views) -> None:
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


def resize_views(images: torch.Tensor, masks: torch.Tensor, cameras: Cameras, width: int, height: int,
                 binary_masks: bool) -> tuple[torch.Tensor, torch.Tensor, Cameras]:
    """Resize images [N, H, W, 3] and masks [N, H, W] with antialiased (area-like) filtering and
    rescale the intrinsics to match. Binary masks are thresholded at 0.5 after filtering."""
    size = (height, width)
    img = F.interpolate(images.permute(0, 3, 1, 2), size=size, mode="bilinear", antialias=True, align_corners=False)
    msk = F.interpolate(masks[:, None], size=size, mode="bilinear", antialias=True, align_corners=False)[:, 0]
    msk = (msk > 0.5).float() if binary_masks else msk.clamp(0, 1)
    return img.permute(0, 2, 3, 1).clamp(0, 1).contiguous(), msk.contiguous(), cameras.scaled(width, height)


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
        l_cam = _loadtxt(txt, (len(names), 3), f"light directions (one row x y z per view, {len(names)} views)")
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
    b = _loadtxt(path, (2, 3), "bounding box (2 rows: min corner, max corner)")
    if not np.isfinite(b).all() or not (b[1] > b[0]).all():
        raise DatasetError(f"{path}: bounding box must be finite with max > min on every axis, got {b.tolist()}")
    return b


def load_dataset(
    path: str | Path,
    downscale: int | float = 1,
    views: list[int] | None = None,
    holdout: int = 0,
    pixel_offset: float = 0.0,
) -> Dataset:
    """Load every image, mask and camera of a capture (layout auto-detected, see the module doc).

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
    if not (isinstance(downscale, (int, float)) and math.isfinite(downscale) and downscale >= 1):
        raise ValueError(f"downscale must be a number >= 1, got {downscale!r}")
    if holdout < 0 or holdout == 1:
        raise ValueError(f"holdout must be 0 (none) or >= 2 (every k-th view), got {holdout}")
    if not (isinstance(pixel_offset, (int, float)) and math.isfinite(pixel_offset) and abs(pixel_offset) <= 1):
        raise ValueError(f"pixel_offset must be a number of pixels in [-1, 1], got {pixel_offset!r}")
    fmt, src = detect_format(path)
    root = src.parent if src.is_file() else src
    reader = {"nds": _read_nds, "idr": _read_idr, "blender": _read_blender, "colmap": _read_colmap}[fmt]
    v = reader(src)
    n_all = len(v.names)
    _check_cameras(v)

    ids = list(range(n_all)) if views is None else [int(i) for i in views]
    if not ids:
        raise ValueError("views must name at least one view")
    if len(set(ids)) != len(ids) or not all(0 <= i < n_all for i in ids):
        raise ValueError(f"views must be distinct indices in [0, {n_all}), got {list(views or [])}")
    if holdout and len(ids) < 2:
        raise ValueError("holdout needs at least two views")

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

    gt_mesh, poses_json = _find_extras(root)
    lights, light_source = camera_lights(root, v.names)
    if lights is not None:
        lights = np.einsum("nji,nj->ni", np.asarray(v.R, np.float64), lights)  # world = R^T camera
    ds = Dataset(
        images=images, masks=masks, cameras=cameras, bbox=torch.zeros(2, 3), names=[v.names[i] for i in ids],
        format=fmt, root=root, view_ids=ids, gt_mesh=gt_mesh, poses_json=poses_json,
        light_dirs=None if lights is None else torch.as_tensor(lights[ids], dtype=torch.float32), light_source=light_source,
        pixel_offset=float(pixel_offset),
    )
    train, held = ds.split_holdout(holdout) if holdout else (ds, None)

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
    else:
        try:
            bbox = estimate_bbox(train.cameras, train.masks)
        except ValueError as e:
            raise DatasetError(f"{mask_src}: cannot estimate a bounding box from the masks: {e}; add a bbox.txt") from e
        source = "estimated from masks" + (" of the training views" if holdout else "")
    train = dataclasses.replace(train, bbox=bbox, bbox_source=source)
    if held is not None:
        held = dataclasses.replace(held, bbox=bbox, bbox_source=source)
        train.heldout = held
    return train
