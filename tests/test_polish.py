"""The shader polish after the last iteration (studio/nds/polish.py): its samples against trimesh ray
casting, its schedule, and that it predicts held-out views better without touching the mesh."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from scene_utils import dented_sphere, make_scene, ring_cameras
from studio.data import load_dataset
from studio.metrics import psnr
from studio.nds.polish import cosine_lr, gbuffer_samples
from studio.nds.config import preset, scale_iterations
from studio.nds.session import ReconstructionSession
from studio.trainer import Trainer
from studio.overrides import with_settings


def test_samples_are_the_first_surface_hits_of_the_pixel_rays():
    mesh = dented_sphere(3)
    cams = ring_cameras(3, 48)
    V = torch.tensor(mesh.vertices, dtype=torch.float32)
    F = torch.tensor(mesh.faces, dtype=torch.int64)
    near, far = cams.near_far(torch.tensor([[-1.5] * 3, [1.5] * 3]))
    masks = torch.ones(3, 48, 48)
    masks[:, :, :24] = 0  # only the right half of each true mask: samples must respect it
    images = torch.rand(3, 48, 48, 3, generator=torch.Generator().manual_seed(0))
    s = gbuffer_samples(V, F, cams, images, masks, near, far)
    assert s["position"].shape[0] > 500 and bool((s["pixel"] % 48 >= 24).all())
    rays = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    pick = torch.randperm(len(s["pixel"]), generator=torch.Generator().manual_seed(1))[:200]
    origins, dirs = [], []
    for j in pick.tolist():
        i, p = int(s["view"][j]), int(s["pixel"][j])
        y, x = divmod(p, 48)
        K, R, t = cams.K[i].double(), cams.R[i].double(), cams.t[i].double()
        d = R.T @ torch.linalg.solve(K, torch.tensor([x, y, 1.0], dtype=torch.float64))  # pixel centres are integers
        origins.append((-R.T @ t).numpy())
        dirs.append((d / d.norm()).numpy())
    loc, ray_idx, _ = rays.intersects_location(np.array(origins), np.array(dirs), multiple_hits=True)
    first = {}
    for k, r in enumerate(ray_idx):
        dist = np.linalg.norm(loc[k] - origins[r])
        if r not in first or dist < first[r][0]:
            first[r] = (dist, loc[k])
    err = [np.linalg.norm(first[k][1] - s["position"][j].numpy()) for k, j in enumerate(pick.tolist()) if k in first]
    assert len(err) >= 190  # a sampled pixel's ray hits the mesh (a few graze the rim)
    assert np.median(err) < 1e-4 and np.percentile(err, 95) < 1e-3, (np.median(err), max(err))
    # colours are the true image's at those pixels; view directions point back to the camera
    j = pick[0].item()
    i, p = int(s["view"][j]), int(s["pixel"][j])
    assert torch.equal(s["color"][j], images[i].reshape(-1, 3)[p])
    to_cam = cams.centers[i] - s["position"][j]
    assert torch.allclose(s["view_dir"][j], to_cam / to_cam.norm(), atol=1e-5)


def test_cosine_schedule():
    assert cosine_lr(2e-3, 0, 100) == pytest.approx(2e-3)
    assert cosine_lr(2e-3, 50, 100) == pytest.approx(1e-3)
    assert cosine_lr(2e-3, 100, 100) == pytest.approx(0.0, abs=1e-12)
    assert all(cosine_lr(1.0, k, 10) >= cosine_lr(1.0, k + 1, 10) for k in range(10))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root, _ = make_scene(tmp_path_factory.mktemp("polish") / "scene", n_views=16, size=64)
    ds = load_dataset(root, holdout=4)
    cfg = scale_iterations(preset("default"), 150)
    cfg = with_settings(cfg, {"init.hull_resolution": 16})
    cfg = with_settings(cfg, {"polish.steps": 0})
    s = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    Trainer(s).run()
    return ds, s


def _heldout_psnr(session, ds) -> float:
    snap = session.snapshot()
    ho = ds.heldout
    return float(np.mean([psnr(snap.render(ho.cameras[i])["image"], ho.images[i].numpy(), ho.masks[i].numpy() > 0.5)
                          for i in range(len(ho))]))


def test_polish_predicts_heldout_views_better_and_leaves_the_mesh(trained):
    ds, s = trained
    before = _heldout_psnr(s, ds)
    V0, F0 = s.vertices.clone(), s.faces.clone()
    s.config = with_settings(s.config, {"polish.steps": 150, "polish.batch": 4096, "polish.epochs": 0.0})  # a length in steps
    assert s.polish_pending
    seen = []
    s.polish(lambda k, loss: seen.append((k, loss)))
    after = _heldout_psnr(s, ds)
    assert [k for k, _ in seen] == list(range(1, 151)) and all(math.isfinite(l) for _, l in seen)
    assert not s.polish_pending and s.polished_at == s.iteration
    assert torch.equal(s.vertices, V0) and torch.equal(s.faces, F0)
    assert np.mean([l for _, l in seen[-20:]]) < np.mean([l for _, l in seen[:20]])
    print(f"measured: held-out PSNR {before:.2f} -> {after:.2f} dB (+{after - before:.2f}, limit +1.0)")
    assert after > before + 1.0, (before, after)  # measured +4.6 dB
    assert any("polished" in m for m in s.messages)
    # the polish state survives a save / load; more training makes a polish pending again
    state = s.state_dict()
    s2 = ReconstructionSession.from_dataset(ds, s.config, log=lambda m: None)
    s2.load_state_dict(state)
    assert s2.polished_at == s.iteration and not s2.polish_pending
    s2.set_schedule(iterations=s2.state.iterations + 1)
    s2.step()
    assert s2.polish_pending


def test_polish_steps_scale_with_the_iterations_and_zero_turns_it_off():
    assert preset("default").polish.steps == 1000
    assert scale_iterations(preset("default"), 200).polish.steps == 100
    cfg = preset("default")
    cfg = with_settings(cfg, {"polish.steps": 0})
    assert scale_iterations(cfg, 200).polish.steps == 0


def test_polish_length_in_epochs_follows_the_number_of_samples():
    from studio.nds.polish import PolishConfig, polish_step_count

    assert polish_step_count(PolishConfig(steps=700), 10**6) == 700  # epochs 0: steps
    c = PolishConfig(steps=1000, batch=16384, epochs=20.0)
    assert polish_step_count(c, 1_677_583) == math.ceil(20 * 1_677_583 / 16384)  # DTU at 400x300: 2048 steps
    assert polish_step_count(c, 254_870) == math.ceil(20 * 254_870 / 16384)  # the satellite: 312
    assert polish_step_count(PolishConfig(steps=0, epochs=20.0), 10**6) == 0  # steps 0 still turns it off
    cfg = scale_iterations(preset("default"), 200)
    assert cfg.polish.epochs == pytest.approx(preset("default").polish.epochs / 10)


def test_an_epoch_polish_runs_its_computed_steps_and_decays_to_zero(tmp_path):
    root, _ = make_scene(tmp_path / "scene", n_views=6, size=32)
    ds = load_dataset(root)
    cfg = scale_iterations(preset("default"), 20)
    cfg = with_settings(cfg, {"remesh.iterations": ()})
    cfg = with_settings(cfg, {"polish.batch": 512, "polish.epochs": 1.5})
    s = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    Trainer(s).run()
    assert not s.polish_pending and s.polished_at == 20
    S = int(sum(m.sum() for m in ds.masks))  # upper bound: pixels inside the true masks
    assert 1 <= s.polish_steps <= math.ceil(1.5 * S / 512)
    assert len(s.polish_history) == s.polish_steps
