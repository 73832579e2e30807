"""Tests of studio.poses: camera recovery from silhouettes, alignment, Dice, input errors, CLI.

The sequence is an asymmetric box-plus-cylinder shape rendered by ``studio.data.synth`` (which
rasterizes with ``studio.render``) from 12 tumbling cameras at 64 x 64; its ``poses.json``
holds the true cameras, which the recovery never sees.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from studio.cameras import intrinsics_from_fov
from studio.data import DatasetError, load_dataset
from studio.poses import (
    Candidates,
    PosesConfig,
    SmoothConfig,
    evaluate_poses,
    fit_constant_rate,
    fit_preset,
    load_views,
    recover_poses,
    select_sequence,
)
from studio.poses.rotations import (
    Similarity,
    align_trajectory,
    geodesic_deg,
    pose_errors,
    so3_exp,
    so3_log,
    super_fibonacci,
    umeyama,
)
from studio.poses.silhouettes import dice_loss, tversky_loss

N_VIEWS, SIZE, FOV = 12, 64, 25.0
# Measured on this scene (true shape as the model, settings of the `recovered` fixture): mean geodesic
# error 2.1 deg, max 4.2 deg, translation 2.9 % (64 x 64 pixels: one pixel is ~2 deg of rotation).
MAX_MEAN_DEG, MAX_DEG, MAX_TRANS_PCT = 5.0, 10.0, 7.0


@pytest.fixture(autouse=True)
def _one_thread():
    """The CPU is shared with other work: one thread keeps the timing predictable (two threads on
    two busy cores ran the recovery 10x slower, measured before OMP_WAIT_POLICY=PASSIVE)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _shape() -> trimesh.Trimesh:
    """A box with a cylinder off one end and a fin off one side: no rotational symmetry."""
    box = trimesh.creation.box((1.2, 0.7, 0.45))
    cyl = trimesh.creation.cylinder(radius=0.16, height=0.9, sections=16)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cyl.apply_translation([0.75, 0.2, 0.1])
    fin = trimesh.creation.box((0.15, 0.5, 0.12))
    fin.apply_translation([-0.4, -0.55, 0.0])
    return trimesh.util.concatenate([box, cyl, fin])


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from studio.data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("poses")
    _shape().export(root / "shape.ply")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        synthesize(SynthConfig(mesh=root / "shape.ply", out=root / "scene", views=N_VIEWS, resolution=SIZE,
                               supersample=2, fov=FOV, trajectory="tumble", seed=0))
    finally:
        torch.set_num_threads(n)
    return root


