"""The volumetric (NeRF) baseline, studio/nerf: compositing against a hand computation, the hash
encoding against its slow reference and finite differences, rays against Camera.project, a
tiny scene fitted measurably, the render contract, exact resume, and the run folder and
checkpoint round trips (the checkpoint read back in a process without the training code)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from scene_utils import dented_sphere, render_truth, ring_cameras
from studio.cameras import Cameras, intrinsics_from_fov
from studio.nerf.config import NerfConfig, nerf_config_from_dict, nerf_config_to_dict
from studio.nerf.field import RadianceField, load_field, read_field_checkpoint, save_field
from studio.nerf.hashgrid import GridLayout, grid_layout, hash_encode, hash_encode_jacobian, hash_encode_reference
from studio.nerf.render import composite, pixel_rays, ray_box, transmittance
from studio.trainer import Trainer
from studio.overrides import with_settings

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------- compositing
def test_compositing_two_slabs_matches_the_hand_computation():
    # Ray 0 crosses slab A (t in [1, 2): sigma 0.7, red) and slab B (t in [3, 4): sigma 2.0,
    # blue); ray 1 only slab B. Piecewise-constant density: the quadrature is exact when the
    # slab boundaries fall on sample-interval boundaries (midpoints t, spacing dt).
    dt = 0.25
    tA = torch.arange(1 + dt / 2, 2, dt)
    tB = torch.arange(3 + dt / 2, 4, dt)
    red, blue = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    t = torch.cat([tA, tB, tB])
    sigma = torch.cat([torch.full_like(tA, 0.7), torch.full_like(tB, 2.0), torch.full_like(tB, 2.0)])
    rgb = torch.cat([red.expand(len(tA), 3), blue.expand(len(tB), 3), blue.expand(len(tB), 3)])
    ray = torch.cat([torch.zeros(len(tA) + len(tB), dtype=torch.long), torch.ones(len(tB), dtype=torch.long)])
    out = composite(sigma, rgb, t, dt, ray, 3)  # ray 2 has no samples
    aA, aB = 1 - math.exp(-0.7), 1 - math.exp(-2.0)
    want0 = aA * red + (1 - aA) * aB * blue
    assert torch.allclose(out["color"][0], want0, atol=1e-6)
    assert torch.allclose(out["color"][1], aB * blue, atol=1e-6)
    assert out["opacity"][0].item() == pytest.approx(1 - (1 - aA) * (1 - aB), abs=1e-6)
    assert out["opacity"][1].item() == pytest.approx(aB, abs=1e-6)
    assert out["opacity"][2].item() == 0 and out["color"][2].abs().sum() == 0
    # depth: sum_i T_i alpha_i t_i, by hand over slab B's samples for ray 1
    a = 1 - math.exp(-2.0 * dt)
    depth_B = sum((1 - a) ** i * a * float(tB[i]) for i in range(len(tB)))
    assert out["depth"][1].item() == pytest.approx(depth_B, abs=1e-5)
    assert out["weights"].sum().item() == pytest.approx(out["opacity"].sum().item(), abs=1e-6)


def test_transmittance_is_per_ray_even_after_a_long_opaque_prefix():
    # A float32 running sum over all rays would swallow ray 1's small optical depths.
    tau = torch.cat([torch.full((1000,), 50.0), torch.full((4,), 1e-3)])
    ray = torch.cat([torch.zeros(1000, dtype=torch.long), torch.ones(4, dtype=torch.long)])
    T = transmittance(tau, ray, 2)
    want = torch.exp(-torch.arange(4) * 1e-3)
    assert torch.allclose(T[1000:], want, atol=1e-7)


def test_distortion_loss_matches_its_quadratic_definition():
    from studio.nerf.render import distortion

    g = torch.Generator().manual_seed(4)
    counts = [5, 0, 9, 1]
    ray = torch.repeat_interleave(torch.arange(4), torch.tensor(counts))
    t = torch.cat([torch.sort(torch.rand(c, generator=g)).values for c in counts]) + 2.0
    w = torch.rand(len(t), generator=g, dtype=torch.float64).float()
    got = distortion(w, t, 0.01, ray, 4)
    for r in range(4):
        wr, tr = w[ray == r].double(), t[ray == r].double()
        want = (wr[:, None] * wr[None] * (tr[:, None] - tr[None]).abs()).sum() + (wr.square() * 0.01 / 3).sum()
        assert got[r].item() == pytest.approx(want.item(), rel=1e-5, abs=1e-7)


# ---------------------------------------------------------------------------------- hash grid
LAYOUTS = [grid_layout(3, 2, 9, 4, 16), grid_layout(4, 3, 10, 3, 40)]  # dense and hashed levels


@pytest.mark.parametrize("layout", LAYOUTS, ids=["dense+hashed", "hashed-F3"])
def test_hash_encoding_matches_the_int64_reference(layout: GridLayout):
    assert any(layout.dense) and not all(layout.dense)
    g = torch.Generator().manual_seed(0)
    table = torch.randn(layout.levels * layout.table_size, layout.features, generator=g)
    x = torch.rand(300, 3, generator=g)
    x[:4] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.25, 1 - 1e-7], [1e-9, 0.999, 0.3]])
    fast = hash_encode(x, table, layout)
    ref = hash_encode_reference(x, table, layout)
    assert fast.shape == (300, layout.out_features)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("layout", LAYOUTS, ids=["dense+hashed", "hashed-F3"])
def test_hash_encoding_gradients_match_finite_differences(layout: GridLayout):
    g = torch.Generator().manual_seed(1)
    table = torch.randn(layout.levels * layout.table_size, layout.features, generator=g, dtype=torch.float64)
    x = (torch.rand(12, 3, generator=g, dtype=torch.float64) * 0.9 + 0.05).requires_grad_()
    tab = table.clone().requires_grad_()
    # the table: the encoding is linear in it, central differences are exact up to rounding
    assert torch.autograd.gradcheck(lambda t: hash_encode(x.detach(), t, layout), (tab,), eps=1e-6, atol=1e-7, fast_mode=True)
    # the position: trilinear inside each cell (these points lie off the cell faces)
    assert torch.autograd.gradcheck(lambda p: hash_encode(p, table, layout), (x,), eps=1e-7, atol=1e-5)
    # with random cotangents, against autograd through the reference
    v = torch.randn(12, layout.out_features, generator=g, dtype=torch.float64)
    gx, gt = torch.autograd.grad((hash_encode(x, tab, layout) * v).sum(), (x, tab))
    rx, rt = torch.autograd.grad((hash_encode_reference(x, tab, layout) * v).sum(), (x, tab))
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gt, rt)
    # the forward-mode Jacobian used for normals
    enc, jac = hash_encode_jacobian(x.detach(), table, layout)
    torch.testing.assert_close(enc, hash_encode_reference(x.detach(), table, layout))
    torch.testing.assert_close(torch.einsum("kpe,pe->pk", jac, v), rx)
    # the float32 table (F = 2: the complex64 pair path), against the float64 results
    enc32, jac32 = hash_encode_jacobian(x.detach().float(), table.float(), layout)
    torch.testing.assert_close(enc32, enc.float(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(jac32, jac.float(), rtol=1e-4, atol=1e-4 * float(max(layout.resolutions)))


def test_field_normal_is_minus_the_density_gradient_direction():
    torch.manual_seed(0)
    cfg = NerfConfig()
    cfg = with_settings(cfg, {"grid.log2_table_size": 12, "grid.finest_resolution": 64})
    f = RadianceField(cfg.grid, cfg.field).double()
    torch.nn.init.normal_(f.encoding.table, std=0.5)
    x = (torch.rand(20, 3, dtype=torch.float64) * 1.6 - 0.8).requires_grad_()
    sigma, _ = f.density(x)
    grad = torch.autograd.grad(sigma.sum(), x)[0]
    s, geo, n = f.density_and_normal(x.detach())
    torch.testing.assert_close(n, -torch.nn.functional.normalize(grad, dim=-1))
    torch.testing.assert_close((s, geo), f.density(x.detach()))
    # float32 (the table's feature pairs as complex64), more points than one block
    x32 = torch.rand(5000, 3) * 1.6 - 0.8
    n32 = f.float().density_and_normal(x32)[2]
    x64 = x32.double().requires_grad_()
    f.double()  # the float32 weights, exactly, for the float64 autograd reference
    ref = -torch.nn.functional.normalize(torch.autograd.grad(f.density(x64)[0].sum(), x64)[0], dim=-1)
    assert ((n32.double() - ref).norm(dim=-1) < 1e-3).float().mean() > 0.999
    s0, g0, n0 = f.density_and_normal(x64[:0].detach())  # no points: empty results of the right shapes
    assert s0.shape == (0,) and g0.shape == (0, cfg.field.geo_features) and n0.shape == (0, 3)


# ---------------------------------------------------------------------------------- rays
def test_pixel_rays_pass_through_the_points_that_project_to_their_pixels():
    g = torch.Generator().manual_seed(2)
    K = intrinsics_from_fov(50, 40, 30)
    K[0, 1] = 0.3  # a little skew, to catch a wrong inverse
    cams = Cameras.look_at(torch.tensor([[3.0, 0.5, 1.0], [-1.0, 2.5, -2.0]]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]), K, 40, 30)
    X = torch.rand(50, 3, generator=g) - 0.5
    uv, z = cams.project(X)
    for i in range(2):
        o, d, zs = pixel_rays(cams, torch.full((50,), i), uv[i])
        t = ((X - o) * d).sum(-1)
        assert torch.allclose(o + t[:, None] * d, X, atol=1e-4)  # X lies on its pixel's ray
        assert torch.allclose(t * zs, z[i], atol=1e-4)  # camera depth from t
    # integer pixel coordinates are pixel centres: (W - 1) / 2 is the principal point's column
    o, d, _ = pixel_rays(cams, torch.tensor([0]), torch.tensor([[K[0, 2].item(), K[1, 2].item()]]))
    assert torch.allclose(d[0], cams.R[0, 2], atol=1e-6)


def test_ray_box_entry_and_exit():
    o = torch.tensor([[-3.0, 0.0, 0.0], [-3.0, 5.0, 0.0], [0.0, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t0, t1 = ray_box(o, d, torch.tensor([-1.0] * 3), torch.tensor([1.0] * 3))
    assert t0.tolist()[0] == pytest.approx(2.0) and t1.tolist()[0] == pytest.approx(4.0)
    assert t1[1] <= t0[1]  # a miss
    assert t0[2].item() == 0 and t1[2].item() == pytest.approx(1.0)  # starts inside


# ---------------------------------------------------------------------------------- a tiny fit
def _tiny_config() -> NerfConfig:
    cfg = NerfConfig(preset="test")
    cfg = with_settings(cfg, {"optim.iterations": 160})
    cfg = with_settings(cfg, {"optim.rays": 512})
    cfg = with_settings(cfg, {"optim.lr_warmup": 20})
    cfg = with_settings(cfg, {"grid.levels": 8, "grid.log2_table_size": 13, "grid.finest_resolution": 96,
                              "field.density_hidden": 32, "field.color_hidden": 32,
                              "occupancy.resolution": 48, "occupancy.warmup": 40, "occupancy.update_every": 8})
    cfg = with_settings(cfg, {"mesh.voxel_pixels": 1.0})
    return cfg


@pytest.fixture(scope="module")
def tiny():
    """A 24 px dented sphere seen from 12 cameras, fitted for 160 iterations (a few seconds)."""
    torch.manual_seed(0)
    cams = ring_cameras(12, 24)
    img, mask = render_truth(dented_sphere(3), cams)
    from studio.nerf.session import NerfSession

    bbox = torch.tensor([[-0.85] * 3, [0.85] * 3])
    s = NerfSession(img, mask, cams, bbox, _tiny_config())
    before = s.snapshot().render(cams[0])
    Trainer(s).run()
    return s, cams, img, mask, before


def test_a_photo_background_outside_the_masks_is_taken_as_black(tiny):
    from studio.nerf.session import NerfSession

    s, cams, img, mask, _ = tiny
    grey = torch.where(mask[..., None] > 0, img, 0.6)  # a photo's table and walls around the object
    t = NerfSession(grey, mask, cams, torch.tensor([[-0.85] * 3, [0.85] * 3]), _tiny_config())
    outside = mask == 0
    assert bool(outside.any()) and float(t.images[outside].abs().max()) == 0.0
    torch.testing.assert_close(t.images[~outside], img[~outside])  # inside (edges included) as given


def test_the_density_normal_is_a_colour_input_exactly_when_the_sun_is(tiny):
    from studio.nerf.session import NerfSession

    _, cams, img, mask, _ = tiny
    bbox = torch.tensor([[-0.85] * 3, [0.85] * 3])
    suns = torch.nn.functional.normalize(torch.randn(len(cams), 3, generator=torch.Generator().manual_seed(1)), dim=-1)

    def field_inputs(lights, lighting="auto", normal_input=None):
        cfg = _tiny_config()
        cfg = with_settings(cfg, {"lighting": lighting, "field.normal_input": normal_input})
        f = NerfSession(img, mask, cams, bbox, cfg, light_dirs=lights).field.config
        return f.light_input, f.normal_input

    assert field_inputs(suns) == (True, True)
    assert field_inputs(None) == (False, False)
    assert field_inputs(suns, lighting="object") == (False, False)
    assert field_inputs(suns, normal_input=False) == (True, False)  # a choice of the user's stays
    assert field_inputs(None, normal_input=True) == (False, True)


def test_a_few_hundred_iterations_fit_a_tiny_scene(tiny):
    from studio.metrics import mask_iou, psnr

    s, cams, img, mask, before = tiny
    after = s.snapshot().render(cams[0])
    m = mask[0].numpy() > 0.5
    p0 = psnr(before["image"], img[0].numpy(), np.ones_like(m))
    p1 = psnr(after["image"], img[0].numpy(), np.ones_like(m))
    assert p1 > p0 + 6, (p0, p1)
    assert mask_iou(after["mask"], m) > 0.9
    h = s.history
    assert len(h["iteration"]) == 160 and np.mean(h["total"][-20:]) < 0.2 * np.mean(h["total"][:20])
    assert np.mean(h["samples"][-20:]) < np.mean(h["samples"][:20])  # the occupancy grid shrank


def test_front_to_back_marching_keeps_what_evaluating_every_sample_keeps(tiny):
    from studio.nerf.render import march, march_terminate, terminate_reference

    s, cams, *_ = tiny
    v, u = torch.meshgrid(torch.arange(24), torch.arange(24), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).float()
    o, d, _ = pixel_rays(s.cameras, torch.full((len(uv),), 2), uv)
    jitter = torch.rand(len(uv), generator=torch.Generator().manual_seed(5))
    from studio.nerf.occupancy import OccupancyGrid

    state = s.grid.state_dict()
    state["coarse_factor"] = 2  # short intervals: the opaque sphere stops rays after a few
    grid = OccupancyGrid.from_state_dict(state)
    stop = 0.05  # the tiny fit's sphere is not opaque enough for rays to reach 1e-4
    fast = march_terminate(s.field, grid, o, d, s.step_size, jitter, early_stop=stop)
    every = march(o, d, grid, s.step_size, jitter)
    keep = terminate_reference(s.field, every, len(uv), s.step_size, early_stop=stop)
    assert fast.evaluated <= fast.candidates < len(every.t)
    assert len(fast.t) == int(keep.sum()) > 100
    assert torch.equal(fast.ray, every.ray[keep])
    torch.testing.assert_close(fast.t, every.t[keep])
    torch.testing.assert_close(fast.sigma, s.field.density(every.x[keep])[0].detach())


def test_the_training_pass_gradients_equal_one_autograd_graph(tiny):
    """render_rays with a loss: the no-grad marching (its kept samples' encodings reused), the
    loss differentiated through the compositing only, then the field again in blocks, against
    one plain autograd graph over the same kept samples."""
    from studio.nerf.render import FIELD_CHUNK, composite, march_terminate, render_rays

    s, cams, img, *_ = tiny
    f = s.field
    v, u = torch.meshgrid(torch.arange(24), torch.arange(24), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).float()
    o, d, _ = pixel_rays(s.cameras, torch.full((len(uv),), 4), uv)
    target = img[4].reshape(-1, 3)
    jitter = torch.rand(len(uv), generator=torch.Generator().manual_seed(7))

    def loss_fn(out):
        return {"total": ((out["color"] - target) ** 2).mean() + out["opacity"].mean()}

    params = [f.encoding.table, *f.mlp_parameters()]
    for p in params:
        p.grad = None
    out = render_rays(f, s.grid, o, d, s.step_size, jitter=jitter, early_stop=0.05, loss_fn=loss_fn)
    fast = [p.grad.clone() for p in params]
    k = march_terminate(f, s.grid, o, d, s.step_size, jitter, early_stop=0.05)
    assert int(out["samples"]) == len(k.t) > FIELD_CHUNK // 8
    for p in params:
        p.grad = None
    sigma, geo = f.density(k.x)
    rgb = f.color(geo, d[k.ray])
    loss_fn(composite(sigma, rgb, k.t, s.step_size, k.ray, len(uv)))["total"].backward()
    for a, b in zip(fast, (p.grad for p in params)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    assert float(fast[0].abs().sum()) > 0  # the table's gradient reached it


def test_density_normals_skip_only_the_samples_under_the_weight_floor(tiny):
    from studio.nerf.render import density_normals, march_terminate

    s, *_ = tiny
    v, u = torch.meshgrid(torch.arange(24), torch.arange(24), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).float()
    o, d, _ = pixel_rays(s.cameras, torch.full((len(uv),), 3), uv)
    k = march_terminate(s.field, s.grid, o, d, s.step_size, None, early_stop=0.05)
    full = density_normals(s.field, k.x, k.sigma, k.t, s.step_size, k.ray, len(uv))
    torch.testing.assert_close(full, s.field.density_and_normal(k.x)[2])
    # the weights by hand: alpha_i * prod_{j<i} (1 - alpha_j) along each ray
    alpha = 1 - torch.exp(-k.sigma * s.step_size)
    w = torch.empty_like(alpha)
    for r in k.ray.unique():
        i = (k.ray == r).nonzero()[:, 0]
        w[i] = alpha[i] * torch.cumprod(torch.cat([alpha.new_ones(1), 1 - alpha[i][:-1]]), 0)
    floor = float(w.median())
    some = density_normals(s.field, k.x, k.sigma, k.t, s.step_size, k.ray, len(uv), min_weight=floor)
    kept, dropped = w >= 1.01 * floor, w < 0.99 * floor  # clear of rounding at the floor
    assert int(kept.sum()) > 10 and int(dropped.sum()) > 10
    torch.testing.assert_close(some[kept], full[kept])
    assert float(some[dropped].abs().max()) == 0.0


def test_field_snapshot_renders_the_render_snapshot_contract(tiny):
    s, cams, *_ = tiny
    snap = s.snapshot()
    cam = cams[3]
    for mode in ("shaded", "mask", "depth", "normals"):
        r = snap.render(cam, mode)
        assert set(r) == {"image", "mask", "depth"}
        assert r["image"].shape == (24, 24, 3) and r["image"].dtype == np.float32
        assert r["mask"].shape == (24, 24) and r["mask"].dtype == np.bool_
        assert r["depth"].shape == (24, 24) and r["depth"].dtype == np.float32
        assert 0 <= r["image"].min() and r["image"].max() <= 1
        assert (r["depth"][~r["mask"]] == 0).all() and r["mask"].any()
    d = r["depth"][r["mask"]]  # camera depth of a sphere of radius 0.6 seen from 2.6
    assert 1.8 < d.min() and d.max() < 2.6
    with pytest.raises(ValueError, match="mode"):
        snap.render(cam, "bogus")


def test_marching_cubes_mesh_matches_the_masks(tiny):
    from studio.nds.snapshot import RenderSnapshot
    from studio.metrics import mask_iou

    s, cams, _, mask, _ = tiny
    V, F = s.mesh_world()
    assert V.dtype == np.float32 and F.dtype == np.int32 and len(F) > 100
    assert s.faces.shape == (len(F), 3)
    r = np.linalg.norm(V, axis=1)  # the sphere's radius is 0.6 (its dent and bump: 0.45..0.69)
    assert 0.55 < np.median(r) < 0.65 and (r > 0.8).sum() == 0
    snap = RenderSnapshot(s.norm.to_norm(torch.tensor(V)), torch.tensor(F, dtype=torch.int64), None, s.norm)
    ious = [mask_iou(snap.render(cams[i], "mask")["mask"], mask[i].numpy() > 0.5) for i in range(0, 12, 3)]
    assert min(ious) > 0.9, ious
    assert s.mesh_info["train_iou"] > 0.9 and s.mesh_info["faces_marching_cubes"] == len(F)
    # With a face budget the mesh is decimated and still matches the masks.
    budget, kept = len(F) // 3, s.config.mesh.max_faces
    s.config, s._mesh = with_settings(s.config, {"mesh.max_faces": budget}), None
    try:
        V2, F2 = s.mesh_world()
    finally:
        s.config, s._mesh = with_settings(s.config, {"mesh.max_faces": kept}), None
    assert 0.8 * budget <= len(F2) <= budget and s.mesh_info["faces_marching_cubes"] == len(F)
    snap = RenderSnapshot(s.norm.to_norm(torch.tensor(V2)), torch.tensor(F2, dtype=torch.int64), None, s.norm)
    ious2 = [mask_iou(snap.render(cams[i], "mask")["mask"], mask[i].numpy() > 0.5) for i in range(0, 12, 3)]
    assert min(ious2) > min(ious) - 0.02, (ious, ious2)


def test_ray_maxima_match_dense_trilinear_sampling_along_each_ray():
    from scipy.ndimage import map_coordinates

    from studio.nerf.mesh import ray_maxima
    from studio.nerf.occupancy import OccupancyGrid

    voxel, n = 0.05, 41  # lattice points lo + voxel * i over [-1, 1]^3
    lo = torch.full((3,), -1.0)
    x = lo[0] + voxel * torch.arange(n)
    X, Y, Z = torch.meshgrid(x, x, x, indexing="ij")
    vol = 100 * torch.exp(-((X - 0.1) ** 2 + (Y + 0.2) ** 2 + (Z - 0.05) ** 2) / (2 * 0.25**2))
    grid = OccupancyGrid.over_box(torch.tensor([[-1.0] * 3, [1.0] * 3]), 16)
    cams = ring_cameras(2, 12, distance=3.0)
    got = ray_maxima(vol, lo, voxel, grid, cams, [0, 1])
    v, u = torch.meshgrid(torch.arange(12), torch.arange(12), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2).float()
    for a in range(2):  # the reference: scipy's trilinear interpolation every voxel / 20 along the ray
        o, d, _ = pixel_rays(cams, torch.full((len(uv),), a), uv)
        t0, t1 = ray_box(o, d, grid.lo, grid.hi)
        t = t0[:, None] + (t1 - t0).clamp(min=0)[:, None] * torch.linspace(0, 1, 1000)[None]
        p = (o[:, None] + d[:, None] * t[..., None] - lo) / voxel
        ref = map_coordinates(vol.double().numpy(), p.reshape(-1, 3).T.double().numpy(), order=1, mode="constant")
        ref = torch.as_tensor(ref).reshape(len(uv), -1).max(1).values.float()
        ref[t1 <= t0] = 0
        assert float(ref.max()) > 80 and bool((ref < 1).any())  # the blob's centre and rays past it
        torch.testing.assert_close(got[a], ref, rtol=0.01, atol=0.05)


def test_a_grid_copied_from_its_state_does_not_change_when_the_grid_updates(tiny):
    from studio.nerf.occupancy import OccupancyGrid

    s, *_ = tiny
    live = OccupancyGrid.from_state_dict(s.grid.state_dict())  # a grid of its own, as the session's
    copy = OccupancyGrid.from_state_dict(live.state_dict())  # what NerfSession.snapshot() does
    before = copy.density.clone()
    with torch.no_grad():
        live.update(lambda x: s.field.density(x)[0], 1.0, 0.5, 0, torch.Generator().manual_seed(3))
    assert not torch.equal(live.density, before)  # the live grid moved (decay 0.5, in place)
    assert torch.equal(copy.density, before)  # the copy did not


def _per_cell_grid(density: Callable[[int], torch.Tensor], hull: torch.Tensor):
    """A 24^3 grid with the given hull [24^3] and a density function that is constant inside
    each cell, ``density(update)`` [24^3] giving each cell's value at that update."""
    from studio.nerf.occupancy import OccupancyGrid

    g = OccupancyGrid.over_box(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]), 24, coarse_factor=4)
    g.hull = hull.reshape(g.shape).clone()
    g.occupied = g.hull.clone()
    return g, lambda k: (lambda x: density(k).index_select(0, g._cell_index(x)))


