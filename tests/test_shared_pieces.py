"""Pieces that used to exist twice (issue 35), now one implementation each: the camera ray
generator (``Cameras.rays``; ``Cameras.pixel_rays`` and ``studio.nerf.render.pixel_rays`` call
it) against an independent numpy reference and the rasterizer's pixel centres, and the error
map (``studio.metrics.error_map``, shown by ``evaluate``'s ``heldout.png`` and the studio's
photo / rendering / error view) against hand-computed colours."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from studio.cameras import Cameras, intrinsics_from_fov
from studio.metrics import ERROR_GAIN, error_map

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _cameras(n: int, W: int, H: int, dtype: torch.dtype, device: str, seed: int = 0) -> Cameras:
    """``n`` cameras looking at the origin, with skew, unequal focal lengths and an off-centre
    principal point (so that a transposed or wrong inverse of K shows)."""
    g = torch.Generator().manual_seed(seed)
    eye = torch.randn(n, 3, generator=g, dtype=torch.float64) * 3 + torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    K = intrinsics_from_fov(50.0, W, H).double()[None].repeat(n, 1, 1)
    K[:, 0, 0] *= 1 + 0.2 * torch.rand(n, generator=g, dtype=torch.float64)
    K[:, 0, 1] = 0.5 * torch.randn(n, generator=g, dtype=torch.float64)
    K[:, :2, 2] += 2 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    return Cameras.look_at(eye, torch.zeros(3, dtype=torch.float64), up, K, W, H).to(device, dtype)


def _reference_rays(cams: Cameras, view: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres and unit directions ``R^T K^-1 [u, v, 1]``, in float64 numpy."""
    K, R, t = (x.detach().cpu().double().numpy() for x in (cams.K, cams.R, cams.t))
    pix = np.concatenate([uv, np.ones_like(uv[:, :1])], 1)
    d = np.stack([R[i].T @ np.linalg.solve(K[i], p) for i, p in zip(view, pix)])
    return np.stack([-R[i].T @ t[i] for i in view]), d / np.linalg.norm(d, axis=1, keepdims=True)