@pytest.fixture(scope="module")
def recovered(scene, tmp_path_factory) -> tuple[Path, str]:
    """``python -m studio poses`` on the scene, once for the module: (output folder, stdout)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("recovered") / "nds"
    cfg = PosesConfig(scene / "scene", out=out, init_mesh=scene / "shape.ply", fov=FOV, preset="fast",
                      starts=24, search_steps=30, steps=100, rounds=0, threads=1)
    buf = io.StringIO()
    n = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(buf):
            assert cfg.run() == 0
    finally:
        torch.set_num_threads(n)
    return out, buf.getvalue()


# ------------------------------------------------------------------------------- the Dice loss
def test_dice_loss_by_hand():
    pred = torch.tensor([[[1.0, 0.5], [0.0, 0.0]]])
    gt = torch.tensor([[[1.0, 1.0], [0.0, 0.0]]])
    # intersection 1.5, sums 1.5 + 2 -> 1 - 3 / 3.5 = 1/7
    assert float(dice_loss(pred, gt, eps=0.0)) == pytest.approx(1 / 7)
    # with the smoothing term (1 pixel): 1 - (3 + 1) / (3.5 + 1)
    assert float(dice_loss(pred, gt)) == pytest.approx(1 - 4 / 4.5)
    assert float(dice_loss(gt, gt, eps=0.0)) == 0.0
    assert float(dice_loss(gt, 1 - gt, eps=0.0)) == 1.0
    # two empty masks agree perfectly thanks to eps
    z = torch.zeros(1, 2, 2)
    assert float(dice_loss(z, z)) == 0.0
    # Tversky at 0.5 is Dice; below 0.5 false positives cost less than false negatives
    assert float(tversky_loss(pred, gt, 0.5, eps=0.0)) == pytest.approx(1 / 7)
    over = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])  # one false positive
    under = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])  # one false negative
    assert float(tversky_loss(over, gt, 0.2, 0.0)) < float(tversky_loss(under, gt, 0.2, 0.0))
    # per view, differentiable
    p = torch.rand(3, 4, 4, requires_grad=True)
    loss = dice_loss(p, (torch.rand(3, 4, 4) > 0.5).float())
    assert loss.shape == (3,)
    loss.sum().backward()
    assert torch.isfinite(p.grad).all()


# ------------------------------------------------------------------------------- rotations
def test_so3_exp_log_match_scipy_and_have_exact_gradients():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(50, 3))
    w *= (rng.uniform(0, 3.0, 50) / np.linalg.norm(w, axis=1))[:, None]  # angles below pi
    R = so3_exp(torch.tensor(w)).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_log(torch.tensor(R)).numpy(), w, atol=1e-9)
    # gradients, also in the Taylor branch at (and next to) zero
    for scale in (1.0, 1e-5, 0.0):
        x = (torch.randn(2, 3, dtype=torch.float64) * scale).requires_grad_(True)
        torch.autograd.gradcheck(lambda v: so3_exp(v), (x,))
    x = torch.randn(2, 3, dtype=torch.float64).requires_grad_(True)
    torch.autograd.gradcheck(lambda v: so3_log(so3_exp(v)), (x,))


def test_super_fibonacci_covers_so3():
    G = super_fibonacci(48)
    np.testing.assert_allclose(G @ np.swapaxes(G, 1, 2), np.broadcast_to(np.eye(3), G.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(G), 1.0)
    probe = Rotation.random(4000, random_state=1).as_matrix()
    nearest = geodesic_deg(probe[:, None], G[None]).min(1)
    # measured: the farthest of 4000 random rotations is 64 deg from the set (mean 33); five
    # random sets of 48 leave holes of 71-94 deg
    assert nearest.max() < 68, nearest.max()
    assert nearest.mean() < 36, nearest.mean()
    random_holes = [geodesic_deg(probe[:, None], Rotation.random(48, random_state=s).as_matrix()[None]).min(1).max()
                    for s in range(3)]
    assert nearest.max() < min(random_holes)
    assert geodesic_deg(G[:, None], G[None])[~np.eye(48, dtype=bool)].min() > 10  # no duplicates


# ------------------------------------------------------------------------------- alignment
def _random_cameras(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(size=(n, 3)) + np.array([0, 0, 6.0])
    return R, t


def test_umeyama_recovers_a_similarity_exactly():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(20, 3))
    Q = Rotation.random(random_state=3).as_matrix()
    s, p = 2.7, np.array([0.3, -1.2, 4.0])
    dst = s * src @ Q.T + p
    sim = umeyama(src, dst)
    assert sim.scale == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(sim.Q, Q, atol=1e-12)
    np.testing.assert_allclose(sim.p, p, atol=1e-12)
    # a reflection in the data must not produce an improper "rotation"
    sim2 = umeyama(src, dst * np.array([1, 1, -1]))
    assert np.linalg.det(sim2.Q) == pytest.approx(1.0)


@pytest.mark.parametrize("method", ["rotations", "centres"])
def test_trajectory_alignment_recovers_the_gauge(method):
    R_true, t_true = _random_cameras(15, 4)
    gauge = Similarity(0.4, Rotation.random(random_state=5).as_matrix(), np.array([2.0, -1.0, 0.5]))
    # the recovered frame is the true one moved by the inverse gauge: X_rec = Q^T (X_true - p) / s
    inv_Q = gauge.Q.T
    inv = Similarity(1 / gauge.scale, inv_Q, -inv_Q @ gauge.p / gauge.scale)
    R_rec, t_rec = inv.cameras(R_true, t_true)
    sim = align_trajectory(R_rec, t_rec, R_true, t_true, method)
    assert sim.scale == pytest.approx(gauge.scale, rel=1e-9)
    np.testing.assert_allclose(sim.Q, gauge.Q, atol=1e-9)
    np.testing.assert_allclose(sim.p, gauge.p, atol=1e-9)
    err = pose_errors(R_rec, t_rec, R_true, t_true, sim)
    assert err["rotation_error_deg"]["mean_geodesic"] < 1e-6
    assert err["translation_error_pct"]["max"] < 1e-6
    # and a known perturbation shows up as exactly that error
    R_bad = Rotation.from_rotvec([0.0, 0.0, math.radians(3.0)]).as_matrix() @ R_rec[0]
    err = pose_errors(np.concatenate([R_bad[None], R_rec[1:]]), t_rec, R_true, t_true, sim)
    assert err["per_view_rotation_deg"][0] == pytest.approx(3.0, abs=1e-6)
    assert err["rotation_error_deg"]["mean_abs_euler_xyz"][2] == pytest.approx(3.0 / 15, abs=1e-6)


# ---------------------------------------------------------------------------- initial model
def test_box_from_silhouettes_recovers_an_ellipsoids_axes():
    """Interlacing of the silhouette moments: max / min eigenvalues give the longest and shortest axes."""
    from studio.poses import SilhouetteRenderer, box_from_silhouettes

    semi = np.array([1.0, 0.6, 0.3])
    m = trimesh.creation.icosphere(subdivisions=3)
    r = SilhouetteRenderer(torch.tensor(m.vertices * semi, dtype=torch.float32), torch.tensor(m.faces))
    R = torch.tensor(Rotation.random(40, random_state=3).as_matrix(), dtype=torch.float32)
    t = torch.tensor([0.0, 0.0, 30.0]).expand(40, 3)  # far away: nearly orthographic
    K = intrinsics_from_fov(5.0, 96, 96).expand(40, 3, 3)
    with torch.no_grad():
        masks = (r(R, t, K, (96, 96)) > 0.5).float()
    axes = box_from_silhouettes(masks, K) * 30.0  # normalized image units x depth
    np.testing.assert_allclose(axes, semi, rtol=0.1)


def _silhouettes(mesh: trimesh.Trimesh, n: int = 40, seed: int = 3):
    from studio.poses import SilhouetteRenderer

    r = SilhouetteRenderer(torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces))
    R = torch.tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=torch.float32)
    t = torch.tensor([0.0, 0.0, 30.0]).expand(n, 3)
    K = intrinsics_from_fov(12.0, 128, 128).expand(n, 3, 3)
    with torch.no_grad():
        return (r(R, t, K, (128, 128)) > 0.5).float(), K


def test_parts_model_measures_bus_and_wings_from_silhouettes():
    """LEO's hand-built model (a bus box and a slab for the wings), measured automatically."""
    from studio.poses import parts_from_silhouettes

    bus = trimesh.creation.box((1.2, 1.6, 1.2))
    wings = trimesh.creation.box((0.05, 6.4, 1.1))  # thin, long, through the bus
    masks, K = _silhouettes(trimesh.util.concatenate([bus, wings]))
    V, F, desc = parts_from_silhouettes(masks, K)
    V = V * 30.0  # units of the depth -> model units
    ext = V.max(0) - V.min(0)
    np.testing.assert_allclose(ext[1], 6.4, rtol=0.05)  # span along y
    # 40 random views see the wings only nearly edge-on, so the bus comes out 10-25% large
    # (measured 1.49 x 1.96; LEO's hand-made model was rougher still, and suffices)
    bus_part = V[:8]  # the first box of the concatenation is the bus
    np.testing.assert_allclose(bus_part.max(0) - bus_part.min(0), [1.2, 1.6, 1.2], rtol=0.3)
    wing_part = V[8:]
    np.testing.assert_allclose((wing_part.max(0) - wing_part.min(0))[[1, 2]], [6.4, 1.1], rtol=0.05)
    assert (wing_part.max(0) - wing_part.min(0))[0] < 0.4  # a thin slab (measured 0.34)
    assert "bus" in desc
    # a plain box has no wings: the caller falls back to the moments' box
    assert parts_from_silhouettes(*_silhouettes(trimesh.creation.box((2.0, 1.0, 0.6)))) is None


