"""Tests of studio.data: every layout round-trips known cameras, bad input fails loudly.

The synthetic datasets are written here from first principles (numpy projection, scipy
quaternions, analytic ray-sphere masks), so the loaders are checked against an independent
reference, never against their own output.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from studio.data import Dataset, DatasetError, estimate_bbox, load_dataset
from studio.data.info import run_info

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

W, H = 96, 72
K_GENERAL = np.array([[90.0, 0.0, 45.3], [0.0, 86.0, 37.2], [0.0, 0.0, 1.0]])  # non-square, off-centre
K_CENTRED = np.array([[90.0, 0.0, (W - 1) / 2], [0.0, 90.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
SPHERE_C, SPHERE_R = np.array([0.1, -0.05, 0.2]), 0.6


# ------------------------------------------------------------------ independent reference
def look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV R_camera_world, t for a camera at ``eye`` looking at ``target`` (world z up)."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def project(K, R, t, X):
    """[P, 3] world points -> [P, 2] pixels, x ~ K (R X + t)."""
    x = (K @ (R @ X.T + t[:, None])).T
    return x[:, :2] / x[:, 2:]


def make_scene(K, n=12, full_sphere=False, seed=0):
    rng = np.random.default_rng(seed)
    if full_sphere:  # Fibonacci directions
        i = np.arange(n) + 0.5
        phi, cos_t = i * math.pi * (3 - math.sqrt(5)), 1 - 2 * i / n
        dirs = np.stack([np.cos(phi) * np.sqrt(1 - cos_t**2), np.sin(phi) * np.sqrt(1 - cos_t**2), cos_t], 1)
    else:
        az = np.linspace(0, 2 * math.pi, n, endpoint=False)
        el = np.radians(rng.uniform(-30, 50, n))
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    Rs, ts, rgbs, masks = [], [], [], []
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3)
    for d in dirs:
        eye = 3.5 * d + rng.normal(0, 0.05, 3)
        R, t = look_at(eye, np.array([0.05, 0.0, 0.1]))
        ray = (R.T @ np.linalg.solve(K, pix.T)).T  # world directions through pixel centres
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        oc = eye - SPHERE_C
        b = ray @ oc
        hit = (b**2 - (oc @ oc - SPHERE_R**2)) > 0
        m = hit.reshape(H, W)
        rgb = np.stack([uu / W, vv / H, 0.3 + 0.4 * m], -1)
        rgbs.append((rgb * 255).round().astype(np.uint8))
        masks.append(m)
        Rs.append(R), ts.append(t)
    return dict(K=K, R=np.stack(Rs), t=np.stack(ts), rgb=np.stack(rgbs), mask=np.stack(masks))


@pytest.fixture(scope="module")
def scene():
    return make_scene(K_GENERAL)


@pytest.fixture(scope="module")
def scene_centred():
    return make_scene(K_CENTRED, n=10, seed=1)


def rgba(sc, i):
    return np.concatenate([sc["rgb"][i], (sc["mask"][i] * 255).astype(np.uint8)[..., None]], -1)


# ------------------------------------------------------------------------------ writers
def write_nds(root: Path, sc, bbox=None) -> Path:
    (root / "views").mkdir(parents=True)
    for i in range(len(sc["R"])):
        iio.imwrite(root / "views" / f"cam{i:03d}.png", rgba(sc, i))
        np.savetxt(root / "views" / f"cam{i:03d}_k.txt", sc["K"])
        np.savetxt(root / "views" / f"cam{i:03d}_r.txt", sc["R"][i])
        np.savetxt(root / "views" / f"cam{i:03d}_t.txt", sc["t"][i])
    if bbox is not None:
        np.savetxt(root / "bbox.txt", np.asarray(bbox))
    return root


IDR_SCALE = np.array([[0.9, 0, 0, 0.1], [0, 0.9, 0, -0.05], [0, 0, 0.9, 0.2], [0, 0, 0, 1.0]])


def write_idr(root: Path, sc, scale_mat=IDR_SCALE) -> Path:
    (root / "image").mkdir(parents=True)
    (root / "mask").mkdir()
    mats = {}
    for i in range(len(sc["R"])):
        iio.imwrite(root / "image" / f"{i:06d}.png", sc["rgb"][i])
        m = (sc["mask"][i] * 255).astype(np.uint8)
        iio.imwrite(root / "mask" / f"{i:03d}.png", np.repeat(m[..., None], 3, -1))  # 3-channel, as NeuS
        P = 2.5 * sc["K"] @ np.concatenate([sc["R"][i], sc["t"][i][:, None]], 1)  # any projective scale
        mats[f"world_mat_{i}"] = np.vstack([P, [0, 0, 0, 1]])
        mats[f"scale_mat_{i}"] = scale_mat
    np.savez(root / "cameras_sphere.npz", **mats)
    return root


def write_blender(root: Path, sc) -> Path:
    K = sc["K"]
    assert np.isclose(K[0, 0], K[1, 1]) and np.isclose(K[0, 2], (W - 1) / 2)
    (root / "train").mkdir(parents=True)
    frames = []
    for i in range(len(sc["R"])):
        iio.imwrite(root / "train" / f"r_{i}.png", rgba(sc, i))
        R, t = sc["R"][i], sc["t"][i]
        c2w = np.eye(4)
        c2w[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])  # OpenCV -> OpenGL camera axes
        c2w[:3, 3] = -R.T @ t
        frames.append({"file_path": f"./train/r_{i}", "transform_matrix": c2w.tolist()})
    meta = {"camera_angle_x": 2 * math.atan(W / (2 * K[0, 0])), "frames": frames}
    (root / "transforms_train.json").write_text(json.dumps(meta))
    return root


def write_colmap(root: Path, sc, model="PINHOLE", extra=(), mask_suffix=".png") -> Path:
    K = sc["K"]
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    model_dir = root / "sparse" / "0"
    model_dir.mkdir(parents=True)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5  # COLMAP: pixel centre at 0.5
    params = {"PINHOLE": [fx, fy, cx, cy], "OPENCV": [fx, fy, cx, cy, *(list(extra) or [0, 0, 0, 0])],
              "SIMPLE_RADIAL": [fx, cx, cy, *(list(extra) or [0])]}.get(model, [fx, fy, cx, cy, *extra])
    (model_dir / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 {model} {W} {H} " + " ".join(f"{p:.10f}" for p in params) + "\n"
    )
    lines = ["# Image list with two lines of data per image:"]
    order = np.random.default_rng(3).permutation(len(sc["R"]))  # COLMAP ids are in arbitrary order
    for j, i in enumerate(order):
        name = f"img_{i:02d}.png"
        iio.imwrite(root / "images" / name, sc["rgb"][i])
        iio.imwrite(root / "masks" / (name + mask_suffix if mask_suffix else name), (sc["mask"][i] * 255).astype(np.uint8))
        x, y, z, w = Rotation.from_matrix(sc["R"][i]).as_quat()
        t = sc["t"][i]
        lines.append(f"{j + 1} {w:.12f} {x:.12f} {y:.12f} {z:.12f} {t[0]:.12f} {t[1]:.12f} {t[2]:.12f} 1 {name}")
        lines.append("" if j % 2 else "10.5 20.5 -1 30.0 40.0 7")  # POINTS2D, empty for some
    (model_dir / "images.txt").write_text("\n".join(lines) + "\n")
    return root


WRITERS = {"nds": write_nds, "idr": write_idr, "colmap": write_colmap, "blender": write_blender}


def points(n=50, seed=0):
    return np.random.default_rng(seed).uniform(-0.7, 0.7, (n, 3))


def assert_cameras_match(ds: Dataset, sc, atol=2e-3):
    X = points()
    uv, z = ds.cameras.project(torch.tensor(X, dtype=torch.float32))
    for i in range(len(ds)):
        j = ds.view_ids[i]
        ref = project(sc["K"], sc["R"][j], sc["t"][j], X)
        np.testing.assert_allclose(uv[i].numpy(), ref, atol=atol, err_msg=f"view {ds.names[i]}")
    assert (z > 0).all()


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("fmt", ["nds", "idr", "colmap"])
def test_general_intrinsics_round_trip(tmp_path, scene, fmt):
    ds = load_dataset(WRITERS[fmt](tmp_path / fmt, scene))
    assert ds.format == fmt and len(ds) == len(scene["R"])
    assert ds.images.shape == (len(ds), H, W, 3) and ds.images.dtype == torch.float32
    assert ds.masks.shape == (len(ds), H, W) and ds.masks.dtype == torch.float32
    assert_cameras_match(ds, scene)
    # Views come back in file order with their own images and masks.
    for i in range(len(ds)):
        np.testing.assert_array_equal(ds.masks[i].numpy(), scene["mask"][i].astype(np.float32))
        # As stored: NDS colour is already over black where it matters (studio.data.synth).
        np.testing.assert_allclose(ds.images[i].numpy(), scene["rgb"][i] / 255.0, atol=1e-6)


def test_all_layouts_agree(tmp_path, scene_centred):
    """The same cameras written in four layouts project a point to the same pixel."""
    uvs = {}
    for fmt, writer in WRITERS.items():
        ds = load_dataset(writer(tmp_path / fmt, scene_centred))
        assert ds.format == fmt
        assert_cameras_match(ds, scene_centred)
        uvs[fmt] = ds.cameras.project(torch.tensor(points(), dtype=torch.float32))[0]
    for fmt in uvs:
        torch.testing.assert_close(uvs[fmt], uvs["nds"], atol=2e-3, rtol=0)


def test_blender_composites_alpha_on_black(tmp_path, scene_centred):
    ds = load_dataset(write_blender(tmp_path, scene_centred))
    i = 3
    a = scene_centred["mask"][i][..., None]
    np.testing.assert_allclose(ds.images[i].numpy(), scene_centred["rgb"][i] / 255.0 * a, atol=1e-6)
    assert ds.names[:2] == ["r_0", "r_1"]
    # The json file itself selects a split.
    assert len(load_dataset(tmp_path / "transforms_train.json")) == len(ds)


def test_idr_keeps_world_units(tmp_path, scene):
    ds = load_dataset(write_idr(tmp_path, scene))
    cube = np.array([[x, y, z, 1.0] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) @ IDR_SCALE.T
    np.testing.assert_allclose(ds.bbox.numpy(), np.stack([cube[:, :3].min(0), cube[:, :3].max(0)]), atol=1e-6)
    assert "scale_mat_0" in ds.bbox_source
    np.testing.assert_allclose(ds.cameras.centers.numpy(), -np.einsum("nji,nj->ni", scene["R"], scene["t"]), atol=1e-4)


def test_colmap_mask_names_and_distortion_free_models(tmp_path, scene, scene_centred):
    ds = load_dataset(write_colmap(tmp_path / "a", scene, mask_suffix=""))  # masks/<name>
    assert ds.names[0] == "img_00" and ds.format == "colmap"
    assert_cameras_match(ds, scene)
    ds = load_dataset(write_colmap(tmp_path / "b", scene, model="OPENCV"))  # all coefficients 0
    assert_cameras_match(ds, scene)
    ds = load_dataset(write_colmap(tmp_path / "c", scene_centred, model="SIMPLE_RADIAL"))  # k = 0
    assert_cameras_match(ds, scene_centred)
    # Some tools write images.txt without the POINTS2D lines: no view may go missing.
    root = write_colmap(tmp_path / "d", scene)
    images_txt = root / "sparse" / "0" / "images.txt"
    lines = images_txt.read_text().splitlines()
    images_txt.write_text("\n".join(ln for ln in lines if ln.startswith("#") or ln.endswith(".png")) + "\n")
    ds = load_dataset(root)
    assert len(ds) == len(scene["R"])
    assert_cameras_match(ds, scene)


def test_bbox_txt_extras_and_sources(tmp_path, scene):
    root = write_nds(tmp_path, scene, bbox=[[-1, -1.1, -0.9], [1, 0.8, 1.2]])
    (root / "gt_mesh.ply").write_text("ply\n")
    (root / "poses.json").write_text("{}")
    ds = load_dataset(root)
    np.testing.assert_allclose(ds.bbox.numpy(), [[-1, -1.1, -0.9], [1, 0.8, 1.2]])
    assert ds.bbox_source == "bbox.txt"
    assert ds.gt_mesh == root / "gt_mesh.ply" and ds.poses_json == root / "poses.json"
    assert load_dataset(write_idr(tmp_path / "idr", scene)).gt_mesh is None


# ---------------------------------------------------------------- downscale, views, holdout
@pytest.mark.parametrize("factor", [2, 1.5, 3])
def test_downscale_moves_pixels_with_the_image(tmp_path, scene, factor):
    ds = load_dataset(write_idr(tmp_path, scene), downscale=factor)
    w2, h2 = round(W / factor), round(H / factor)
    assert (ds.width, ds.height) == (w2, h2) and ds.images.shape == (len(ds), h2, w2, 3)
    X = points()
    uv = ds.cameras.project(torch.tensor(X, dtype=torch.float32))[0]
    for i in range(len(ds)):
        ref = project(scene["K"], scene["R"][i], scene["t"][i], X)
        ref = (ref + 0.5) * np.array([w2 / W, h2 / H]) - 0.5  # pixel centres follow the resize
        np.testing.assert_allclose(uv[i].numpy(), ref, atol=2e-3)
    # Binary masks stay binary and keep their area; colours keep their mean.
    assert set(torch.unique(ds.masks).tolist()) <= {0.0, 1.0}
    area = scene["mask"].mean((1, 2))
    np.testing.assert_allclose(ds.masks.mean((1, 2)).numpy(), area, atol=0.03)
    np.testing.assert_allclose(ds.images.mean((1, 2)).numpy(), (scene["rgb"] / 255.0).mean((1, 2)), atol=0.01)


def test_pixel_offset_undoes_a_resize_that_only_scaled_the_intrinsics(tmp_path, scene):
    """The DTU 400x300 recipe: images resized by 1/4 with a centre-aligned filter, world_mat
    multiplied by diag(s, s, 1, 1). With pixel_offset = 0.5 - 0.5 s the cameras equal those of our
    own (centre-aligned) ``downscale=4`` of the originals; without it they are 0.375 px off."""
    from PIL import Image

    full = write_idr(tmp_path / "full", scene)
    s = 0.25
    small = tmp_path / "small"
    (small / "image").mkdir(parents=True), (small / "mask").mkdir()
    for f in sorted((full / "image").glob("*.png")):
        Image.open(f).resize((round(W * s), round(H * s)), Image.LANCZOS).save(small / "image" / f.name)
    for f in sorted((full / "mask").glob("*.png")):
        Image.open(f).resize((round(W * s), round(H * s)), Image.NEAREST).save(small / "mask" / f.name)
    with np.load(full / "cameras_sphere.npz") as z:
        mats = {k: z[k] for k in z.files}
    for k in [k for k in mats if k.startswith("world_mat_")]:
        mats[k] = np.diag([s, s, 1.0, 1.0]) @ mats[k]
    np.savez(small / "cameras_sphere.npz", **mats)

    ref = load_dataset(full, downscale=4)
    fixed = load_dataset(small, pixel_offset=0.5 - 0.5 * s)
    raw = load_dataset(small)
    assert fixed.pixel_offset == 0.375 and raw.pixel_offset == 0.0
    np.testing.assert_allclose(fixed.cameras.K.numpy(), ref.cameras.K.numpy(), atol=1e-4)
    np.testing.assert_allclose((raw.cameras.K - ref.cameras.K)[:, :2, 2].numpy(), 0.375, atol=1e-4)
    assert fixed.subset([0, 1]).pixel_offset == 0.375  # travels with views and held-out splits
    with pytest.raises(ValueError, match="pixel_offset"):
        load_dataset(small, pixel_offset=float("nan"))
    with pytest.raises(ValueError, match="pixel_offset"):
        load_dataset(small, pixel_offset=2)


def test_downscale_alpha_masks_stay_soft(tmp_path, scene):
    ds = load_dataset(write_nds(tmp_path, scene), downscale=3)
    assert float(ds.masks.min()) >= 0 and float(ds.masks.max()) <= 1
    assert ((ds.masks > 0) & (ds.masks < 1)).any()  # antialiased silhouette edges


def test_views_subset_and_holdout(tmp_path, scene):
    root = write_nds(tmp_path, scene)
    ds = load_dataset(root, views=[1, 4, 7])
    assert ds.names == ["cam001", "cam004", "cam007"] and ds.view_ids == [1, 4, 7]
    assert_cameras_match(ds, scene)
    train = load_dataset(root, holdout=4)
    n = len(scene["R"])
    assert train.heldout is not None
    assert train.heldout.view_ids == [i for i in range(n) if i % 4 == 0]
    assert train.view_ids == [i for i in range(n) if i % 4 != 0]
    assert_cameras_match(train, scene)
    assert_cameras_match(train.heldout, scene)
    assert torch.equal(train.bbox, train.heldout.bbox)
    with pytest.raises(ValueError):
        load_dataset(root, views=[0, 99])
    with pytest.raises(ValueError):
        load_dataset(root, downscale=0.5)


def test_dataset_methods(tmp_path, scene):
    ds = load_dataset(write_nds(tmp_path, scene))
    sub = ds.subset([5, 2])
    assert len(sub) == 2 and sub.names == ["cam005", "cam002"]
    assert torch.equal(sub.images[0], ds.images[5]) and torch.equal(sub.masks[1], ds.masks[2])
    assert torch.equal(sub.cameras.K[0], ds.cameras.K[5])
    train, held = ds.split_holdout(3)
    assert len(train) + len(held) == len(ds) and held.names == ["cam000", "cam003", "cam006", "cam009"]
    moved = ds.to("cpu")
    assert moved.images.device.type == "cpu" and len(moved) == len(ds)
    with pytest.raises(ValueError):
        ds.split_holdout(1)


# -------------------------------------------------------------------------- bbox estimate
def box_hit(o: np.ndarray, d: np.ndarray, bbox: np.ndarray) -> np.ndarray:
    """Slab test: does each ray o + s d (s > 0) meet the box?"""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (bbox[0] - o) * inv, (bbox[1] - o) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return (tmax >= np.maximum(tmin, 0)) & (tmax > 0)


def assert_box_covers_masks(ds: Dataset, bbox: np.ndarray, slack: float = 1e-6):
    K, R, t = (x.double().numpy() for x in (ds.cameras.K, ds.cameras.R, ds.cameras.t))
    b = np.stack([bbox[0] - slack, bbox[1] + slack])
    for i in range(len(ds)):
        vu = np.argwhere(ds.masks[i].numpy() > 0.5)
        pix = np.stack([vu[:, 1], vu[:, 0], np.ones(len(vu))], 1).astype(np.float64)
        d = (R[i].T @ np.linalg.solve(K[i], pix.T)).T
        o = -R[i].T @ t[i]
        hit = box_hit(np.broadcast_to(o, d.shape), d, b)
        assert hit.all(), f"view {ds.names[i]}: {int((~hit).sum())} mask pixels outside the bbox"


def test_bbox_estimate_contains_and_hugs_the_sphere(tmp_path):
    sc = make_scene(K_GENERAL, n=24, full_sphere=True)
    ds = load_dataset(write_idr(tmp_path, sc, scale_mat=np.eye(4)))
    est = estimate_bbox(ds.cameras, ds.masks).numpy()
    lo, hi = SPHERE_C - SPHERE_R, SPHERE_C + SPHERE_R
    assert (est[0] <= lo).all() and (est[1] >= hi).all(), est
    assert (est[0] >= SPHERE_C - 1.35 * SPHERE_R).all() and (est[1] <= SPHERE_C + 1.35 * SPHERE_R).all(), est
    assert_box_covers_masks(ds, est)


def test_bbox_estimated_when_absent(tmp_path, scene):
    ds = load_dataset(write_colmap(tmp_path, scene))
    assert ds.bbox_source.startswith("estimated")
    b = ds.bbox.numpy()
    assert (b[0] <= SPHERE_C - SPHERE_R).all() and (b[1] >= SPHERE_C + SPHERE_R).all()
    assert_box_covers_masks(ds, b)


def test_bbox_estimate_grows_for_objects_leaving_the_frame(tmp_path, scene):
    """Zoomed-in views cut the sphere; the box must still cover every mask pixel."""
    K = K_GENERAL.copy()
    K[:2, :2] *= 4
    sc = make_scene(K, n=12, seed=4)
    assert sc["mask"][:, [0, -1]].mean() > 0.5  # really leaves the frame
    ds = load_dataset(write_nds(tmp_path, sc))
    assert_box_covers_masks(ds, ds.bbox.numpy())


# ------------------------------------------------------------------------------ bad input
def _rewrite(path: Path, fn):
    path.write_text(fn(path.read_text()))


def _npz_update(path: Path, **changes):
    d = dict(np.load(path))
    d.update(changes)
    np.savez(path, **d)


def _truncate(path: Path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _nan_c2w(root: Path):
    meta = json.loads((root / "transforms_train.json").read_text())
    meta["frames"][2]["transform_matrix"][0][1] = float("nan")
    (root / "transforms_train.json").write_text(json.dumps(meta))


def _nan_quaternion(root: Path):
    path = root / "sparse/0/images.txt"
    lines = path.read_text().split("\n")
    tok = lines[1].split()  # the first image line
    tok[1] = "nan"
    lines[1] = " ".join(tok)
    path.write_text("\n".join(lines))


def _write_zero_masks(root: Path):
    for p in (root / "mask").iterdir():
        iio.imwrite(p, np.zeros((H, W), np.uint8))


FAR_SCALE_MAT = np.diag([0.1, 0.1, 0.1, 1.0])
FAR_SCALE_MAT[2, 3] = 50.0  # straight above every camera's field of view

BAD = {
    # name: (layout, corruption(root), file (relative to root) the message must name)
    "mask_size": ("idr", lambda r: iio.imwrite(r / "mask/002.png", np.zeros((H // 2, W // 2), np.uint8)), "mask/002.png"),
    "image_sizes_differ": ("nds", lambda r: iio.imwrite(r / "views/cam003.png", np.zeros((H, W + 2, 4), np.uint8)), "views/cam003.png"),
    "mask_count": ("idr", lambda r: (r / "mask/005.png").unlink(), "mask"),
    "camera_count": ("idr", lambda r: _npz_update(r / "cameras_sphere.npz", world_mat_99=np.eye(4)), "cameras_sphere.npz"),
    "orphan_camera": ("nds", lambda r: np.savetxt(r / "views/cam099_k.txt", K_GENERAL), "views/cam099_k.txt"),
    "missing_camera_file": ("nds", lambda r: (r / "views/cam002_t.txt").unlink(), "views/cam002_t.txt"),
    "unregistered_image": ("colmap", lambda r: iio.imwrite(r / "images/extra.png", np.zeros((H, W, 3), np.uint8)), "images/extra.png"),
    "listed_image_missing": ("colmap", lambda r: (r / "images/img_03.png").unlink(), "images/img_03.png"),
    "extra_mask": ("colmap", lambda r: iio.imwrite(r / "masks/zzz.png", np.zeros((H, W), np.uint8)), "masks"),
    "missing_mask": ("colmap", lambda r: (r / "masks/img_02.png.png").unlink(), "masks/img_02.png"),
    "nan_rotation": ("nds", lambda r: np.savetxt(r / "views/cam001_r.txt", np.full((3, 3), np.nan)), "views/cam001"),
    "not_a_rotation": ("nds", lambda r: np.savetxt(r / "views/cam001_r.txt", 2 * np.eye(3)), "views/cam001"),
    "nan_world_mat": ("idr", lambda r: _npz_update(r / "cameras_sphere.npz", world_mat_4=np.full((4, 4), np.nan)), "cameras_sphere.npz"),
    "nan_c2w": ("blender", _nan_c2w, "transforms_train.json"),
    "nan_quaternion": ("colmap", _nan_quaternion, "sparse/0/images.txt"),
    "missing_blender_image": ("blender", lambda r: (r / "train/r_4.png").unlink(), "transforms_train.json"),
    "truncated_image": ("idr", lambda r: _truncate(r / "image/000003.png"), "image/000003.png"),
    "not_an_image": ("nds", lambda r: (r / "views/cam004.png").write_bytes(b"not a png"), "views/cam004.png"),
    "no_alpha": ("nds", lambda r: iio.imwrite(r / "views/cam000.png", np.zeros((H, W, 3), np.uint8)), "views/cam000.png"),
    "empty_masks": ("idr", _write_zero_masks, "mask"),
    "bbox_off_screen": ("nds", lambda r: np.savetxt(r / "bbox.txt", [[-0.5, -0.5, 100], [0.5, 0.5, 101]]), "bbox.txt"),
    "bbox_inverted": ("nds", lambda r: np.savetxt(r / "bbox.txt", [[1, 1, 1], [-1, -1, -1]]), "bbox.txt"),
    "bbox_malformed": ("nds", lambda r: (r / "bbox.txt").write_text("1 2 3\n"), "bbox.txt"),
    "scale_mat_off_screen": ("idr", lambda r: _npz_update(r / "cameras_sphere.npz", scale_mat_0=FAR_SCALE_MAT), "cameras_sphere.npz"),
    "distortion": ("colmap", lambda r: _rewrite(r / "sparse/0/cameras.txt", lambda s: s.replace("PINHOLE", "OPENCV").rstrip() + " 0.05 0 0 0\n"), "sparse/0/cameras.txt"),
    "fisheye": ("colmap", lambda r: _rewrite(r / "sparse/0/cameras.txt", lambda s: s.replace("PINHOLE", "OPENCV_FISHEYE")), "sparse/0/cameras.txt"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_raises_one_line_error_naming_the_file(tmp_path, scene, scene_centred, case):
    layout, corrupt, filename = BAD[case]
    root = WRITERS[layout](tmp_path / "ds", scene_centred if layout == "blender" else scene)
    corrupt(root)
    with pytest.raises(DatasetError) as err:
        load_dataset(root)
    msg = str(err.value)
    assert str(root / filename) in msg, msg
    assert "\n" not in msg
    if case == "distortion":
        assert "image_undistorter" in msg


def test_unknown_and_binary_layouts(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "notes.txt").write_text("hi")
    with pytest.raises(DatasetError, match="supported layouts"):
        load_dataset(tmp_path / "a")
    (tmp_path / "b" / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "b" / "sparse" / "0" / "cameras.bin").write_bytes(b"")
    with pytest.raises(DatasetError, match="model_converter"):
        load_dataset(tmp_path / "b")
    with pytest.raises(DatasetError, match="no such"):
        load_dataset(tmp_path / "missing")


# ---------------------------------------------------------------------------------- info
def test_info_reports_and_exit_codes(tmp_path, scene, capsys):
    root = write_colmap(tmp_path / "ok", scene)
    assert run_info(root) == 0
    out = capsys.readouterr().out
    assert "COLMAP" in out and f"views: {len(scene['R'])}" in out and f"{W}x{H}" in out
    assert "estimated from masks (no bbox.txt)" in out and "ground truth mesh: none" in out
    bad = tmp_path / "bad"
    bad.mkdir()
    assert run_info(bad) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(bad) in err


# ----------------------------------------------------------------------------- real data
def real(name: str) -> Path:
    p = DATA / name
    if not p.is_dir():
        pytest.skip(f"real data {p} not present (see ../shared/data/README.md)")
    return p


@pytest.mark.parametrize("scan", ["dtu_scan65_400", "dtu_scan24_400", "dtu_scan37_400"])
def test_dtu_loads_in_world_units(scan):
    root = real(scan)
    ds = load_dataset(root)
    assert ds.format == "idr" and len(ds) == 49 and (ds.width, ds.height) == (400, 300)
    assert set(torch.unique(ds.masks).tolist()) == {0.0, 1.0}
    cams = np.load(root / "cameras_sphere.npz")
    # Our cameras reproduce world_mat_i on world points (independent of the decomposition).
    S = cams["scale_mat_0"]
    X = (np.c_[points(20) * 1.2, np.ones(20)] @ S.T)[:, :3]  # inside the unit sphere, in mm
    uv = ds.cameras.project(torch.tensor(X, dtype=torch.float32))[0].numpy()
    for i in (0, 17, 48):
        x = (cams[f"world_mat_{i}"][:3] @ np.c_[X, np.ones(len(X))].T).T
        np.testing.assert_allclose(uv[i], x[:, :2] / x[:, 2:], atol=0.02)
    # The centre of the normalized sphere lies inside the object's silhouette in every view.
    c = torch.tensor(S[:3, 3], dtype=torch.float32)
    uv_c = ds.cameras.project(c[None])[0][:, 0].round().long()
    assert ds.masks[torch.arange(49), uv_c[:, 1], uv_c[:, 0]].eq(1).all()
    assert float(ds.cameras.centers.norm(dim=1).min()) > 100  # millimetres, not unit sphere


@pytest.mark.parametrize("scan", ["dtu_scan65_400", "dtu_scan24_400"])
def test_dtu_bbox_estimate_close_to_scale_mat_cube(scan):
    ds = load_dataset(real(scan))
    cube = ds.bbox.numpy()
    est = estimate_bbox(ds.cameras, ds.masks).numpy()
    size = cube[1] - cube[0]
    assert (est[0] >= cube[0] - 0.15 * size).all() and (est[1] <= cube[1] + 0.15 * size).all(), (est, cube)
    overlap = np.clip(np.minimum(est[1], cube[1]) - np.maximum(est[0], cube[0]), 0, None).prod()
    assert overlap > 0.25 * size.prod()
    assert_box_covers_masks(ds, est)


def test_dtu_downscale(tmp_path):
    root = real("dtu_scan65_400")
    ds = load_dataset(root, downscale=2, views=[0, 10, 20])
    assert (ds.width, ds.height) == (200, 150) and len(ds) == 3
    S = np.load(root / "cameras_sphere.npz")["scale_mat_0"]
    uv = ds.cameras.project(torch.tensor(S[None, :3, 3], dtype=torch.float32))[0][:, 0].round().long()
    assert ds.masks[torch.arange(3), uv[:, 1], uv[:, 0]].eq(1).all()


def test_lego_loads_and_bbox_covers_the_object():
    ds = load_dataset(real("nerf_synthetic_lego_400"))
    assert ds.format == "blender" and len(ds) == 100 and (ds.width, ds.height) == (400, 400)
    assert ds.bbox_source.startswith("estimated")
    b = ds.bbox.numpy()
    # The model lies within about [-0.7,0.7] x [-1.2,1.2] x [-0.4,1.1]; the upper-hemisphere
    # cameras leave the underside loose.
    inner = np.array([[-0.6, -1.1, -0.3], [0.6, 1.1, 1.0]])
    outer = np.array([[-0.85, -1.35, -0.75], [0.85, 1.35, 1.25]])
    assert (b[0] <= inner[0]).all() and (b[1] >= inner[1]).all(), b
    assert (b[0] >= outer[0]).all() and (b[1] <= outer[1]).all(), b
    assert_box_covers_masks(ds, b)
