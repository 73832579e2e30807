"""Per-view lighting: the light-aware shader, the loaders' light directions, and a session that
fits a light moving relative to the object."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from scene_utils import dented_sphere, render_truth, ring_cameras, write_nds
from studio.data import DatasetError, load_dataset
from studio.nds.config import preset
from studio.nds.session import ReconstructionError, ReconstructionSession
from studio.nds.shader import NeuralShader, ShaderConfig, light_features, load_shader, save_shader, shade
from studio.trainer import Trainer
from studio.overrides import with_settings


def test_light_features_are_lambert_and_phong_cosines():
    n = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])  # any length: normalized inside
    v = torch.tensor([[0.0, 0.6, 0.8], [0.0, 1.0, 0.0]])
    l = torch.tensor([[0.0, -0.6, 0.8], [0.0, 0.0, 1.0]])
    f = light_features(n, v, l)
    # row 0: n.l = 0.8; r = 2 (n.v) n - v = (0, -0.6, 0.8) = l, so r.l = 1
    # row 1: n.l = 0; n.v = 0, so r = -v = (0, -1, 0) and r.l = 0
    torch.testing.assert_close(f, torch.tensor([[0.8, 1.0], [0.0, 0.0]]))


def test_light_aware_shader_needs_and_uses_the_light(tmp_path):
    torch.manual_seed(0)
    sh = NeuralShader(ShaderConfig(light_input=True))
    assert sh.head[0].in_features == 256 + 6 + 3
    assert NeuralShader(ShaderConfig(light_input=True, light_cosines=True)).head[0].in_features == 256 + 6 + 5
    x, n = torch.rand(50, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    with pytest.raises(ValueError, match="light_dir"):
        sh(x, n, v)
    l1 = torch.tensor([[0.0, 0.0, 1.0]]).expand(50, 3)
    l2 = torch.tensor([[1.0, 0.0, 0.0]]).expand(50, 3)
    a, b = sh(x, n, v, l1), sh(x, n, v, l2)
    assert a.shape == (50, 3) and not torch.allclose(a, b)
    # bf16 chunked shading passes the light through, padding included
    torch.testing.assert_close(shade(sh, x, n, v, "bf16", light_dir=l1), a, atol=0.03, rtol=0)
    # the checkpoint describes itself: the light input comes back without arguments
    back = load_shader(save_shader(sh, tmp_path / "s.pt"))
    assert back.config.light_input
    torch.testing.assert_close(back(x, n, v, l1), a.detach())


def _light_scene(root, n_views=12, size=64):
    """The dented sphere seen from a ring, each view lit from its own random direction on the
    camera's side (unrelated to where the camera is, so the view direction cannot stand in for it)."""
    mesh = dented_sphere()
    cams = ring_cameras(n_views, size)
    g = torch.Generator().manual_seed(3)
    lights = torch.nn.functional.normalize(torch.randn(n_views, 3, generator=g) + 0.8 * torch.nn.functional.normalize(cams.centers, dim=-1), dim=-1)
    img, mask = render_truth(mesh, cams, lights)
    write_nds(root, img, mask, cams)
    mesh.export(root / "gt_mesh.ply")
    return mesh, cams, lights


def test_loader_reads_camera_frame_lights_and_turns_them_with_the_cameras(tmp_path):
    root = tmp_path / "scene"
    _, cams, lights = _light_scene(root, n_views=6, size=32)
    assert load_dataset(root).light_dirs is None  # NDS data: no lights recorded
    l_cam = torch.einsum("nij,nj->ni", cams.R, lights)  # as an observer knows the sun: camera axes
    np.savetxt(root / "light_dirs.txt", 3.0 * l_cam.numpy())  # any length
    ds = load_dataset(root)
    assert ds.light_source == "light_dirs.txt"
    torch.testing.assert_close(ds.light_dirs, lights, atol=1e-5, rtol=0)
    held = load_dataset(root, holdout=3)
    torch.testing.assert_close(held.heldout.light_dirs, lights[[0, 3]], atol=1e-5, rtol=0)
    assert held.light_dir(0) is not None and held.light_dirs.shape == (4, 3)

    # poses.json (studio synth) records the light in the mesh frame, with the true R; cameras
    # recovered in another gauge (a rotation Q of the world) get the light turned by Q too
    (root / "light_dirs.txt").unlink()
    cam_entries = [dict(name=f"{i:03d}", R=cams.R[i].tolist(), light_dir=lights[i].tolist()) for i in range(6)]
    (root / "poses.json").write_text(json.dumps({"cameras": cam_entries}))
    a = math.radians(40)
    Q = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    for i in range(6):  # R' = R Q^T: the same views of the world rotated by Q
        np.savetxt(root / "views" / f"{i:03d}_r.txt", (cams.R[i] @ Q.T).numpy())
    ds = load_dataset(root)
    assert ds.light_source == "poses.json"
    torch.testing.assert_close(ds.light_dirs, lights @ Q.T, atol=1e-5, rtol=0)


def test_bad_light_files_are_named(tmp_path):
    root = tmp_path / "scene"
    _light_scene(root, n_views=4, size=32)
    np.savetxt(root / "light_dirs.txt", np.zeros((4, 3)))
    with pytest.raises(DatasetError, match="light_dirs.txt.*non-zero"):
        load_dataset(root)
    np.savetxt(root / "light_dirs.txt", np.ones((3, 3)))
    with pytest.raises(DatasetError, match="light_dirs.txt.*expected 4x3"):
        load_dataset(root)