# ------------------------------------------------------------------------ smooth selection
def _distracted_candidates(n: int = 20, C: int = 4, seed: int = 0):
    """A constant-rate trajectory hidden among random candidates, not always ranked first."""
    rng = np.random.default_rng(seed)
    w = np.radians([4.0, -7.0, 3.0])
    R0 = Rotation.random(random_state=seed).as_matrix()
    truth = Rotation.from_rotvec(np.arange(n)[:, None] * w[None]).as_matrix() @ R0
    R = Rotation.random(n * C, random_state=seed + 1).as_matrix().reshape(n, C, 3, 3)
    loss = rng.uniform(0.05, 0.08, (n, C))
    slot = rng.integers(0, C, n)
    noise = Rotation.from_rotvec(rng.normal(scale=math.radians(2), size=(n, 3))).as_matrix()
    R[np.arange(n), slot] = noise @ truth
    loss[np.arange(n), slot] = rng.uniform(0.06, 0.09, n)  # the true pose is often not the best fit
    return Candidates(R, np.zeros((n, C, 3)), loss), truth, slot


def test_viterbi_and_constant_rate_pick_the_smooth_trajectory():
    cands, truth, slot = _distracted_candidates()
    assert (np.argmin(cands.loss, 1) != slot).mean() > 0.5  # the best fits alone are wrong
    idx = select_sequence(cands, SmoothConfig())
    assert (idx == slot).mean() >= 0.9
    fit = fit_constant_rate(cands, SmoothConfig(), hypotheses=1)[0]
    assert fit.inliers >= 0.9
    assert geodesic_deg(fit.predict(len(truth)), truth).max() < 5


