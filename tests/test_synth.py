"""Synthetic satellite datasets: determinism, masks vs ray casting, cameras, shading, motion."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh

from studio import cli
from studio.cameras import Cameras, intrinsics_from_fov
from studio.data.default_scene import default_scene
from studio.data.motion import trajectory
from studio.data.procedural import satellite, satellite_parts
from studio.data.scene_parts import load_parts, merge_parts
from studio.data.synth import SynthConfig, SynthError, run_synth, synthesize
from studio.data.textures import foil_texture, sample_texture, solar_cell_texture
from studio.data.truth_render import Shading, render

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
HUBBLE = SHARED_DATA / "hubble" / "hubble.glb"
SMALL = dict(procedural="satellite", views=6, resolution=64)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    return synthesize(SynthConfig(out=tmp_path_factory.mktemp("small"), **SMALL))


def _read_cameras(out: Path, n: int):
    names = [f"{k:03d}" for k in range(n)]
    K = np.stack([np.loadtxt(out / "views" / f"{s}_k.txt") for s in names])
    R = np.stack([np.loadtxt(out / "views" / f"{s}_r.txt") for s in names])
    t = np.stack([np.loadtxt(out / "views" / f"{s}_t.txt") for s in names])
    return K, R, t


# ------------------------------------------------------------------------------ the files
def test_layout_and_determinism(small, tmp_path):
    again = synthesize(SynthConfig(out=tmp_path / "again", **SMALL))
    files = sorted(p.relative_to(small) for p in small.rglob("*") if p.is_file())
    assert {str(f) for f in files} >= {"bbox.txt", "gt_mesh.ply", "poses.json", "scene.json", "views/000.png", "views/005_t.txt"}
    assert len([f for f in files if f.suffix == ".png"]) == 6
    for f in files:
        assert (small / f).read_bytes() == (again / f).read_bytes(), f"{f} differs between two runs"
    other_seed = synthesize(SynthConfig(out=tmp_path / "seed1", seed=1, **{k: v for k, v in SMALL.items()}))
    assert (other_seed / "views/000_r.txt").read_bytes() != (small / "views/000_r.txt").read_bytes()


def test_images_are_rgba_with_binary_alpha_and_black_sky(small):
    img = iio.imread(small / "views" / "000.png")
    assert img.shape == (64, 64, 4) and img.dtype == np.uint8
    alpha = img[..., 3]
    assert set(np.unique(alpha)) <= {0, 255}
    cover = (alpha > 0).mean()
    assert 0.03 < cover < 0.6, cover
    far_bg = alpha == 0
    far_bg[1:-1, 1:-1] &= far_bg[:-2, 1:-1] & far_bg[2:, 1:-1] & far_bg[1:-1, :-2] & far_bg[1:-1, 2:]
    assert img[..., :3][far_bg].max() <= 40  # black away from the silhouette (AA bleeds a bit)
    assert img[..., :3][alpha > 0].mean() > 20  # lit


def test_object_centred_and_filling_the_frame(small):
    for k in range(6):
        a = iio.imread(small / "views" / f"{k:03d}.png")[..., 3] > 0
        rows, cols = np.nonzero(a)
        assert rows.min() > 0 and cols.min() > 0 and rows.max() < 63 and cols.max() < 63  # not clipped
        span = max(rows.max() - rows.min(), cols.max() - cols.min()) / 64
        assert 0.45 < span < 0.85, span
        com = np.array([rows.mean(), cols.mean()])
        assert np.abs(com - 31.5).max() < 12, com


def test_bbox_poses_and_gt_mesh(small):
    bbox = np.loadtxt(small / "bbox.txt")
    gt = trimesh.load(small / "gt_mesh.ply", process=False)
    lo, hi = gt.bounds
    assert bbox.shape == (2, 3) and (bbox[0] < lo).all() and (bbox[1] > hi).all()
    np.testing.assert_allclose(bbox[1] - hi, 0.05 * (hi - lo).max(), rtol=1e-6)
    poses = json.loads((small / "poses.json").read_text())
    K, R, t = _read_cameras(small, 6)
    assert [c["name"] for c in poses["cameras"]] == [f"{k:03d}" for k in range(6)]
    for k, c in enumerate(poses["cameras"]):
        np.testing.assert_allclose(c["K"], K[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(c["R"], R[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(c["t"], t[k], rtol=0, atol=1e-12)
        assert c["time"] == k
    assert poses["trajectory"]["kind"] == "tumble" and "spin_axis_inertial" in poses["trajectory"]
    assert abs(np.linalg.norm(poses["sun"]["direction_inertial"]) - 1) < 1e-9
    scene = json.loads((small / "scene.json").read_text())
    assert scene["source"] == "procedural:satellite" and scene["settings"]["supersample"] == 3
    np.testing.assert_allclose(gt.area, sum(trimesh.Trimesh(p["vertices"], p["faces"]).area for p in satellite_parts()), rtol=1e-6)


def _ray_cast_masks(out: Path, n: int, H: int, W: int) -> np.ndarray:
    """Independent silhouettes: trimesh ray casting of gt_mesh.ply through every pixel centre."""
    gt = trimesh.load(out / "gt_mesh.ply", process=False)
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(gt)
    K, R, t = _read_cameras(out, n)
    v, u = np.mgrid[0:H, 0:W]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], 1)
    masks = []
    for k in range(n):
        d = (R[k].T @ np.linalg.solve(K[k], pix.T)).T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        origin = np.broadcast_to(-R[k].T @ t[k], d.shape)
        masks.append(caster.intersects_any(origin, d).reshape(H, W))
    return np.stack(masks)


def test_alpha_matches_ray_cast_silhouettes(small, tmp_path):
    ray = _ray_cast_masks(small, 6, 64, 64)
    for k in range(6):
        alpha = iio.imread(small / "views" / f"{k:03d}.png")[..., 3] > 0
        iou = (alpha & ray[k]).sum() / (alpha | ray[k]).sum()
        assert iou > 0.97, (k, iou)
    # without supersampling the coverage is the pixel-centre test: the same silhouettes exactly
    exact = synthesize(SynthConfig(out=tmp_path / "ss1", supersample=1, **SMALL))
    for k in range(6):
        alpha = iio.imread(exact / "views" / f"{k:03d}.png")[..., 3] > 0
        assert (alpha != ray[k]).sum() <= 1, k


def test_cameras_round_trip_through_the_nds_loader(small):
    load_dataset = pytest.importorskip("studio.data").__dict__.get("load_dataset")
    if load_dataset is None:
        pytest.skip("studio.data.load_dataset does not exist yet")
    ds = load_dataset(small)
    assert ds.format == "nds" and len(ds) == 6 and (ds.width, ds.height) == (64, 64)
    K, R, t = _read_cameras(small, 6)
    np.testing.assert_allclose(ds.cameras.K.numpy(), K, atol=1e-4)
    np.testing.assert_allclose(ds.cameras.R.numpy(), R, atol=1e-6)
    np.testing.assert_allclose(ds.cameras.t.numpy(), t, atol=1e-4)
    np.testing.assert_allclose(ds.bbox.numpy(), np.loadtxt(small / "bbox.txt"), atol=1e-5)
    img = iio.imread(small / "views" / "002.png")
    np.testing.assert_array_equal(ds.masks[2].numpy(), img[..., 3] / 255.0)
    assert ds.gt_mesh is not None and ds.gt_mesh.name == "gt_mesh.ply"


# ------------------------------------------------------------------------------- shading
QUAD = {  # texture quadrant -> colour (uint8); a 2x2-colour texture, 32x32 texels per colour
    "top_left": (200, 40, 40),
    "top_right": (40, 200, 40),
    "bottom_left": (40, 40, 200),
    "bottom_right": (220, 220, 60),
}


def _write_cube_obj(folder: Path) -> Path:
    """A [-1, 1]^3 cube whose +z face carries the whole texture (OBJ: vt (0, 0) = bottom-left)."""
    tex = np.zeros((64, 64, 3), dtype=np.uint8)
    tex[:32, :32], tex[:32, 32:] = QUAD["top_left"], QUAD["top_right"]
    tex[32:, :32], tex[32:, 32:] = QUAD["bottom_left"], QUAD["bottom_right"]
    iio.imwrite(folder / "quads.png", tex)
    (folder / "cube.mtl").write_text("newmtl quads\nKd 0.8 0.8 0.8\nmap_Kd quads.png\n")
    v = [(-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1), (-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1)]
    vt = [(0, 0), (1, 0), (1, 1), (0, 1), (0.25, 0.25)]
    faces = [  # (v, vt) 1-based, counter-clockwise seen from outside
        [(1, 1), (2, 2), (3, 3)], [(1, 1), (3, 3), (4, 4)],  # +z: the textured face
        [(6, 5), (5, 5), (8, 5)], [(6, 5), (8, 5), (7, 5)],  # -z
        [(2, 5), (6, 5), (7, 5)], [(2, 5), (7, 5), (3, 5)],  # +x
        [(5, 5), (1, 5), (4, 5)], [(5, 5), (4, 5), (8, 5)],  # -x
        [(4, 5), (3, 5), (7, 5)], [(4, 5), (7, 5), (8, 5)],  # +y
        [(5, 5), (6, 5), (2, 5)], [(5, 5), (2, 5), (1, 5)],  # -y
    ]
    lines = ["mtllib cube.mtl", *[f"v {x} {y} {z}" for x, y, z in v], *[f"vt {a} {b}" for a, b in vt], "usemtl quads"]
    lines += ["f " + " ".join(f"{i}/{j}" for i, j in f) for f in faces]
    (folder / "cube.obj").write_text("\n".join(lines) + "\n")
    return folder / "cube.obj"


def test_textured_cube_colours_are_texture_times_albedo_times_cosine(tmp_path):
    parts = load_parts(_write_cube_obj(tmp_path))
    assert len(parts) == 1 and parts[0].texture is not None
    np.testing.assert_allclose(parts[0].color, 0.8)
    mesh = merge_parts(parts)
    W = H = 64
    K = intrinsics_from_fov(20.0, W, H)
    # camera on +z looking at the +z face head-on, image-up = +y: R rows = (x, -y, -z)
    R = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    cam = Cameras(K, R, -(R @ torch.tensor([0.0, 0, 8])), W, H)
    cos = 0.6
    light = torch.tensor([[math.sqrt(1 - cos**2), 0.0, cos]])
    rgb, cov = render(mesh, cam, light, Shading(sun=1.0, specular=0.0, ambient=0.0), supersample=2)
    rgb, cov = rgb[0].numpy(), cov[0].numpy()
    uv, _ = cam.project(torch.tensor([[-1.0, 1, 1], [1.0, -1, 1]]))
    (c0, r0), (c1, r1) = uv[0].round().long().tolist()  # face corners: top-left, bottom-right pixels
    mid_r, mid_c = (r0 + r1) / 2, (c0 + c1) / 2
    assert cov[r0 + 1 : r1, c0 + 1 : c1].min() == 1.0 and cov[:, : c0 - 1].max() == 0.0
    regions = {
        "top_left": (slice(r0 + 2, int(mid_r) - 1), slice(c0 + 2, int(mid_c) - 1)),
        "top_right": (slice(r0 + 2, int(mid_r) - 1), slice(int(mid_c) + 2, c1 - 1)),
        "bottom_left": (slice(int(mid_r) + 2, r1 - 1), slice(c0 + 2, int(mid_c) - 1)),
        "bottom_right": (slice(int(mid_r) + 2, r1 - 1), slice(int(mid_c) + 2, c1 - 1)),
    }
    for name, (rs, cs) in regions.items():
        expected = np.asarray(QUAD[name]) / 255.0 * 0.8 * cos
        got = rgb[rs, cs].reshape(-1, 3)
        assert len(got) > 50
        np.testing.assert_allclose(got, np.broadcast_to(expected, got.shape), atol=2e-3, err_msg=name)
    # ambient adds albedo * ambient; the sun from behind leaves only the ambient
    rgb2, _ = render(mesh, cam, -light, Shading(sun=1.0, specular=0.0, ambient=0.1), supersample=1)
    rs, cs = regions["top_left"]
    np.testing.assert_allclose(rgb2[0].numpy()[rs, cs], np.broadcast_to(np.asarray(QUAD["top_left"]) / 255 * 0.8 * 0.1, rgb2[0].numpy()[rs, cs].shape), atol=2e-3)


def test_sample_texture_hits_texel_centres_and_wraps():
    tex = torch.rand(5, 7, 3)
    i, j = torch.meshgrid(torch.arange(5), torch.arange(7), indexing="ij")
    uv = torch.stack([(j + 0.5) / 7, 1 - (i + 0.5) / 5], -1).reshape(-1, 2)
    torch.testing.assert_close(sample_texture(tex, uv), tex.reshape(-1, 3))
    torch.testing.assert_close(sample_texture(tex, uv + torch.tensor([2.0, -3.0])), tex.reshape(-1, 3), atol=1e-5, rtol=0)
    # halfway across the wrap seam: the mean of the last and first columns
    seam = sample_texture(tex, torch.tensor([[0.0, 1 - 0.5 / 5]]))
    torch.testing.assert_close(seam[0], (tex[0, 0] + tex[0, -1]) / 2)


def test_subdivision_is_conforming_and_does_not_change_the_picture():
    parts = load_parts(satellite(0))
    plain, fine = merge_parts(parts), merge_parts(parts, max_edge=0.1)
    assert len(fine.faces) > 5 * len(plain.faces)
    V, F = fine.vertices.double(), fine.faces
    assert (V[F] - V[F[:, [1, 2, 0]]]).norm(dim=-1).max() <= 0.1 + 1e-6
    area = lambda m: torch.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]], m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]], dim=-1).norm(dim=-1).sum()  # noqa: E731
    torch.testing.assert_close(area(fine), area(plain), rtol=1e-5, atol=0)
    # conforming: merged by position, the boundary is as long as before (no T-junction gaps)
    def boundary_length(m):
        tm = trimesh.Trimesh(m.vertices.double().numpy(), m.faces.numpy(), process=False)
        tm.merge_vertices()
        e = tm.edges_sorted[trimesh.grouping.group_rows(tm.edges_sorted, require_count=1)]
        return np.linalg.norm(tm.vertices[e[:, 0]] - tm.vertices[e[:, 1]], axis=1).sum()
    assert abs(boundary_length(fine) - boundary_length(plain)) < 1e-4
    motion = trajectory("orbit", 2, np.zeros(3), 20.0)
    cam = Cameras(intrinsics_from_fov(25, 48, 48).expand(2, 3, 3), motion.R, motion.t, 48, 48)
    light = torch.from_numpy(motion.light_dirs).float()
    a, ca = render(plain, cam, light, supersample=1)
    b, cb = render(fine, cam, light, supersample=1)
    assert (ca != cb).float().mean() < 2e-3
    both = (ca > 0) & (cb > 0)
    assert (a - b).abs()[both].mean() < 2e-3


# ------------------------------------------------------------------------------- motion
def _second_differences(x: np.ndarray) -> np.ndarray:
    return x[2:] - 2 * x[1:-1] + x[:-2]


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1))


@pytest.mark.parametrize("kind", ["tumble", "orbit", "flyby"])
def test_trajectories_move_at_constant_rates(kind):
    n, dist = 24, 30.0
    center = np.array([0.3, -1.0, 2.0])
    m = trajectory(kind, n, center, dist, seed=3)
    R, t = m.R, m.t
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-12)
    C = -np.einsum("nji,nj->ni", R, t)  # camera centres in mesh coordinates
    # every camera looks at the object's centre
    to_center = (center - C) / np.linalg.norm(center - C, axis=1, keepdims=True)
    np.testing.assert_allclose(R[:, 2], to_center, atol=1e-12)
    # the object's attitude turns at a constant rate about a fixed axis (identity if still)
    rel = m.R_inertial_object[1:] @ m.R_inertial_object[:-1].transpose(0, 2, 1)
    np.testing.assert_allclose(rel, np.broadcast_to(rel[0], rel.shape), atol=1e-12)
    # undo the object's rotation: the observer in the inertial frame (origin at the centre)
    C_inertial = np.einsum("nij,nj->ni", m.R_inertial_object, C - center)
    np.testing.assert_allclose(C_inertial, m.observer, atol=1e-9)
    normal = np.asarray(m.params["observer_plane_normal"])
    np.testing.assert_allclose(C_inertial @ normal, 0, atol=1e-9)  # planar motion
    if kind == "flyby":
        assert np.abs(_second_differences(C_inertial)).max() < 1e-9 * dist  # constant velocity
        v = np.asarray(m.params["velocity"])
        np.testing.assert_allclose(np.diff(C_inertial, axis=0), np.broadcast_to(v, (n - 1, 3)), atol=1e-9)
        v = v / np.linalg.norm(v)
        miss = C_inertial - np.outer(C_inertial @ v, v)  # closest approach on the line: `dist`
        np.testing.assert_allclose(np.linalg.norm(miss, axis=1), dist, rtol=1e-9)
        assert np.linalg.norm(C_inertial, axis=1).max() > 1.4 * dist
    else:
        e1 = C_inertial[0] / np.linalg.norm(C_inertial[0])
        e2 = np.cross(normal, e1)
        ang = np.unwrap(np.arctan2(C_inertial @ e2, C_inertial @ e1))
        assert np.abs(_second_differences(ang)).max() < 1e-9
        np.testing.assert_allclose(np.linalg.norm(C_inertial, axis=1), dist, rtol=1e-12)
        rate = math.radians(m.params["observer_rate_deg_per_s"])
        np.testing.assert_allclose(np.diff(ang), rate, rtol=1e-9)
    if kind == "tumble":
        spin = _rotation_angle(rel[0])
        np.testing.assert_allclose(spin, 2 * math.pi / n, rtol=1e-9)
        # the relative orientation of camera and object sweeps a full turn: many sides are seen
        axis = np.asarray(m.params["spin_axis_inertial"])
        los = m.observer[n // 2] / dist
        assert 44.9 < math.degrees(math.acos(abs(axis @ los))) < 90.1
    else:
        np.testing.assert_allclose(m.R_inertial_object, np.broadcast_to(np.eye(3), R.shape))
    # the image-up direction is the plane normal (no roll): camera y = -up, projected
    up_cam = np.einsum("nij,nj->ni", R, m.R_inertial_object.transpose(0, 2, 1) @ normal)
    np.testing.assert_allclose(up_cam[:, 1], -1, atol=1e-12)


def test_written_tumble_cameras_compose_observer_and_spin(small):
    poses = json.loads((small / "poses.json").read_text())
    K, R, t = _read_cameras(small, 6)
    R_obj = np.array([c["R_inertial_object"] for c in poses["cameras"]])
    center = np.asarray(poses["trajectory"]["center"])
    R_obs = R @ R_obj.transpose(0, 2, 1)  # camera <- inertial
    t_obs = t + np.einsum("nij,j->ni", R, center)
    C_obs = -np.einsum("nji,nj->ni", R_obs, t_obs)
    np.testing.assert_allclose(C_obs, [c["observer_inertial"] for c in poses["cameras"]], atol=1e-8)
    rel = R_obj[1:] @ R_obj[:-1].transpose(0, 2, 1)
    np.testing.assert_allclose(rel, np.broadcast_to(rel[0], rel.shape), atol=1e-10)
    # inertial sun: its direction in mesh coordinates is the inertial one turned back
    sun = np.asarray(poses["sun"]["direction_inertial"])
    L = np.array([c["light_dir"] for c in poses["cameras"]])
    np.testing.assert_allclose(L, np.einsum("nji,j->ni", R_obj, sun), atol=1e-12)


# ------------------------------------------------------------------------------- inputs
def test_procedural_satellite_is_deterministic_and_textured():
    a, b = satellite(0), satellite(0)
    assert list(a.geometry) == list(b.geometry)
    for name in a.geometry:
        np.testing.assert_array_equal(a.geometry[name].vertices, b.geometry[name].vertices)
    assert np.array_equal(foil_texture(0), foil_texture(0)) and not np.array_equal(foil_texture(0), foil_texture(1))
    cells = solar_cell_texture(0)
    assert cells[..., 2].mean() > cells[..., 0].mean()  # blue cells
    textured = {p.name for p in load_parts(a) if p.texture is not None}
    assert textured == {"bus_gold_foil", "bus_silver_foil", "solar_array_cells"}


def test_vertex_coloured_ply_loads(tmp_path):
    box = trimesh.creation.box()
    box.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(box.vertices), 1))
    box.export(tmp_path / "red.ply")
    (part,) = load_parts(tmp_path / "red.ply")
    assert part.texture is None and part.vertex_colors is not None
    np.testing.assert_allclose(part.vertex_colors, np.broadcast_to([1.0, 0, 0], part.vertex_colors.shape))


@pytest.mark.skipif(not HUBBLE.is_file(), reason=f"{HUBBLE} not available (shared evaluation data)")
def test_hubble_glb_loads_with_textures_and_renders(tmp_path):
    parts = load_parts(HUBBLE)
    assert len(parts) == 40
    assert 19000 < sum(len(p.faces) for p in parts) < 20000
    textured = [p for p in parts if p.texture is not None]
    assert textured and all(p.uv is not None and p.texture.shape[:2] == (1024, 1024) for p in textured)
    assert any(np.allclose(p.color, [1.0, 206 / 255, 70 / 255]) for p in parts)  # gold
    out = synthesize(SynthConfig(mesh=HUBBLE, out=tmp_path / "hubble", views=2, resolution=48, supersample=1))
    img = iio.imread(out / "views" / "000.png")
    a = img[..., 3] > 0
    assert 0.05 < a.mean() < 0.7
    rows, cols = np.nonzero(a)
    assert abs(rows.mean() - 23.5) < 10 and abs(cols.mean() - 23.5) < 10
    assert img[..., 2][a].mean() > 30  # blue solar panels and lit metal


def test_run_synth_raises_on_bad_input(tmp_path):
    missing = tmp_path / "nope.glb"
    with pytest.raises(SynthError, match="mesh file not found"):
        run_synth(SynthConfig(mesh=missing, out=tmp_path / "o1"))
    with pytest.raises(SynthError, match="satellite"):
        run_synth(SynthConfig(procedural="teapot", out=tmp_path / "o3"))
    with pytest.raises(SynthError, match="exactly one"):
        run_synth(SynthConfig(out=tmp_path / "o4"))  # neither mesh nor procedural
    assert not any(tmp_path.iterdir())  # nothing written


def _cli_exit(argv: list[str], capsys) -> tuple[int, str]:
    """Run ``python -m studio ARGV`` in-process: (exit code, stderr)."""
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    return e.value.code, capsys.readouterr().err


def test_synth_cli_reports_bad_input_in_one_line_with_exit_code_2(tmp_path, capsys):
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"this is not a gltf file")
    cases = [
        ([str(tmp_path / "nope.glb")], str(tmp_path / "nope.glb")),
        ([str(junk)], str(junk)),
        (["--procedural", "nosuch"], "satellite"),  # names the objects available
        ([], "--procedural"),  # neither mesh nor procedural
    ]
    for args, expect in cases:
        code, err = _cli_exit(["synth", *args, "--out", str(tmp_path / "out")], capsys)
        assert code == 2, (args, err)
        assert err.startswith("error: ") and err.strip().count("\n") == 0 and expect in err, (args, err)
    assert not (tmp_path / "out").exists()


def test_procedural_and_synth_do_not_import_each_other():
    """procedural builds meshes only; synth imports it; default_scene sits above both."""
    import ast

    import studio.data.procedural as procedural
    import studio.data.synth as synth_module

    def imported(module) -> set[str]:
        names = set()
        for node in ast.walk(ast.parse(Path(module.__file__).read_text())):  # functions' bodies too
            if isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
        return names

    assert not {"studio.data.synth", "studio.data.default_scene"} & imported(procedural)
    assert "studio.data.procedural" in imported(synth_module)
    assert "studio.data.default_scene" not in imported(synth_module)


def test_default_scene_is_cached(tmp_path):
    cfg = SynthConfig(**{**SMALL, "views": 3, "resolution": 32})
    folder = default_scene(tmp_path / "cache", config=cfg)
    assert (folder / ".complete").is_file() and len(list((folder / "views").glob("*.png"))) == 3
    stamp = (folder / "views" / "000.png").stat().st_mtime_ns
    assert default_scene(tmp_path / "cache", config=cfg) == folder
    assert (folder / "views" / "000.png").stat().st_mtime_ns == stamp  # reused, not re-rendered
    # other settings invalidate the cache
    default_scene(tmp_path / "cache", config=dataclasses.replace(cfg, views=4))
    assert len(list((folder / "views").glob("*.png"))) == 4
    assert [p.name for p in folder.parent.iterdir()] == [folder.name]  # no temporary folders left
