"""The rasterizer against independent references: trimesh ray casting, gradcheck, finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from studio.cameras import Cameras, intrinsics_from_fov
from studio.render import antialias, face_neighbors, interpolate, interpolate_packed, rasterize

BBOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def _scene() -> trimesh.Trimesh:
    """A sphere partly occluding / occluded by a box: occlusion in every view."""
    sphere = trimesh.creation.icosphere(3, radius=0.6)
    box = trimesh.creation.box((0.5, 0.5, 0.5))
    box.apply_translation([0.3, 0.2, -0.7])
    return trimesh.util.concatenate([sphere, box])


def _cams(H=72, W=96) -> Cameras:
    K = intrinsics_from_fov(45, W, H)
    eyes = torch.tensor([[2.5, 0.3, 0.4], [0.2, -2.4, 1.0], [-1.0, 1.0, -2.0]])
    return Cameras.look_at(eyes, torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]), K, W, H)


def _raycast(mesh: trimesh.Trimesh, cams: Cameras, i: int):
    H, W = cams.height, cams.width
    origins = np.repeat(cams.centers[i].numpy()[None].astype(np.float64), H * W, 0)
    dirs = cams.pixel_rays()[i].reshape(-1, 3).numpy().astype(np.float64)
    tri, ray, loc = mesh.ray.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    hit = np.full(H * W, -1)
    hit[ray] = tri
    depth = np.zeros(H * W)
    depth[ray] = cams.world_to_camera(torch.tensor(loc, dtype=torch.float32))[i, :, 2].numpy()
    return hit, depth


@pytest.mark.parametrize("cull", [False, True])
def test_coverage_depth_and_ids_match_ray_casting(cull):
    mesh = _scene()
    V = torch.tensor(mesh.vertices, dtype=torch.float32)
    F = torch.tensor(mesh.faces)
    cams = _cams()
    near, far = cams.near_far(BBOX)
    frags = rasterize(cams.project_clip(V, near, far), F, (cams.height, cams.width), cull_backfaces=cull)
    for i in range(len(cams)):
        hit, depth = _raycast(mesh, cams, i)
        ours = frags.tri_id[i].reshape(-1).numpy()
        assert ((hit >= 0) == (ours >= 0)).all(), f"view {i}: coverage differs at {((hit >= 0) != (ours >= 0)).sum()} px"
        both = hit >= 0
        same_face = (hit[both] == ours[both]).mean()
        assert same_face > 0.995, same_face  # ties on shared edges may pick the neighbour
        d = frags.depth[i].reshape(-1).detach().numpy()
        np.testing.assert_allclose(d[both], depth[both], atol=1e-4)
    assert frags.mask.any()


def test_batched_equals_single_views():
    mesh = _scene()
    V = torch.tensor(mesh.vertices, dtype=torch.float32)
    F = torch.tensor(mesh.faces)
    cams = _cams()
    near, far = cams.near_far(BBOX)
    batched = rasterize(cams.project_clip(V, near, far), F, (cams.height, cams.width))
    for i in range(len(cams)):
        single = rasterize(cams[i].project_clip(V, near[i], far[i]), F, (cams.height, cams.width))
        assert torch.equal(single.tri_id[0], batched.tri_id[i])


def _one_triangle_view(verts_cam: torch.Tensor, H=32, W=32, near=0.1, far=10.0):
    K = intrinsics_from_fov(60, W, H)
    cams = Cameras(K, torch.eye(3), torch.zeros(3), W, H)
    return cams, cams.project_clip(verts_cam, near, far)


def test_backface_culling_and_winding():
    # Camera at the origin looking along +z; the triangle's right-hand normal points at -z (towards the camera).
    front = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.5, 2.0], [0.5, 0.0, 2.0]])
    n = torch.cross(front[1] - front[0], front[2] - front[0], dim=0)
    assert n[2] < 0
    back = front[[0, 2, 1]]
    F = torch.tensor([[0, 1, 2]])
    for verts, visible_culled in ((front, True), (back, False)):
        _, pos = _one_triangle_view(verts)
        assert rasterize(pos, F, (32, 32)).mask.sum() > 10
        assert (rasterize(pos, F, (32, 32), cull_backfaces=True).mask.sum() > 10) == visible_culled


def test_behind_camera_and_empty_cases():
    F = torch.tensor([[0, 1, 2]])
    behind = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.5, -2.0], [0.5, 0.0, -2.0]])
    _, pos = _one_triangle_view(behind)
    assert not rasterize(pos, F, (32, 32)).mask.any()
    # degenerate triangles: repeated vertex, collinear vertices
    degenerate = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [0.3, 0.1, 2.0], [0.6, 0.2, 2.0]])
    _, pos = _one_triangle_view(degenerate)
    fr = rasterize(pos, torch.tensor([[0, 1, 2], [0, 2, 3]]), (32, 32))
    assert not fr.mask.any()
    # no faces at all, and a triangle that projects outside the image
    assert not rasterize(pos, torch.zeros(0, 3, dtype=torch.long), (8, 8)).mask.any()
    off = torch.tensor([[50.0, 0.0, 2.0], [50.0, 0.5, 2.0], [50.5, 0.0, 2.0]])
    _, pos = _one_triangle_view(off)
    assert not rasterize(pos, F, (32, 32)).mask.any()


def test_triangle_crossing_near_plane_matches_ray_casting():
    # A large floor quad under a camera: part of it is behind the camera and behind the near plane.
    quad = trimesh.Trimesh(
        vertices=[[-3, 0.5, -2.0], [3, 0.5, -2.0], [3, 0.5, 6.0], [-3, 0.5, 6.0]], faces=[[0, 2, 1], [0, 3, 2]]
    )
    H = W = 40
    K = intrinsics_from_fov(70, W, H)
    cams = Cameras(K, torch.eye(3), torch.zeros(3), W, H)
    near, far = 0.2, 20.0
    frags = rasterize(cams.project_clip(torch.tensor(quad.vertices, dtype=torch.float32), near, far), torch.tensor(quad.faces), (H, W))
    hit, depth = _raycast(quad, cams, 0)
    expected = (hit >= 0) & (depth >= near)
    ours = frags.mask[0].reshape(-1).numpy()
    assert expected.sum() > 100
    assert (expected != ours).sum() == 0
    d = frags.depth[0].reshape(-1).detach().numpy()
    np.testing.assert_allclose(d[ours], depth[ours], rtol=1e-4)


def test_interpolate_gradcheck_attributes_and_positions():
    torch.manual_seed(0)
    H = W = 10
    K = intrinsics_from_fov(60, W, H).double()
    cams = Cameras(K, torch.eye(3).double(), torch.zeros(3).double(), W, H)
    V = torch.tensor([[-0.9, -0.8, 2.0], [0.9, -0.7, 2.3], [-0.2, 0.9, 1.8], [0.8, 0.8, 2.6]], dtype=torch.float64)
    F = torch.tensor([[0, 2, 1], [1, 2, 3]])
    attr = torch.randn(4, 3, dtype=torch.float64)

    def f(V, attr):
        pos = cams.project_clip(V, 0.5, 5.0)
        frags = rasterize(pos, F, (H, W))
        return interpolate(attr, frags, F)

    # visibility is piecewise constant: check that no pixel centre lies on an edge within eps
    assert rasterize(cams.project_clip(V, 0.5, 5.0), F, (H, W)).mask.sum() > 20
    torch.autograd.gradcheck(f, (V.requires_grad_(), attr.requires_grad_()), eps=1e-6, atol=1e-6)


def test_packed_and_dense_interpolation_agree():
    mesh = _scene()
    V = torch.tensor(mesh.vertices, dtype=torch.float32)
    F = torch.tensor(mesh.faces)
    cams = _cams()
    near, far = cams.near_far(BBOX)
    frags = rasterize(cams.project_clip(V, near, far), F, (cams.height, cams.width))
    dense = interpolate(V, frags, F)
    packed = interpolate_packed(V, frags, F)
    assert torch.allclose(dense.reshape(-1, 3)[frags.pix], packed)
    # interpolated world positions reproject onto their own pixels
    uv, _ = cams.project(packed.reshape(1, -1, 3).expand(len(cams), -1, -1))
    b = frags.pix_batch
    uv = uv[b, torch.arange(len(b))]
    rem = frags.pix % (cams.height * cams.width)
    assert torch.allclose(uv[:, 0], (rem % cams.width).float(), atol=2e-3)
    assert torch.allclose(uv[:, 1], (rem // cams.width).float(), atol=2e-3)


def _mask_loss_setup(dtype=torch.float64):
    mesh = trimesh.creation.icosphere(2, radius=0.5)
    V = torch.tensor(mesh.vertices, dtype=dtype)
    F = torch.tensor(mesh.faces)
    H = W = 48
    K = intrinsics_from_fov(40, W, H).to(dtype)
    cams = Cameras.look_at(
        torch.tensor([[2.4, 0.4, 0.6], [-0.5, 2.3, -0.4]], dtype=dtype),
        torch.zeros(3, dtype=dtype), torch.tensor([0.0, 0.0, 1.0], dtype=dtype), K, W, H,
    )
    yy, xx = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    target = (((xx - 27) ** 2 + (yy - 22) ** 2) < 11**2).to(dtype)[None].expand(2, H, W)
    nbrs = face_neighbors(F)

    def loss(V):
        pos = cams.project_clip(V, 0.5, 5.0)
        frags = rasterize(pos, F, (H, W), cull_backfaces=True)
        m = antialias(frags.mask.to(dtype)[..., None], frags, pos, F, nbrs)[..., 0]
        return ((m - target) ** 2).sum()

    return V, loss


def test_mask_gradient_matches_finite_differences():
    """Silhouette gradients: directional derivatives of an antialiased mask loss vs central differences."""
    V, loss = _mask_loss_setup()
    Vg = V.clone().requires_grad_(True)
    loss(Vg).backward()
    g = Vg.grad
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    torch.manual_seed(1)
    dirs = [g / g.norm()] + [torch.nn.functional.normalize(torch.randn_like(V).flatten(), dim=0).reshape(V.shape) for _ in range(3)]
    h = 2e-3
    for d in dirs:
        fd = (loss(V + h * d) - loss(V - h * d)) / (2 * h)
        an = (g * d).sum()
        assert abs(fd - an) <= 0.2 * abs(fd) + 0.05, (float(fd), float(an))


def test_antialias_coverage_is_area_like():
    """A half-plane edge at sub-pixel offset: antialiased coverage sums to the true covered area."""
    H = W = 16
    K = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]])
    cams = Cameras(K, torch.eye(3), torch.zeros(3), W, H)
    for offset in (0.1, 0.37, 0.5, 0.81):
        # vertical edge at u = 7 + offset (pixel units); the quad covers u < 7 + offset
        x_edge = (7 + offset - 7.5) / 16.0
        Vq = torch.tensor([[-5.0, -5.0, 1.0], [x_edge, -5.0, 1.0], [x_edge, 5.0, 1.0], [-5.0, 5.0, 1.0]])
        F = torch.tensor([[0, 2, 1], [0, 3, 2]])
        pos = cams.project_clip(Vq, 0.1, 10.0)
        frags = rasterize(pos, F, (H, W))
        m = antialias(frags.mask.float()[..., None], frags, pos, F)[0, ..., 0]
        # each row: covered length is (7 + offset) - (-0.5) pixels
        np.testing.assert_allclose(m.sum(1).numpy(), np.full(H, 7.5 + offset), atol=1e-4)


def test_rendered_views_are_antialiased_like_pixel_area_coverage():
    """RenderSnapshot.render blends edge pixels by the covered part of the pixel (a box filter),
    in every mode, while its "mask" (used for IoU) stays the binary pixel-centre coverage."""
    from studio.nds.snapshot import RenderSnapshot
    from studio.normalization import Normalization
    from studio.nds.shader import NeuralShader, ShaderConfig

    H = W = 16
    K = torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]])
    cam = Cameras(K, torch.eye(3), torch.zeros(3), W, H)
    torch.manual_seed(0)
    shader = NeuralShader(ShaderConfig()).eval()
    for offset in (0.2, 0.37, 0.81):
        x_edge = (7 + offset - 7.5) / 16.0  # the quad covers u < 7 + offset (pixel units)
        Vq = torch.tensor([[-5.0, -5.0, 1.0], [x_edge, -5.0, 1.0], [x_edge, 5.0, 1.0], [-5.0, 5.0, 1.0]])
        snap = RenderSnapshot(Vq, torch.tensor([[0, 2, 1], [0, 3, 2]]), shader, Normalization(torch.zeros(3), 1.0), "fp32")
        cover = np.clip(7 + offset - (np.arange(W) - 0.5), 0, 1)  # covered fraction of each column's pixels
        m = snap.render(cam, "mask")
        np.testing.assert_allclose(m["image"][..., 0], np.broadcast_to(cover, (H, W)), atol=1e-4)
        assert m["mask"].dtype == bool and (m["mask"] == (cover > 0.5)[None]).all()
        hard = snap.render(cam, "mask", antialiased=False)["image"][..., 0]
        np.testing.assert_array_equal(hard, np.broadcast_to((cover > 0.5).astype(np.float32), (H, W)))
        # shaded: the interior keeps its colour, the edge pixel holds coverage x its neighbour's colour
        s, s0 = snap.render(cam)["image"], snap.render(cam, antialiased=False)["image"]
        np.testing.assert_array_equal(s[:, :6], s0[:, :6])
        edge = int(np.nonzero((cover > 0) & (cover < 1))[0][0])
        inner = edge if cover[edge] > 0.5 else edge - 1
        np.testing.assert_allclose(s[:, edge], cover[edge] * s0[:, inner], atol=2e-3)