# --------------------------------------------------------------------------------- recovery
def test_recovers_tumbling_cameras_from_silhouettes(scene, recovered):
    """The true shape as the model (rounds 0: nothing to refit), the cameras from scratch."""
    out, _ = recovered
    seq = load_views(scene / "scene")
    assert len(seq) == N_VIEWS and seq.truth is not None
    ds = load_dataset(out)
    R, t = ds.cameras.R.double().numpy(), ds.cameras.t.double().numpy()
    sim = align_trajectory(R, t, seq.truth.R, seq.truth.t)
    err = pose_errors(R, t, seq.truth.R, seq.truth.t, sim, seq.truth.object_center)
    rot, trans = err["rotation_error_deg"], err["translation_error_pct"]
    assert rot["mean_geodesic"] < MAX_MEAN_DEG, err["per_view_rotation_deg"]
    assert rot["max_geodesic"] < MAX_DEG, err["per_view_rotation_deg"]
    assert trans["mean"] < MAX_TRANS_PCT, err["per_view_translation_pct"]
    # the cameras are in the model's frame, which is the truth's here: the gauge is ~ identity
    assert sim.scale == pytest.approx(1.0, abs=0.1)
    assert geodesic_deg(sim.Q, np.eye(3)) < 2 * MAX_MEAN_DEG
    report = json.loads((out / "pose_report.json").read_text())
    assert report["dice_loss"]["mean"] < 0.1
    assert report["trajectory"]["mean_rotation_per_frame_deg"] == pytest.approx(30.0, abs=3)  # 1 turn / 12


