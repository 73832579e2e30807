"""The texture stage (studio/texture/): lookups against independent references and finite
differences, the atlas's invariants, bake + fit of a synthetic object whose true texture is
known (rendered by trimesh's ray caster, not our rasterizer), and the exported files read back
by trimesh."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from studio.cameras import Cameras, intrinsics_from_fov
from studio.metrics import psnr
from studio.texture import (
    Appearance,
    TexturedMesh,
    bake_texture,
    fit_texture,
    load_appearance,
    load_textured_mesh,
    mip_pyramid,
    prepare_views,
    push_pull,
    render_textured,
    sample_bilinear,
    sample_mip,
    texel_surface,
    texture_lod,
    texture_size,
    uv_atlas,
    uv_screen_jacobian,
    write_textured_mesh,
)
from studio.texture.atlas import face_uv_gradients
from studio.texture.fit import view_averaged_base

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("xatlas")


def _close(a, b, atol=1e-7, rtol=1e-7) -> None:
    """allclose with the worst error in the message (torch.testing.assert_close's first call
    imports torch.distributed: 5 s of this file's minute on the busy 2-core machine)."""
    a, b = torch.as_tensor(a), torch.as_tensor(b).to(torch.as_tensor(a).dtype)
    assert a.shape == b.shape, (a.shape, b.shape)
    err = (a - b).abs()
    assert bool((err <= atol + rtol * b.abs()).all()), f"max abs error {float(err.max()):.3g}"


# ----------------------------------------------------------------------------- lookups
def test_bilinear_matches_grid_sample_inside_and_outside():
    g = torch.Generator().manual_seed(0)
    tex = torch.rand(6, 10, 3, generator=g, dtype=torch.float64)
    uv = torch.rand(200, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2  # some outside: clamp to the edge
    ref = F.grid_sample(tex.permute(2, 0, 1)[None], (2 * uv - 1)[None, None], mode="bilinear",
                        padding_mode="border", align_corners=False)[0, :, 0].T
    _close(sample_bilinear(tex, uv), ref)


def test_texel_centres_return_texels_and_pyramid_is_the_box_filter():
    tex = torch.rand(8, 8, 2, dtype=torch.float64)
    i, j = torch.meshgrid(torch.arange(8), torch.arange(8), indexing="ij")
    uv = torch.stack([(j.reshape(-1) + 0.5) / 8, (i.reshape(-1) + 0.5) / 8], -1).double()
    _close(sample_bilinear(tex, uv), tex.reshape(-1, 2))
    pyr = mip_pyramid(tex)
    assert [tuple(lv.shape) for lv in pyr] == [(8, 8, 2), (4, 4, 2), (2, 2, 2), (1, 1, 2)]
    _close(pyr[1], tex.reshape(4, 2, 4, 2, 2).mean((1, 3)))
    _close(pyr[3][0, 0], tex.mean((0, 1)))


def test_trilinear_blends_the_two_nearest_levels():
    g = torch.Generator().manual_seed(1)
    tex = torch.rand(16, 16, 3, generator=g, dtype=torch.float64)
    pyr = mip_pyramid(tex)
    uv = torch.rand(50, 2, generator=g, dtype=torch.float64)
    for lod in (0.0, 1.0, 1.25, 2.5):
        l0 = min(int(math.floor(lod)), len(pyr) - 2)
        t = lod - l0
        ref = (1 - t) * sample_bilinear(pyr[l0], uv) + t * sample_bilinear(pyr[l0 + 1], uv)
        _close(sample_mip(pyr, uv, torch.full((50,), lod, dtype=torch.float64)), ref)
    top = sample_mip(pyr, uv, torch.full((50,), 99.0, dtype=torch.float64))  # clamped to the 1x1 level
    _close(top, tex.mean((0, 1)).expand(50, 3))
    _close(sample_mip(pyr, uv, torch.full((50,), -3.0, dtype=torch.float64)),
                               sample_bilinear(tex, uv))


def test_lookup_gradients_by_finite_differences():
    """gradcheck in float64 w.r.t. the texture (through the pyramid), uv and lod; points kept
    away from texel-centre lines and integer levels, where the lookup has kinks."""
    g = torch.Generator().manual_seed(2)
    tex = torch.rand(4, 4, 2, generator=g, dtype=torch.float64, requires_grad=True)  # levels 4, 2, 1
    cells = torch.randint(0, 4, (5, 2), generator=g).double()
    uv = ((cells + 0.5 + 0.15 + 0.7 * torch.rand(5, 2, generator=g, dtype=torch.float64)) / 4).clamp(max=0.97)
    uv.requires_grad_()
    lod = torch.tensor([0.3, 0.7, 1.2, 1.6, 0.5], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t, u, l: sample_mip(mip_pyramid(t), u, l), (tex, uv, lod))
    assert torch.autograd.gradcheck(lambda t, u: sample_bilinear(t, u), (tex, uv))


def test_texture_lod_from_the_footprint_ellipse():
    H = W = 256
    iso = torch.tensor([[[2 / W, 0.0], [0.0, 2 / H]]])  # 2 texels per pixel on both axes: level 1
    assert texture_lod(iso, (H, W)).item() == pytest.approx(1.0)
    rot = torch.tensor([[[math.cos(0.3), -math.sin(0.3)], [math.sin(0.3), math.cos(0.3)]]]) @ iso
    assert texture_lod(rot, (H, W)).item() == pytest.approx(1.0, abs=1e-5)
    aniso = torch.tensor([[[16 / W, 0.0], [0.0, 1 / H]]])  # 16:1 footprint
    assert texture_lod(aniso, (H, W)).item() == pytest.approx(4.0, abs=1e-5)  # isotropic: the long axis
    assert texture_lod(aniso, (H, W), max_anisotropy=4).item() == pytest.approx(2.0, abs=1e-5)
    assert texture_lod(aniso, (H, W), max_anisotropy=64).item() == pytest.approx(0.0, abs=1e-5)


def test_uv_screen_jacobian_matches_ray_plane_finite_differences():
    """The analytic d(uv)/d(pixel) against intersecting the rays of neighbouring pixels with
    the triangle's plane and mapping the hits through its UV map."""
    V = torch.tensor([[-0.4, -0.3, 0.1], [0.5, -0.2, -0.2], [0.0, 0.6, 0.3]], dtype=torch.float64)
    Fc = torch.tensor([[0, 1, 2]])
    uv = torch.tensor([[0.1, 0.2], [0.7, 0.15], [0.3, 0.8]], dtype=torch.float64)
    G = face_uv_gradients(V, Fc, uv)[0]
    n = F.normalize(torch.linalg.cross(V[1] - V[0], V[2] - V[0]), dim=0)
    K = intrinsics_from_fov(45, 64, 48).double()
    cam = Cameras.look_at(torch.tensor([0.3, -1.5, 2.0]), torch.zeros(3), torch.tensor([0, 0, 1.0]), K, 64, 48)
    cam = cam.to(dtype=torch.float64)
    pix0 = cam.project(V.mean(0, keepdim=True))[0][0, 0]

    def uv_at(p):
        d = cam.pixel_rays(p[None, None])[0, 0]
        C = cam.centers[0]
        s = ((V[0] - C) @ n) / (d @ n)
        X = C + s * d
        return uv[0] + G @ (X - V[0]), X

    _, X = uv_at(pix0)
    J = uv_screen_jacobian(X[None], n[None], G[None], cam.centers[0], cam.R[0], cam.K[0])[0]
    h = 1e-4
    for k in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[k] = h
        fd = (uv_at(pix0 + e)[0] - uv_at(pix0 - e)[0]) / (2 * h)
        _close(J[:, k], fd, rtol=1e-6, atol=1e-9)


# ----------------------------------------------------------------------------- atlas
def _texel_cover_counts(uv: np.ndarray, faces: np.ndarray, S: int) -> np.ndarray:
    """How many UV triangles contain each texel centre (edge test in float64, plain numpy)."""
    counts = np.zeros((S, S), np.int32)
    P = uv[faces] * S - 0.5  # texel-centre coordinates: centre (i, j) at (j, i)
    for tri in P:
        x0, y0 = np.floor(tri.min(0)).astype(int)
        x1, y1 = np.ceil(tri.max(0)).astype(int)
        xs, ys = np.meshgrid(np.arange(max(x0, 0), min(x1, S - 1) + 1), np.arange(max(y0, 0), min(y1, S - 1) + 1))
        q = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
        e = [(tri[(k + 2) % 3, 0] - tri[(k + 1) % 3, 0]) * (q[:, 1] - tri[(k + 1) % 3, 1])
             - (tri[(k + 2) % 3, 1] - tri[(k + 1) % 3, 1]) * (q[:, 0] - tri[(k + 1) % 3, 0]) for k in range(3)]
        e = np.stack(e, -1)
        inside = (e >= 0).all(-1) | (e <= 0).all(-1)
        np.add.at(counts, (q[inside, 1].astype(int), q[inside, 0].astype(int)), 1)
    return counts


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_atlas_covers_every_face_without_overlaps(shape):
    m = trimesh.creation.icosphere(2) if shape == "sphere" else trimesh.creation.box(extents=[1, 2, 0.5]).subdivide()
    V = torch.tensor(m.vertices, dtype=torch.float32)
    Fc = torch.tensor(m.faces, dtype=torch.int64)
    S = 256
    atlas = uv_atlas(V, Fc, S, padding=2)
    uv = atlas.uv.double().numpy()
    faces = atlas.faces.numpy()
    # same faces, same order, seams only split vertices
    np.testing.assert_array_equal(atlas.vmap[atlas.faces].numpy(), m.faces)
    assert atlas.vmap.min() >= 0 and atlas.vmap.max() < len(V) and set(atlas.vmap.tolist()) == set(range(len(V)))
    assert (uv >= 0).all() and (uv <= 1).all()
    t = uv[faces] * S
    area = 0.5 * np.abs((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                        - (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1]))
    assert (area > 1e-3).all(), area.min()  # every face has positive UV area (texels^2)
    counts = _texel_cover_counts(uv, faces, S)
    # a texel centre exactly on an edge shared by two triangles of one chart counts twice: allow
    # that only on shared edges, i.e. no centre strictly inside two triangles
    shared = counts > 1
    assert shared.sum() <= 0.002 * (counts > 0).sum(), (shared.sum(), (counts > 0).sum())
    assert 0.3 < (counts > 0).mean() < 0.95  # packed, and gutters left
    assert atlas.padding >= 2 and atlas.charts >= 1


def test_texture_size_follows_the_pixel_footprint():
    m = trimesh.creation.box(extents=[1, 1, 1])
    V, Fc = torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces)
    K = intrinsics_from_fov(40, 400, 400)

    def cams(r):
        return Cameras.look_at(torch.tensor([[r, 0.3, 0.2], [-0.2, r, 0.1]]), torch.zeros(3), torch.tensor([0, 0, 1.0]),
                               K, 400, 400)

    near, far = texture_size(V, Fc, cams(2.0)), texture_size(V, Fc, cams(8.0))
    assert near & (near - 1) == 0 and far & (far - 1) == 0
    assert near == 4 * far or far == 256  # a quarter of the distance: 4x the texels per side
    assert texture_size(V, Fc, cams(0.7), max_size=1024) == 1024
    assert texture_size(V, Fc, cams(100.0)) == 256


def test_push_pull_keeps_known_texels_and_fills_the_rest():
    g = torch.Generator().manual_seed(3)
    vals = torch.rand(32, 32, 3, generator=g)
    known = torch.zeros(32, 32, dtype=torch.bool)
    known[4:12, 6:20] = True
    vals[~known] = 0
    out = push_pull(vals, known)
    _close(out[known], vals[known])
    assert torch.isfinite(out).all()
    lo, hi = vals[known].min(0).values, vals[known].max(0).values
    assert ((out >= lo - 1e-5) & (out <= hi + 1e-5)).all()  # a convex combination of known texels


# ----------------------------------------------------------------------------- synthetic object
def _truth_colour(X: np.ndarray) -> np.ndarray:
    """A smooth colour field of the 3-D position: the object's true texture."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    r = 0.5 + 0.3 * np.sin(2 * math.pi * 1.0 * x + 1) * np.cos(2 * math.pi * 0.7 * y)
    g = 0.5 + 0.3 * np.sin(2 * math.pi * 0.8 * z + 0.5 * x)
    b = 0.3 + 0.5 * (y + 0.5) * (z + 0.6) / 1.1
    return np.clip(np.stack([r, g, b], -1), 0, 1)


def _cameras(n: int, seed: int, res: int) -> Cameras:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return Cameras.look_at(torch.tensor(3.0 * d, dtype=torch.float32), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]),
                           intrinsics_from_fov(40, res, res), res, res)


def _ray_cast(mesh, cams: Cameras, shade=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Independent truth: trimesh's ray caster (rtree), one ray through each pixel centre of
    every view, cast in one call. ``shade(view [R], hits [R, 3]) -> [R]`` scales the colour."""
    N, H, W = len(cams), cams.height, cams.width
    dirs = cams.pixel_rays().reshape(-1, 3).double().numpy()
    origin = np.repeat(cams.centers.double().numpy(), H * W, 0)
    # only rays that meet the bounding sphere go to trimesh (its per-ray rtree query is the cost)
    c, r = mesh.bounding_sphere.primitive.center, mesh.bounding_sphere.primitive.radius
    oc = origin - c
    b = (oc * dirs).sum(1)
    near = np.nonzero(b * b - (oc * oc).sum(1) + r * r > 0)[0]
    loc, hit, _ = mesh.ray.intersects_location(origin[near], dirs[near], multiple_hits=False)
    ray = near[hit]
    col = _truth_colour(loc)
    if shade is not None:
        col = col * shade(ray // (H * W), loc)[:, None]
    imgs, masks = np.zeros((N * H * W, 3)), np.zeros(N * H * W)
    imgs[ray], masks[ray] = col, 1
    return (torch.tensor(imgs.reshape(N, H, W, 3), dtype=torch.float32),
            torch.tensor(masks.reshape(N, H, W), dtype=torch.float32))


@pytest.fixture(scope="module")
def cube_fit():
    box = trimesh.creation.box(extents=[1, 1, 1]).subdivide()
    V, Fc = torch.tensor(box.vertices, dtype=torch.float32), torch.tensor(box.faces, dtype=torch.int64)
    train, test = _cameras(10, 0, 64), _cameras(3, 1, 64)
    images, masks = _ray_cast(box, train)
    held_images, held_masks = _ray_cast(box, test)
    S = texture_size(V, Fc, train)
    atlas = uv_atlas(V, Fc, S)
    mesh = TexturedMesh.from_atlas(V, Fc, atlas)
    surface = texel_surface(mesh.vertices, mesh.normals, atlas)
    baked, weight = bake_texture(V, Fc, surface, images, masks, train)
    app0 = Appearance.initial(baked, sh_degree=1)  # degree 2 fits 10 views of a Lambertian cube less well (~1.5 dB)
    views = prepare_views(mesh, app0, images, masks, train)
    app, stats = fit_texture(views, app0, steps=200)
    return dict(mesh=mesh, app0=app0, app=app, stats=stats, test=test, held=(held_images, held_masks), S=S,
                weight=weight, surface=surface)


def _heldout_psnr(mesh, app, cams, held) -> list[float]:
    img, _ = render_textured(mesh, app, cams, antialiased=False)  # point-sampled, as the ray caster
    return [psnr(img[i], held[0][i], held[1][i]) for i in range(len(cams))]


def test_cube_texture_baked_and_fitted_to_35_db_on_held_out_views(cube_fit):
    c = cube_fit
    assert c["S"] == 256
    assert (c["weight"].reshape(-1)[c["surface"].texel] > 0).float().mean() > 0.95  # the bake saw the cube
    baked = _heldout_psnr(c["mesh"], c["app0"], c["test"], c["held"])
    fitted = _heldout_psnr(c["mesh"], c["app"], c["test"], c["held"])
    assert min(baked) > 30, baked
    assert min(fitted) >= 35, fitted
    assert np.mean(fitted) > np.mean(baked)
    _, cov = render_textured(c["mesh"], c["app"], c["test"])  # antialiased: coverage in [0, 1]
    assert cov.min() >= 0 and cov.max() <= 1 and ((cov > 0.5) == (c["held"][1] > 0.5)).float().mean() > 0.99


def test_glb_obj_and_appearance_round_trip(cube_fit, tmp_path):
    c = cube_fit
    mesh, app = c["mesh"], c["app"]
    paths = write_textured_mesh(tmp_path, mesh, app)
    assert all(p.exists() for p in paths.values())
    q = (app.albedo.clamp(0, 1) * 255).round().to(torch.uint8)  # the PNG's texels
    S = app.albedo.shape[0]
    # texel centres inside the triangles: their uv, and the colour trimesh itself reads there
    uv_faces = mesh.uv[mesh.faces].double()  # [F, 3, 2]
    g = torch.Generator().manual_seed(4)
    b = torch.rand(len(mesh.faces), 3, generator=g, dtype=torch.float64) + 0.2
    b = b / b.sum(1, keepdim=True)
    centre = torch.floor((b[:, :, None] * uv_faces).sum(1) * S) + 0.5  # a texel centre near a point inside
    for path in (paths["glb"], paths["obj"]):
        tm = trimesh.load(str(path), force="mesh", process=False)
        np.testing.assert_allclose(tm.vertices, mesh.vertices.numpy(), atol=1e-6)
        np.testing.assert_array_equal(tm.faces, mesh.faces.numpy())
        np.testing.assert_allclose(tm.visual.uv[:, 0], mesh.uv[:, 0].numpy(), atol=1e-6)
        np.testing.assert_allclose(tm.visual.uv[:, 1], 1 - mesh.uv[:, 1].numpy(), atol=1e-6)  # OBJ's v up
        img = tm.visual.material.baseColorTexture if path.suffix == ".glb" else tm.visual.material.image
        uv_tm = np.stack([centre[:, 0] / S, 1 - centre[:, 1] / S], -1)
        col = trimesh.visual.color.uv_to_color(uv_tm, img)[:, :3]  # trimesh's lookup, nearest texel
        ij = (centre - 0.5).long()
        np.testing.assert_array_equal(col, q[ij[:, 1], ij[:, 0]].numpy())
        if path.suffix == ".glb":
            assert tm.visual.material.metallicFactor == 0 and tm.visual.material.roughnessFactor == 1
        loaded, base = load_textured_mesh(path)
        _close(base.albedo, q.float() / 255)
        _close(loaded.uv, mesh.uv, atol=1e-6, rtol=0)
        _close(loaded.normals, mesh.normals, atol=1e-4, rtol=0)
    back = load_appearance(paths["appearance"])
    _close(back.albedo, app.albedo, atol=1e-3, rtol=0)  # float16 on disk
    _close(back.sh, app.sh, atol=1e-3, rtol=0)
    assert back.sh_degree == app.sh_degree and back.max_anisotropy == app.max_anisotropy
    d = torch.load(paths["appearance"], weights_only=True)
    assert d["kind"] == "studio.texture.appearance" and d["version"] == 1 and "layout" in d
    img_a, _ = render_textured(mesh, app, c["test"][:1])
    img_b, _ = render_textured(mesh, back, c["test"][:1])
    assert psnr(img_a[0], img_b[0]) > 50


def test_lit_sphere_fits_albedo_and_the_sun():
    """Under a sun that moves with the views, the texture holds albedo and the fitted ambient
    share matches the truth's."""
    sphere = trimesh.creation.icosphere(2, radius=0.7)
    V, Fc = torch.tensor(sphere.vertices, dtype=torch.float32), torch.tensor(sphere.faces, dtype=torch.int64)
    train, test = _cameras(8, 5, 48), _cameras(2, 6, 48)
    rng = np.random.default_rng(7)
    lights = rng.normal(size=(10, 3))
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    ambient = 0.25

    def shade(offset):
        def f(view, loc):
            n = loc / np.linalg.norm(loc, axis=1, keepdims=True)  # the sphere's true normal
            return ambient + (1 - ambient) * np.clip((n * lights[offset + view]).sum(1), 0, None)
        return f

    images, masks = _ray_cast(sphere, train, shade(0))
    held = _ray_cast(sphere, test, shade(8))
    L = torch.tensor(lights, dtype=torch.float32)
    atlas = uv_atlas(V, Fc, 256)
    mesh = TexturedMesh.from_atlas(V, Fc, atlas)
    app0 = Appearance.initial(torch.zeros(256, 256, 3), sh_degree=0, lit=True)
    baked, _ = bake_texture(V, Fc, texel_surface(mesh.vertices, mesh.normals, atlas), images, masks, train, L[:8],
                            shading=app0.shading)
    app0.albedo = baked
    app, _ = fit_texture(prepare_views(mesh, app0, images, masks, train, L[:8]), app0, steps=200)
    assert app.shading[0] == pytest.approx(ambient, abs=0.05)
    img, _ = render_textured(mesh, app, test, L[8:], antialiased=False)
    scores = [psnr(img[i], held[0][i], held[1][i]) for i in range(2)]
    assert min(scores) > 30, scores
    flat, _ = render_textured(mesh, app, test, None, antialiased=False)  # no sun given: the albedo
    assert min(psnr(flat[i], held[0][i], held[1][i]) for i in range(2)) < min(scores) - 3


def test_view_averaged_base_holds_what_the_training_views_saw(cube_fit):
    """Cameras all above the cube and a view term that brightens views from above: the albedo
    alone is too dark from every training view; the exported base colour (albedo plus the view
    term averaged over the views that saw each texel) renders close to the full appearance."""
    c = cube_fit
    mesh, app = c["mesh"], c["app"]
    d = torch.tensor(np.random.default_rng(5).normal(size=(8, 3)), dtype=torch.float32)
    d[:, 2] = d[:, 2].abs() + 1.0  # every camera above (direction z > 0)
    d = F.normalize(d, dim=-1)
    cams = Cameras.look_at(3.0 * d, torch.zeros(3), torch.tensor([0.0, 1.0, 0.0]), intrinsics_from_fov(40, 64, 64), 64, 64)
    sh = torch.zeros_like(app.sh)
    sh[..., 3 * 1:3 * 1 + 3] = 0.3  # band-1 z basis (0.4886 z): + ~0.1..0.15 from above, every colour
    lifted = Appearance(app.albedo.clamp(0, 0.7), sh, app.sh_degree, None, app.max_anisotropy)
    full, cov = render_textured(mesh, lifted, cams, antialiased=False)
    views = prepare_views(mesh, lifted, full, cov, cams)
    base = view_averaged_base(views, lifted)
    assert base.shape == app.albedo.shape and bool(((base >= 0) & (base <= 1)).all())
    plain = Appearance(lifted.albedo, None, 0, None, app.max_anisotropy)
    baked = Appearance(base, None, 0, None, app.max_anisotropy)
    img_plain, _ = render_textured(mesh, plain, cams, antialiased=False)
    img_base, _ = render_textured(mesh, baked, cams, antialiased=False)
    p_plain = np.mean([psnr(img_plain[i], full[i], cov[i]) for i in range(len(cams))])
    p_base = np.mean([psnr(img_base[i], full[i], cov[i]) for i in range(len(cams))])
    print(f"base colour from the training views: {p_base:.1f} dB, the albedo alone {p_plain:.1f} dB")
    assert p_plain < 22 and p_base > p_plain + 8, (p_plain, p_base)
    # without a view term the base is the albedo; and it is what mesh.png holds
    assert torch.equal(view_averaged_base(views, Appearance(app.albedo, None, 0)), app.albedo.clamp(0, 1))