def _run_updates(g, fn, updates: int, horizon: int, fraction: float = 1.0) -> tuple[list[torch.Tensor], int]:
    occupied, evaluated = [], 0
    gen = torch.Generator().manual_seed(0)
    for k in range(updates):
        evaluated += g.update(fn(k), 1.0, 0.95, 0, gen, fraction, horizon=horizon)
        occupied.append(g.occupied.clone())
    return occupied, evaluated


def test_the_occupancy_horizon_skips_dense_cells_and_keeps_every_decision():
    """Cells far above the threshold are not sampled; for a field constant inside each cell the
    occupied sets equal Instant-NGP's rule (every cell sampled) at every update, and when part of
    the field empties or fills, the horizon's grid drops and adds those cells no later. (The
    dense core is most of the hull, so that the hull's mean density, the young field's
    threshold, stays above the threshold under both rules.)"""
    torch.manual_seed(0)
    c = torch.arange(24**3)
    i, j, k = c // 576, (c // 24) % 24, c % 24
    r = ((torch.stack([i, j, k], -1).float() - 11.5) / 12).norm(dim=-1)
    hull = r < 1.0
    static = torch.where(r < 0.85, 1e4, torch.where(r < 0.92, torch.rand(24**3) * 2, 0.0)) * hull  # core, a band near 1
    (ref, n_ref), (hor, n_hor) = (_run_updates(*_per_cell_grid(lambda u: static, hull), 60, h) for h in (0, 16))
    assert all(torch.equal(a, b) for a, b in zip(ref, hor))
    dense = int((static > 1.0 / 0.95**16).sum())  # above the band from the first update on
    assert 0 < int(ref[-1].sum()) < int(hull.sum()) and n_hor < n_ref - 0.9 * dense * 59, (n_hor, n_ref, dense)

    # half the candidates drawn per update: a dense cell sinks through the band unsampled only
    # with chance 0.5^32 (the core crosses it once, after ~147 updates of decay from 1e4); the
    # first 40 updates sample every cell at least once (but with chance 0.5^40)
    core = (r < 0.85).reshape(24, 24, 24)
    hor, _ = _run_updates(*_per_cell_grid(lambda u: static, hull), 200, 32, fraction=0.5)
    assert all(bool(b[core].all()) for b in hor[40:])

    slab, shell = (i < 4) & hull, (j > 18) & (r >= 0.92) & hull & (i >= 4)
    moving = lambda u: torch.where(slab & (u >= 10), 0.0, static) + torch.where(shell & (u >= 30), 50.0, 0.0)  # noqa: E731
    (ref, _), (hor, _) = (_run_updates(*_per_cell_grid(moving, hull), 200, h) for h in (0, 16))
    slab, shell = slab.reshape(24, 24, 24), shell.reshape(24, 24, 24)
    assert all(bool((b & ~a & slab).sum() == 0) for a, b in zip(ref, hor))  # dropped no later
    assert all(bool(a[shell].all() and b[shell].all()) for a, b in zip(ref[30:], hor[30:]))  # filled at once
    gone = next(u for u, a in enumerate(ref) if not a[slab].any())  # the reference forgets by the decay alone
    assert gone == 10 + math.ceil(math.log(1.0 / 1e4) / math.log(0.95)) - 1, gone
    assert not hor[gone][slab].any() and bool(ref[gone - 1][slab].any())