def test_recover_poses_api_matches_its_inputs(scene):
    """In-process: the result's shapes and frame, on a cheap setting (accuracy is tested above)."""
    seq = load_views(scene / "scene")
    m = trimesh.load(scene / "shape.ply", process=False)
    cfg = fit_preset("fast")
    cfg.search.starts, cfg.search.steps, cfg.refine.steps, cfg.model.rounds = 8, 4, 2, 0
    cfg.refine.resolutions = (32,)
    res = recover_poses(seq.masks[:4], intrinsics_from_fov(FOV, SIZE, SIZE), cfg,
                        (torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces)), log=lambda s: None)
    assert res.R.shape == (4, 3, 3) and res.t.shape == (4, 3) and res.K.shape == (4, 3, 3) and res.dice.shape == (4,)
    np.testing.assert_allclose(res.R @ np.swapaxes(res.R, 1, 2), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(res.vertices, m.vertices, atol=1e-4)  # output frame = the mesh's
    assert [s["stage"] for s in res.stages][0] == "coarse search + selection"


# -------------------------------------------------------------------------------- bad input
def _rgba(path: Path, mask: np.ndarray) -> None:
    a = (mask * 255).astype(np.uint8)
    iio.imwrite(path, np.stack([a, a, a, a], -1))


def test_bad_input_names_the_file(tmp_path):
    disk = np.zeros((16, 16))
    disk[4:12, 5:11] = 1
    # no images at all
    (tmp_path / "a" / "views").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"views: no \.png images"):
        load_views(tmp_path / "a")
    # neither layout
    (tmp_path / "b").mkdir()
    with pytest.raises(DatasetError, match="no views/ folder"):
        load_views(tmp_path / "b")
    # mismatched mask count, unpaired names
    (tmp_path / "c" / "images").mkdir(parents=True)
    (tmp_path / "c" / "masks").mkdir()
    for i in range(3):
        iio.imwrite(tmp_path / "c" / "images" / f"img{i}.png", np.zeros((16, 16, 3), np.uint8))
    for i in range(2):
        iio.imwrite(tmp_path / "c" / "masks" / f"m{i}.png", (disk * 255).astype(np.uint8))
    with pytest.raises(DatasetError, match=r"masks: 2 masks for 3 images") as e:
        load_views(tmp_path / "c")
    assert str(tmp_path / "c" / "masks") in str(e.value) and "\n" not in str(e.value)
    # an RGB view (no alpha channel)
    (tmp_path / "d" / "views").mkdir(parents=True)
    _rgba(tmp_path / "d" / "views" / "000.png", disk)
    iio.imwrite(tmp_path / "d" / "views" / "001.png", np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"001\.png: no alpha channel"):
        load_views(tmp_path / "d")
    # an empty mask, and a size mismatch
    (tmp_path / "e" / "views").mkdir(parents=True)
    _rgba(tmp_path / "e" / "views" / "000.png", disk)
    _rgba(tmp_path / "e" / "views" / "001.png", np.zeros((16, 16)))
    with pytest.raises(DatasetError, match=r"001\.png: empty mask"):
        load_views(tmp_path / "e")
    _rgba(tmp_path / "e" / "views" / "001.png", np.ones((8, 16)))
    with pytest.raises(DatasetError, match=r"001\.png: size 16x8 differs"):
        load_views(tmp_path / "e")
    # images + masks paired by name load
    (tmp_path / "f" / "images").mkdir(parents=True)
    (tmp_path / "f" / "masks").mkdir()
    for name in ("b", "a"):
        iio.imwrite(tmp_path / "f" / "images" / f"{name}.jpg", np.zeros((16, 16, 3), np.uint8))
        iio.imwrite(tmp_path / "f" / "masks" / f"{name}.png", (disk * 255).astype(np.uint8))
    seq = load_views(tmp_path / "f")
    assert seq.names == ["a", "b"] and seq.layout == "images+masks"
    assert float(seq.masks[0].sum()) == disk.sum()
    # a malformed truth file
    (tmp_path / "f" / "poses.json").write_text('{"cameras": [{"name": "a"}]}')
    with pytest.raises(DatasetError, match=r"poses\.json: camera 0 lacks K, R or t"):
        load_views(tmp_path / "f")


