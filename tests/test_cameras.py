"""Cameras against hand-built references."""

from __future__ import annotations

import math

import numpy as np
import torch

from studio.cameras import Cameras, decompose_projection, intrinsics_from_fov, rotmat_to_wxyz, wxyz_to_rotmat


def _random_rotation(g: torch.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    return (q * torch.sign(torch.linalg.det(q))).float()


def test_projection_matches_hand_formula_and_clip_space():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[100.0, 0.5, 31.0], [0, 90.0, 22.0], [0, 0, 1]])
    R = _random_rotation(g)
    t = torch.tensor([0.1, -0.2, 4.0])
    cams = Cameras(K, R, t, 64, 48)
    X = torch.randn(10, 3, generator=g) * 0.5
    uv, z = cams.project(X)
    Xc = X @ R.T + t
    ref = (Xc @ K.T)[:, :2] / Xc[:, 2:]
    assert torch.allclose(uv[0], ref, atol=1e-4) and torch.allclose(z[0], Xc[:, 2])
    near, far = 1.0, 10.0
    clip = cams.project_clip(X, near, far)[0]
    ndc = clip[:, :3] / clip[:, 3:]
    # NDC -> pixels: u = (x + 1) W / 2 - 0.5 (pixel centres at integers, OpenCV)
    assert torch.allclose((ndc[:, 0] + 1) * 32 - 0.5, ref[:, 0], atol=1e-3)
    assert torch.allclose((ndc[:, 1] + 1) * 24 - 0.5, ref[:, 1], atol=1e-3)
    zn = (far + near) / (far - near) - 2 * far * near / ((far - near) * Xc[:, 2])
    assert torch.allclose(ndc[:, 2], zn, atol=1e-5)
    assert torch.allclose(cams.centers[0], -R.T @ t, atol=1e-5)


def test_look_at_puts_world_up_at_the_top_of_the_image():
    K = intrinsics_from_fov(40, 64, 64)
    cams = Cameras.look_at(torch.tensor([[0.0, -3.0, 0.0]]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]), K, 64, 64)
    uv, z = cams.project(torch.tensor([[0.0, 0.0, 0.5], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    assert uv[0, 0, 1] < uv[0, 2, 1]  # +z (up) is above the centre: smaller row
    assert uv[0, 1, 0] > uv[0, 2, 0]  # +x is to the right when looking along +y
    assert torch.allclose(uv[0, 2], torch.tensor([31.5, 31.5]), atol=1e-4) and z[0, 2] > 0
    assert torch.allclose(torch.linalg.det(cams.R), torch.ones(1), atol=1e-5)


def test_decompose_projection_recovers_k_r_t_up_to_scale():
    g = torch.Generator().manual_seed(1)
    K = np.array([[300.0, 1.0, 200.0], [0, 310.0, 150.0], [0, 0, 1]])
    q, _ = np.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64).numpy())
    R = q * np.sign(np.linalg.det(q))  # exactly orthonormal in float64
    t = np.array([0.3, -0.1, 5.0])
    for scale in (2.5, -0.7):
        P = scale * K @ np.concatenate([R, t[:, None]], 1)
        K2, R2, t2 = decompose_projection(P)
        np.testing.assert_allclose(K2, K, atol=1e-6)
        np.testing.assert_allclose(R2, R, atol=1e-8)
        np.testing.assert_allclose(t2, t, atol=1e-8)


def test_opengl_round_trip_and_rescaling():
    g = torch.Generator().manual_seed(2)
    R = torch.stack([_random_rotation(g) for _ in range(3)])
    t = torch.randn(3, 3, generator=g)
    K = intrinsics_from_fov(50, 80, 60)
    cams = Cameras(K.expand(3, 3, 3), R, t, 80, 60)
    back = Cameras.from_opengl_c2w(cams.to_opengl_c2w(), K, 80, 60)
    assert torch.allclose(back.R, cams.R, atol=1e-5) and torch.allclose(back.t, cams.t, atol=1e-5)
    # an OpenGL camera looks down its -z: a point on that axis projects to the principal point
    c2w = cams.to_opengl_c2w()[0]
    X = c2w[:3, 3] - 2.0 * c2w[:3, 2]
    uv, z = cams[0].project(X[None])
    assert torch.allclose(uv[0, 0], K[:2, 2], atol=1e-3) and z[0, 0] > 0
    # resizing: a world point lands on the scaled pixel position (pixel-centre convention)
    small = cams.scaled(40, 30)
    P = torch.randn(5, 3, generator=g) * 0.2 + cams.centers[0] + 3 * cams.R[0, 2]
    uv1, _ = cams[0].project(P)
    uv2, _ = small[0].project(P)
    assert torch.allclose(uv2, (uv1 + 0.5) * 0.5 - 0.5, atol=1e-4)


def test_viser_pose_quaternion_and_fov():
    g = torch.Generator().manual_seed(3)
    R = _random_rotation(g)
    K = intrinsics_from_fov(35, 64, 48)
    cams = Cameras(K, R, torch.tensor([0.0, 0.0, 3.0]), 64, 48)
    p = cams.viser_poses()[0]
    np.testing.assert_allclose(wxyz_to_rotmat(p["wxyz"]), R.T.numpy(), atol=1e-5)
    np.testing.assert_allclose(p["position"], cams.centers[0].numpy(), atol=1e-5)
    assert math.isclose(p["fov"], math.radians(35), rel_tol=1e-5) and p["aspect"] == 64 / 48
    for _ in range(20):
        Q = _random_rotation(g).double().numpy()
        np.testing.assert_allclose(wxyz_to_rotmat(rotmat_to_wxyz(Q)), Q, atol=1e-6)  # Q is float32-orthonormal


def test_pixel_rays_hit_their_pixels():
    cams = Cameras(intrinsics_from_fov(60, 16, 12), torch.eye(3), torch.tensor([0.0, 0.0, 1.0]), 16, 12)
    d = cams.pixel_rays()
    pts = cams.centers[:, None, None] + 2.0 * d
    uv, _ = cams.project(pts.reshape(1, -1, 3))
    v, u = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    assert torch.allclose(uv[0], torch.stack([u, v], -1).reshape(-1, 2), atol=1e-4)