def test_session_state_round_trip_is_exact(tiny):
    from studio.nerf.session import NerfSession

    s, cams, img, mask, _ = tiny
    state = s.state_dict()
    a = [s.step().losses["total"] for _ in range(3)]
    s2 = NerfSession(img, mask, cams, torch.tensor([[-0.85] * 3, [0.85] * 3]), _tiny_config())
    s2.load_state_dict(state)
    b = [s2.step().losses["total"] for _ in range(3)]
    assert a == b
    s.load_state_dict(state)  # leave the fixture as it was


def test_run_folder_and_checkpoint_round_trip_in_a_fresh_process(tiny, tmp_path):
    from studio.nerf.run import is_nerf_run, load_nerf_run, save_nerf_run
    from studio.runfolder import RunError, RunInfo

    s, cams, *_ = tiny
    # a checkpoint during training skips the marching cubes: no mesh.ply, and the record says so
    early = save_nerf_run(s, tmp_path / "early", RunInfo(data=None, holdout=6), mesh=False)
    assert not (early / "mesh.ply").exists() and json.loads((early / "config.json").read_text())["mesh"] is None
    assert (early / "field.pt").is_file() and (early / "session.pt").is_file()
    out = save_nerf_run(s, tmp_path / "run", RunInfo(data=None, holdout=6))
    assert {p.name for p in out.iterdir()} >= {"field.pt", "mesh.ply", "config.json", "losses.csv", "session.pt"}
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["mesh"]["iteration"] == s.iteration and cfg["mesh"]["threshold"] > 0
    save_nerf_run(s, out, RunInfo(data=None, holdout=6), mesh=False)  # a later checkpoint keeps the mesh and its record
    assert (out / "mesh.ply").is_file() and json.loads((out / "config.json").read_text())["mesh"] == cfg["mesh"]
    assert cfg["method"] == "nerf" and cfg["iteration"] == s.iteration and cfg["run"]["holdout"] == 6
    assert nerf_config_from_dict(cfg["recon"]) == s.config and set(cfg) >= {"normalization", "precision"}
    header = (out / "losses.csv").read_text().splitlines()[0].split(",")
    assert header == ["iteration", "total", "color", "opacity", "psnr", "samples", "evaluated"]
    assert is_nerf_run(out)
    snap, _ = load_nerf_run(out)
    a, b = snap.render(cams[1]), s.snapshot().render(cams[1])
    assert np.abs(a["image"] - b["image"]).max() < 1e-6 and (a["mask"] == b["mask"]).all()

    # a process that loads the checkpoint without the training code renders the same densities
    x = torch.rand(64, 3) * 1.2 - 0.6
    want = s.field.density(x)[0].detach()
    torch.save(x, tmp_path / "x.pt")
    code = (
        "import sys, torch; from studio.nerf.field import load_field, read_field_checkpoint; "
        f"f = load_field({str(out / 'field.pt')!r}); x = torch.load({str(tmp_path / 'x.pt')!r}); "
        f"torch.save(f.density(x)[0].detach(), {str(tmp_path / 'y.pt')!r}); "
        "n = read_field_checkpoint(" + repr(str(out / "field.pt")) + ")['normalization']; "
        "print('studio.nerf.session' in sys.modules, 'studio.nds.session' in sys.modules, n['scale'])"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert res.returncode == 0, res.stderr
    loaded_session, loaded_recon, scale = res.stdout.split()
    assert (loaded_session, loaded_recon) == ("False", "False") and float(scale) == pytest.approx(s.norm.scale)
    torch.testing.assert_close(torch.load(tmp_path / "y.pt"), want)

    # broken folders: one line naming the file
    (out / "field.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RunError, match="field.pt") as e:
        load_nerf_run(out)
    assert "\n" not in str(e.value)
    (out / "field.pt").unlink()
    with pytest.raises(RunError, match="field.pt: missing"):
        load_nerf_run(out)
    (out / "config.json").write_text("{")
    with pytest.raises(RunError, match="config.json"):
        load_nerf_run(out)


def test_field_checkpoint_is_self_describing(tmp_path):
    cfg = NerfConfig()
    cfg = with_settings(cfg, {"grid.log2_table_size": 10, "field.light_input": True})
    f = RadianceField(cfg.grid, cfg.field)
    p = save_field(f, tmp_path / "field.pt", {"center": [0.0, 0.0, 0.0], "scale": 2.0}, {"note": "x"})
    data = read_field_checkpoint(p)
    assert data["format"] == "studio-nerf-field" and data["config"]["field"]["light_input"] is True
    g = load_field(p)
    x, v = torch.rand(5, 3), torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    torch.testing.assert_close(g(x, v, v)[1], f(x, v, v)[1])
    with pytest.raises(ValueError, match="light_dir"):
        g(x, v)
    with pytest.raises(TypeError, match="extra"):
        save_field(f, tmp_path / "bad.pt", None, {"a": np.zeros(3)})
    # the first field.pt files stored the hash table feature-major, [F, L*T]: they still load
    data["state_dict"]["encoding.table"] = data["state_dict"]["encoding.table"].t().contiguous()
    torch.save(data, tmp_path / "old.pt")
    torch.testing.assert_close(load_field(tmp_path / "old.pt")(x, v, v)[1], f(x, v, v)[1])


def test_config_round_trip_and_the_package_stays_apart_from_the_cli_and_ui():
    from import_graph import import_graph

    cfg = NerfConfig()
    cfg = with_settings(cfg, {"optim.iterations": 7, "field.normal_input": True})
    assert nerf_config_from_dict(json.loads(json.dumps(nerf_config_to_dict(cfg)))) == cfg
    graph = import_graph(ROOT)
    for mod, deps in graph.items():
        if mod.startswith("studio.nerf"):
            assert not {d for d in deps if d == "studio.cli" or d.startswith("studio.ui")}, (mod, deps)


def test_hash_grid_module_accumulates_the_table_gradient_in_place():
    from studio.nerf.hashgrid import HashGrid

    layout = LAYOUTS[1]
    m = HashGrid(layout, torch.Generator().manual_seed(3))
    x = torch.rand(50, 3)
    v = torch.randn(50, layout.out_features)
    (m(x) * v).sum().backward()
    (m(x) * v).sum().backward()  # accumulates, as autograd does
    want = torch.autograd.grad((hash_encode(x, m.table, layout) * v).sum(), m.table)[0]
    torch.testing.assert_close(m.table.grad, 2 * want)
    with torch.no_grad():
        torch.testing.assert_close(m(x), hash_encode(x, m.table, layout))