# ------------------------------------------------------------------------------------- CLI
def test_cli_writes_a_loadable_nds_dataset(scene, recovered):
    out, stdout = recovered
    ds = load_dataset(out)
    assert ds.format == "nds" and len(ds) == N_VIEWS and (ds.width, ds.height) == (SIZE, SIZE)
    assert ds.bbox_source.startswith("bbox.txt")
    lo, hi = ds.bbox.numpy()
    V = trimesh.load(out / "model.ply", process=False).vertices
    assert (V.min(0) >= lo).all() and (V.max(0) <= hi).all()
    # the copied views are the input files
    np.testing.assert_array_equal(iio.imread(out / "views" / "000.png"), iio.imread(scene / "scene" / "views" / "000.png"))
    report = json.loads((out / "pose_report.json").read_text())
    assert report["views"] == N_VIEWS and "gauge" in report["errors"]["note"]
    assert "vs truth: rotation" in stdout
    # the written cameras are the report's: re-evaluating them gives the same error
    seq = load_views(scene / "scene")
    R, t = ds.cameras.R.double().numpy(), ds.cameras.t.double().numpy()
    e = evaluate_poses(_result_of(R, t), seq.truth)
    assert e["rotation_error_deg"]["mean_geodesic"] == pytest.approx(report["errors"]["rotation_error_deg"]["mean_geodesic"], abs=1e-3)
    assert e["translation_error_pct"]["mean"] == pytest.approx(report["errors"]["translation_error_pct"]["mean"], abs=1e-3)
    # the sun as each camera saw it travels with the recovered cameras (camera axes)
    truth = json.loads((scene / "scene" / "poses.json").read_text())["cameras"]
    l_cam = np.stack([np.asarray(c["R"]) @ np.asarray(c["light_dir"]) for c in truth])
    assert ds.light_source == "light_dirs.txt"
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, ds.light_dirs.double().numpy()), l_cam, atol=1e-5)


def _result_of(R, t):
    from studio.poses import PoseResult

    n = len(R)
    return PoseResult(R, t, np.zeros((n, 3, 3)), np.zeros(n), np.zeros((1, 3)), np.zeros((0, 3), dtype=np.int64), "test")


def test_cli_errors_are_one_line(tmp_path, capsys):
    from studio.cli import run_command

    (tmp_path / "views").mkdir()
    assert run_command(PosesConfig(tmp_path)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "views: no .png images" in err and "\n" not in err


# -------------------------------------------------------------------------------- studio stage
def test_studio_pose_stage_shows_the_frusta_converging(scene, tmp_path):
    """Views without cameras: the studio's pose stage moves one frustum per view as the
    estimates come in, then leaves a dataset that loads with cameras."""
    import shutil

    import viser
    from net_utils import free_port

    from studio.data import DatasetError
    from studio.ui.poses_live import PoseStage, read_without_cameras

    src = scene / "scene" / "views"
    views = tmp_path / "nocams" / "views"
    views.mkdir(parents=True)
    for f in sorted(src.glob("*.png")):
        shutil.copyfile(f, views / f.name)
    with pytest.raises(DatasetError):
        load_dataset(tmp_path / "nocams")
    seq = read_without_cameras(tmp_path / "nocams")
    assert seq is not None and len(seq) == N_VIEWS
    assert read_without_cameras(tmp_path) is None  # nothing to read there

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        stage = PoseStage(server, tmp_path / "nocams", tmp_path / "out", fov=FOV, preset="fast", min_interval=0.0, seq=seq)
        cfg = stage.config
        cfg.starts, cfg.search_steps, cfg.steps, cfg.rounds, cfg.threads = 8, 6, 10, 0, 1
        seen: list[tuple[str, np.ndarray]] = []
        show = stage.show

        def recording_show(R, t, label):
            show(R, t, label)
            seen.append((label, np.array([h.position for h in stage.frusta])))

        stage.show = recording_show  # type: ignore[method-assign]
        out = stage.start().wait(log=lambda m: None)
        assert stage.error is None
        assert len(stage.frusta) == N_VIEWS and stage.updates >= 3
        assert seen[0][0].startswith("coarse search") and seen[-1][0] == "done"
        assert not np.allclose(seen[0][1], seen[-1][1])  # they moved
        ds = load_dataset(out)
        assert len(ds) == N_VIEWS and (out / "pose_report.json").exists()
        C = ds.cameras.centers.double().numpy()
        np.testing.assert_allclose(C, seen[-1][1], atol=1e-4)  # the frusta end where the cameras are
        stage.clear()
        assert stage.frusta == []
    finally:
        server.stop()