@pytest.fixture(scope="module")
def random_sun_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("sun") / "scene"
    _, cams, lights = _light_scene(root, n_views=24)
    np.savetxt(root / "light_dirs.txt", torch.einsum("nij,nj->ni", cams.R, lights).numpy())
    return root, load_dataset(root, holdout=4)  # 18 training views, 6 held out with lights of their own


def _fit_shader(root, ds, lighting, cosines=False, iterations=600):
    """Only the shader learns, on the true surface (frozen); returns (session, held-out L1)."""
    cfg = preset("default")
    cfg = with_settings(cfg, {"lighting": lighting})
    cfg = with_settings(cfg, {"shader.light_cosines": cosines})
    cfg = with_settings(cfg, {"init.kind": "mesh"})
    cfg = with_settings(cfg, {"init.mesh": root / "gt_mesh.ply"})
    cfg = with_settings(cfg, {"optim.iterations": iterations, "optim.lr_vertices": 0.0})
    cfg = with_settings(cfg, {"remesh.iterations": ()})
    cfg = with_settings(cfg, {"polish.steps": 0})  # NDS's own shader training is what is compared
    s = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    Trainer(s).run()
    ho, err = ds.heldout, []
    for i in range(len(ho)):
        m = ho.masks[i].numpy() > 0.5
        img = s.render(ho.cameras[i], light_dir=ho.light_dir(i))["image"]
        err.append(np.abs(img - ho.images[i].numpy())[m].mean())
    return s, float(np.mean(err))


def test_session_with_the_light_predicts_held_out_views_that_object_lighting_cannot(random_sun_scene):
    # measured at 600 iterations: held-out L1 0.090 (light), 0.034 (light + cosines), 0.153
    # (object lighting, which fits its training views by the view direction and grows worse
    # on new ones as it trains: 0.12 at 300 iterations, 0.17 at 1200)
    root, ds = random_sun_scene
    ho = ds.heldout
    sun, err_sun = _fit_shader(root, ds, "auto")
    _, err_cos = _fit_shader(root, ds, "auto", cosines=True)
    obj, err_obj = _fit_shader(root, ds, "object")
    assert sun.config.shader.light_input and not obj.config.shader.light_input
    print(f"measured: held-out L1 light {err_sun:.4f}, +cosines {err_cos:.4f}, object {err_obj:.4f} "
          f"(ratios {err_sun / err_obj:.3f} limit 0.75, {err_cos / err_obj:.3f} limit 0.4)")
    assert err_sun < 0.75 * err_obj, (err_sun, err_obj)
    assert err_cos < 0.4 * err_obj, (err_cos, err_obj)
    # the same held-out view under another view's light is far from its photo
    m = ho.masks[1].numpy() > 0.5
    other = sun.render(ho.cameras[1], light_dir=ho.light_dir(4))["image"]
    assert np.abs(other - ho.images[1].numpy())[m].mean() > 1.5 * err_sun
    # without a light of its own, a novel view gets the capture's mean camera-frame light
    assert sun.light_camera is not None and abs(float(sun.light_camera.norm()) - 1) < 1e-5
    assert sun.render(ho.cameras[0])["image"].shape == (64, 64, 3)


def test_light_input_without_lights_is_a_clear_error(tmp_path):
    root = tmp_path / "scene"
    _light_scene(root, n_views=4, size=32)
    ds = load_dataset(root)
    cfg = preset("default")
    cfg = with_settings(cfg, {"shader.light_input": True})
    cfg = with_settings(cfg, {"init.hull_resolution": 16})
    with pytest.raises(ReconstructionError, match="records none"):
        ReconstructionSession.from_dataset(ds, cfg)


def test_studio_sun_angles_round_trip():
    from studio.ui.panels.view import sun_angles, sun_vector

    np.testing.assert_allclose(sun_vector(0, 0), [0, 0, -1], atol=1e-12)  # behind the viewer
    np.testing.assert_allclose(sun_vector(90, 0), [1, 0, 0], atol=1e-12)  # to the right
    np.testing.assert_allclose(sun_vector(0, 90), [0, -1, 0], atol=1e-12)  # image up is -y
    for az, el in [(30, 10), (-120, -45), (179, 60)]:
        np.testing.assert_allclose(sun_angles(sun_vector(az, el)), (az, el), atol=1e-9)


def test_studio_renders_novel_views_under_the_users_sun(random_sun_scene):
    pytest.importorskip("viser")
    from net_utils import free_port
    from studio.ui import Studio, StudioOptions
    from studio.ui.panels.view import sun_vector

    root, ds = random_sun_scene
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "mesh", "init.mesh": root / "gt_mesh.ply"})
    session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    Trainer(session).run(150)  # long enough that the head has learnt the sun (difference 0.0117 in bf16 after 60)
    st = Studio(session, ds, port=free_port(), options=StudioOptions(autostart=False, eval_every=0)).start()
    try:
        assert st.panels.view.sun is not None  # sliders only for a light-aware shader
        cam = ds.heldout.cameras[0]
        st.panels.view.sun[0].value, st.panels.view.sun[1].value = 90.0, 0.0  # sun to the viewer's right
        torch.testing.assert_close(st.novel_light(cam), cam.R[0].T @ torch.tensor(sun_vector(90, 0), dtype=torch.float32))
        right = st.render_view(cam, "shaded")["image"]
        st.panels.view.sun[0].value = -90.0
        left = st.render_view(cam, "shaded")["image"]
        print(f"measured: sun slider changes the view by {np.abs(right - left).mean():.4f} (limit 0.01)")
        assert np.abs(right - left).mean() > 0.01  # the sun slider changes the picture
        assert st.errors == []
    finally:
        st.stop()
