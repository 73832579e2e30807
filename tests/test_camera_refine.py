"""Per-view camera corrections optimized with the mesh (``optim.lr_cameras``): the correction's
maths against scipy and finite differences, and a scene whose cameras were knocked off by known
rotations, pulled back by the silhouette and shading losses on the true, frozen mesh."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from scene_utils import make_scene
from studio.cameras import Cameras
from studio.data import load_dataset
from studio.nds.camera_refine import corrected, recentre_, to_world
from studio.nds.config import preset
from studio.nds.session import ReconstructionSession
from studio.normalization import Normalization
from studio.overrides import with_settings


def _cams(n: int, dtype=torch.float64) -> Cameras:
    g = torch.Generator().manual_seed(0)
    R = torch.tensor(Rotation.random(n, random_state=1).as_matrix(), dtype=dtype)
    t = torch.randn(n, 3, generator=g, dtype=dtype) + torch.tensor([0.0, 0.0, 4.0], dtype=dtype)
    K = torch.tensor([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]], dtype=dtype).expand(n, 3, 3).clone()
    return Cameras(K, R, t, 64, 64)


def test_a_correction_is_a_rotation_and_a_shift_on_the_camera_side():
    cams = _cams(4)
    zero = corrected(cams, torch.zeros(4, 6, dtype=torch.float64))
    assert torch.equal(zero.R, cams.R) and torch.equal(zero.t, cams.t)
    delta = torch.tensor(np.random.default_rng(2).normal(scale=0.05, size=(4, 6)))
    c = corrected(cams, delta)
    Rd = torch.tensor(Rotation.from_rotvec(delta[:, :3].numpy()).as_matrix())  # independent Rodrigues
    torch.testing.assert_close(c.R, Rd @ cams.R)
    X = torch.randn(5, 3, dtype=torch.float64)
    want = torch.einsum("nij,nkj->nki", Rd, cams.world_to_camera(X)) + delta[:, None, 3:]
    torch.testing.assert_close(c.world_to_camera(X), want)


def test_the_correction_gradient_matches_finite_differences():
    cams = _cams(3)
    X = torch.randn(6, 3, dtype=torch.float64)

    def pixels(delta):
        return corrected(cams, delta).project(X)[0]

    delta = (0.02 * torch.randn(3, 6, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(pixels, (delta,))
    zero = torch.zeros(3, 6, dtype=torch.float64, requires_grad=True)  # exactly at zero too
    assert torch.autograd.gradcheck(pixels, (zero,))


def test_recentre_and_the_world_round_trip():
    d = torch.randn(5, 6)
    recentre_(d)
    assert d.mean(0).abs().max() < 1e-6
    cams = _cams(3, torch.float32)
    norm = Normalization.from_bbox(torch.tensor([[-1.0, -2.0, 0.5], [3.0, 1.0, 2.5]]))
    back = to_world(norm.cameras(cams), norm)
    torch.testing.assert_close(back.t, cams.t, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(back.R, cams.R)


def _rotation_error_deg(A: torch.Tensor, B: torch.Tensor) -> np.ndarray:
    rel = (A.transpose(1, 2) @ B).detach().double().numpy()
    return np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))


@pytest.mark.parametrize("lr", [2e-3])
def test_refinement_pulls_knocked_cameras_back(tmp_path, lr):
    root, _ = make_scene(tmp_path / "scene", n_views=12, size=64)
    ds = load_dataset(root)
    rng = np.random.default_rng(3)
    w = rng.normal(size=(len(ds.cameras), 3))
    w = w / np.linalg.norm(w, axis=1, keepdims=True) * np.radians(1.5)  # 1.5 degrees each
    w -= w.mean(0)  # a knock the gauge can undo (their mean is what the images cannot see)
    knock = torch.tensor(Rotation.from_rotvec(w).as_matrix(), dtype=torch.float32)
    truth = ds.cameras
    knocked = Cameras(truth.K, knock @ truth.R, (knock @ truth.t[..., None])[..., 0], truth.width, truth.height)
    cfg = with_settings(preset("default"), {
        "init.kind": "mesh", "init.mesh": root / "gt_mesh.ply", "optim.lr_vertices": 0.0, "optim.lr_cameras": lr,
        "optim.iterations": 200, "optim.views_per_iter": 4, "optim.precision": "fp32", "remesh.iterations": (),
        "polish.steps": 0, "polish.epochs": 0.0, "texture.enabled": False})
    s = ReconstructionSession(ds.images, ds.masks, knocked, ds.bbox, cfg, log=lambda m: None)
    before = _rotation_error_deg(s.training_cameras().R, s.norm.cameras(truth).R)
    while s.iteration < s.state.iterations:
        s.step()
    after = _rotation_error_deg(s.training_cameras().R, s.norm.cameras(truth).R)
    print(f"rotation error: {before.mean():.2f} deg -> {after.mean():.2f} deg")
    assert after.mean() < 0.5 * before.mean(), (before.mean(), after.mean())
    # fixed cameras (lr 0) are not moved, and their corrections stay zero
    s0 = ReconstructionSession(ds.images, ds.masks, knocked, ds.bbox, with_settings(cfg, {"optim.lr_cameras": 0.0,
                               "optim.iterations": 5}), log=lambda m: None)
    while s0.iteration < 5:
        s0.step()
    assert s0.camera_optimizer is None and float(s0.camera_delta.detach().abs().sum()) == 0.0


def test_cameras_recovered_by_studio_poses_are_refined_unless_said_otherwise(tmp_path):
    from studio.evaluation import cameras_refined
    from studio.nds.camera_refine import for_dataset
    from studio.recipe import config_dict

    root, _ = make_scene(tmp_path / "scene", n_views=4, size=32)
    cfg = preset("default")
    calibrated = load_dataset(root)
    assert not calibrated.cameras_recovered
    assert for_dataset(cfg, calibrated) == (cfg, [])  # a calibration stays as given (NDS)
    (root / "pose_report.json").write_text("{}")  # what `studio poses` writes beside its views
    ds = load_dataset(root)
    assert ds.cameras_recovered
    refined, notes = for_dataset(cfg, ds)
    assert refined.optim.lr_cameras == cfg.optim.lr_cameras_recovered > 0
    assert len(notes) == 1 and "pose_report.json" in notes[0] and "lr_cameras_recovered=0" in notes[0]
    assert for_dataset(refined, ds) == (refined, [])  # idempotent: a saved run resumes as it was
    off = with_settings(cfg, {"optim.lr_cameras_recovered": 0.0})
    assert for_dataset(off, ds) == (off, [])
    own = with_settings(cfg, {"optim.lr_cameras": 3e-4})
    assert for_dataset(own, ds)[0].optim.lr_cameras == 3e-4  # an explicit step size wins
    # evaluate aligns the held-out cameras of exactly those runs
    assert cameras_refined({"recon": config_dict(refined)}) and not cameras_refined({"recon": config_dict(cfg)})
    assert not cameras_refined({})  # a NeRF run's or an old run's config
    s = ReconstructionSession.from_dataset(ds, with_settings(cfg, {"optim.iterations": 1}), log=lambda m: None)
    assert s.camera_optimizer is not None and any("refined with the mesh" in m for m in s.messages)