def _project(cams: Cameras, view: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and camera depths of world points ``X`` [R, 3] through ``K [R | t]`` (numpy)."""
    K, R, t = (x.detach().cpu().double().numpy() for x in (cams.K, cams.R, cams.t))
    xc = np.einsum("rij,rj->ri", R[view], X) + t[view]
    p = np.einsum("rij,rj->ri", K[view], xc)
    return p[:, :2] / p[:, 2:], xc[:, 2]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rays_match_the_numpy_reference_and_project_back_to_their_pixels(dtype, device):
    W, H, n = 23, 17, 4
    cams = _cameras(n, W, H, dtype, device)
    g = torch.Generator().manual_seed(1)
    view = torch.randint(0, n, (200,), generator=g)
    uv = torch.rand(200, 2, generator=g, dtype=torch.float64) * torch.tensor([W, H]) - 0.5
    o, d, zscale = cams.rays(view.to(device), uv.to(device, dtype))
    assert o.shape == d.shape == (200, 3) and zscale.shape == (200,)
    assert o.dtype == d.dtype == zscale.dtype == dtype and o.device.type == device
    o, d, zscale = (x.cpu().double().numpy() for x in (o, d, zscale))
    v = view.numpy()
    o_ref, d_ref = _reference_rays(cams, v, uv.numpy())
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(o, o_ref, atol=10 * tol)
    np.testing.assert_allclose(d, d_ref, atol=tol)
    # a point at camera depth z on the ray (t = z / zscale) projects back to its pixel at depth z
    z = 1.0 + 4.0 * np.random.default_rng(2).random(200)
    uv_back, z_back = _project(cams, v, o + (z / zscale)[:, None] * d)
    np.testing.assert_allclose(uv_back, uv.numpy(), atol=1e3 * tol)
    np.testing.assert_allclose(z_back, z, atol=1e2 * tol)


def test_integer_pixel_coordinates_are_the_rasterizers_pixel_centres():
    # The rays' convention (no +0.5: integers are pixel centres; a dataset's pixel_offset is
    # folded into K at load time) is the rasterizer's: u = (x_ndc + 1) W / 2 - 0.5.
    W, H = 16, 12
    cams = _cameras(2, W, H, torch.float64, "cpu")
    d = cams.pixel_rays()  # [N, H, W, 3]
    X = cams.centers[:, None, None] + 3.0 * d
    clip = torch.stack([cams[i].project_clip(X[i].reshape(-1, 3), 0.1, 100.0)[0] for i in range(2)])
    ndc = clip[..., :2] / clip[..., 3:]
    u = (ndc[..., 0] + 1) * W / 2 - 0.5
    v = (ndc[..., 1] + 1) * H / 2 - 0.5
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(u, uu.reshape(1, -1).expand(2, -1), atol=1e-9, rtol=0)
    torch.testing.assert_close(v, vv.reshape(1, -1).expand(2, -1), atol=1e-9, rtol=0)
    # the principal point's ray is the optical axis
    c = cams.K[:, :2, 2][:, None]
    torch.testing.assert_close(cams.pixel_rays(c)[:, 0], cams.R[:, 2], atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_camera_and_nerf_ray_entry_points_are_one_generator(dtype):
    # Cameras.pixel_rays (dense or at given pixels) and the NeRF's pixel_rays give the same
    # bits as Cameras.rays for the same pixel: a NeRF render and a mesh ray cast of one camera
    # use the very same rays.
    from studio.nerf.render import pixel_rays

    W, H, n = 9, 7, 3
    cams = _cameras(n, W, H, dtype, "cpu", seed=3)
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    grid = torch.stack([uu, vv], -1).reshape(-1, 2).to(dtype)
    dense = cams.pixel_rays()
    assert dense.shape == (n, H, W, 3) and dense.dtype == dtype
    for i in range(n):
        view = torch.full((H * W,), i)
        o, d, z = cams.rays(view, grid)
        o2, d2, z2 = pixel_rays(cams, view, grid)
        assert torch.equal(o, o2) and torch.equal(d, d2) and torch.equal(z, z2)
        assert torch.equal(dense[i].reshape(-1, 3), d)
    uv = torch.rand(n, 11, 2, dtype=dtype) * torch.tensor([W, H], dtype=dtype)
    at = cams.pixel_rays(uv)
    assert at.shape == (n, 11, 3)
    for i in range(n):
        assert torch.equal(at[i], cams.rays(torch.full((11,), i), uv[i])[1])


# ------------------------------------------------------------------------------- error map
def test_error_map_colours_a_hand_made_example():
    # One row of pixels whose mean absolute error over channels is 0, 1/12, 1/6, 1/4, 1/3 and 1:
    # with the gain 3, ramp positions e = 0, 1/4, 1/2, 3/4, 1, 1 (clipped).
    assert ERROR_GAIN == 3.0
    gt = np.zeros((1, 6, 3), np.float32)
    pred = gt.copy()
    pred[0, 1] = [0.25, 0.0, 0.0]  # mean 1/12
    pred[0, 2] = [0.0, 0.5, 0.0]  # mean 1/6
    pred[0, 3] = [0.25, 0.25, 0.25]  # mean 1/4
    pred[0, 4] = [1.0, 0.0, 0.0]  # mean 1/3
    pred[0, 5] = [1.0, 1.0, 1.0]  # mean 1
    want = np.array([[0, 0, 0], [0.5, 0, 0], [1, 0.5, 0], [1, 1, 0.15], [1, 1, 0.3], [1, 1, 0.3]])
    out = error_map(pred, gt)
    assert out.shape == (1, 6, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, want[None], atol=1e-6)
    np.testing.assert_array_equal(error_map(gt, pred), out)  # |pred - gt|: symmetric
    # a mask blacks out its pixels; torch inputs give the same map
    mask = np.array([[1, 1, 0, 1, 0, 1]], np.float32)
    np.testing.assert_allclose(error_map(pred, gt, mask), want[None] * mask[..., None], atol=1e-6)
    np.testing.assert_array_equal(error_map(torch.from_numpy(pred), torch.from_numpy(gt)), out)
    # the gain sets the error shown as full colour (1 / gain)
    np.testing.assert_allclose(error_map(pred, gt, gain=6.0)[0, 1], [1, 0.5, 0], atol=1e-6)
    np.testing.assert_allclose(error_map(pred, gt, gain=12.0)[0, 1], [1, 1, 0.3], atol=1e-6)


def test_error_map_brightness_grows_with_the_error_from_black():
    e = np.linspace(0, 1, 101, dtype=np.float32)
    pred = np.repeat(e[None, :, None], 3, -1)
    out = error_map(pred, np.zeros_like(pred))[0]
    brightness = out.sum(-1)
    assert brightness[0] == 0 and np.all(np.diff(brightness) >= 0) and brightness[-1] > brightness[20]


def test_heldout_png_and_the_studio_colour_errors_alike():
    # evaluate's panel: true | rendered | error_map inside the true mask, as uint8 (rounded);
    # the studio's view calls error_map itself (on the whole image).
    from studio import evaluation, metrics
    from studio.ui import server

    assert evaluation.error_map is metrics.error_map and server.error_map is metrics.error_map
    assert not hasattr(server, "error_image")
    rng = np.random.default_rng(0)
    true, pred = rng.random((2, 8, 10, 3)).astype(np.float32)
    mask = (rng.random((8, 10)) > 0.4).astype(np.float32)
    panel = evaluation.error_panel(true, pred, mask)
    assert panel.shape == (8, 30, 3) and panel.dtype == np.uint8

    def to_u8(x):
        return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)

    np.testing.assert_array_equal(panel[:, :10], to_u8(true))
    np.testing.assert_array_equal(panel[:, 10:20], to_u8(pred))
    np.testing.assert_array_equal(panel[:, 20:], to_u8(error_map(pred, true, mask)))
    assert panel[:, 20:][mask < 0.5].max() == 0
