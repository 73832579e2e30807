"""The NDS session end to end on a small synthetic scene, plus guards and persistence."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from scene_utils import make_scene
from studio.data import load_dataset
from studio.metrics import surface_metrics
from studio.nds.config import PRESETS, config_from_dict, preset
from studio.overrides import apply_overrides, config_to_dict
from studio.nds.session import ReconstructionSession


def _session(tmp_path, iterations=300, **kw):
    root, gt = make_scene(tmp_path / "scene", n_views=12, size=64)
    ds = load_dataset(root)
    cfg = preset("default")
    cfg.optim.iterations = iterations
    cfg.remesh.iterations = (100, 200)
    cfg.init.hull_resolution = 16
    cfg.polish.steps = 0  # the geometry is what these tests check; test_polish.py covers the polish
    for k, v in kw.items():
        setattr(cfg.optim, k, v)
    logs = []
    s = ReconstructionSession.from_dataset(ds, cfg, log=logs.append)
    return s, gt, logs


def _chamfer(session, gt):
    V, F = session.mesh_world()
    return surface_metrics(V, F, gt.vertices, gt.faces, n_samples=20000)["chamfer"]


def test_optimization_reduces_surface_distance_from_the_visual_hull(tmp_path):
    s, gt, logs = _session(tmp_path)
    before = _chamfer(s, gt)
    s.run()
    after = _chamfer(s, gt)
    assert s.iteration == 300
    assert s.remesh_count == 2, logs
    assert s.faces.shape[0] > s.initial_mesh[1].shape[0]
    hist = s.history["mask"]
    assert np.mean(hist[-30:]) < np.mean(hist[:30])
    print(f"measured: chamfer {before:.4g} -> {after:.4g} (ratio {after / before:.3f}, limit 0.6)")
    assert after < 0.6 * before, (before, after)


def test_settings_change_between_steps_and_reset(tmp_path):
    s, _, _ = _session(tmp_path, iterations=10)
    s.step()
    s.weights.mask = 0.0
    s.weights.shading = 0.0
    s.weights.laplacian = 0.0
    s.weights.normal = 0.0
    r = s.step()
    assert r.losses["total"] == 0.0  # the new weights were used
    s.set_lr(vertices=0.5, shader=0.25)
    assert s.vertex_optimizer.param_groups[0]["lr"] == 0.5
    assert s.shader_optimizer.param_groups[0]["lr"] == 0.25
    s.reset()
    assert s.iteration == 0 and torch.equal(s.vertices, s.initial_mesh[0])


def test_remesh_guard_keeps_the_mesh_on_a_broken_result(tmp_path):
    s, _, logs = _session(tmp_path, iterations=10)
    with torch.no_grad():
        s.offsets[:5] = float("nan")  # a tangled / NaN mesh that remeshing must not accept
    faces_before = s.faces.clone()
    assert s.remesh() is False
    assert torch.equal(s.faces, faces_before)
    assert any("rejected" in m or "kept" in m for m in logs), logs


def test_non_finite_gradient_rolls_back_and_continues(tmp_path):
    s, _, logs = _session(tmp_path, iterations=10)
    s.step()
    good = s.vertices.clone()
    lr = s.lr_vertices
    s.base_vertices[0, 0] = float("nan")  # poison the geometry: loss and gradients go NaN
    r = s.step()
    assert r.losses.get("rolled_back") == 1.0
    assert any("rolled back" in m for m in logs)
    assert s.lr_vertices == pytest.approx(lr / 2)
    s.base_vertices[0, 0] = good[0, 0] - s.offsets[0, 0].detach()
    r = s.step()
    assert math.isfinite(r.losses["total"]) and torch.isfinite(s.vertices).all()


def test_session_state_round_trip_is_exact(tmp_path):
    s, _, _ = _session(tmp_path, iterations=20, precision="fp32")
    for _ in range(5):
        s.step()
    state = s.state_dict()
    a = [s.step().losses["total"] for _ in range(3)]
    s2, _, _ = _session(tmp_path / "b", iterations=20, precision="fp32")
    s2.load_state_dict(state)
    b = [s2.step().losses["total"] for _ in range(3)]
    assert a == pytest.approx(b, rel=1e-5)


def test_config_dict_round_trip():
    cfg = preset("fast")
    cfg.remesh.iterations = (3, 7)
    again = config_from_dict(json.loads(json.dumps(config_to_dict(cfg))))
    assert again == cfg


def test_overrides_set_nested_fields_and_name_unknown_ones():
    cfg = apply_overrides(preset("default"), ["shader.encoding=gaussian", "seed=3", "optim.lr_shader=2e-3",
                                              "remesh.iterations=(10, 20)", "shader.light_input=True"])
    assert (cfg.shader.encoding, cfg.seed, cfg.optim.lr_shader) == ("gaussian", 3, 2e-3)
    assert cfg.remesh.iterations == (10, 20) and cfg.shader.light_input is True
    assert apply_overrides(preset("default"), ["remesh.iterations=500", "optim.lr_shader=1"]).remesh.iterations == (500,)
    for bad in ("shader.nope=1", "nope=1", "shader=1", "seed", "seed=", "shader.encoding.x=1"):
        with pytest.raises(ValueError, match="no such setting"):
            apply_overrides(preset("default"), [bad])
    with pytest.raises(ValueError, match="takes a int"):
        apply_overrides(preset("default"), ["seed=abc"])
    cfg = preset("default")
    with pytest.raises(ValueError, match="shader.encoding is one of positional, gaussian, none"):
        apply_overrides(cfg, ["shader.encoding=fourier"])
    assert cfg.shader.encoding == "positional"  # a rejected value is not kept
    with pytest.raises(ValueError, match="polish.loss is one of l1, l2"):  # every Literal field is checked
        apply_overrides(cfg, ["polish.loss=l3"])
    assert cfg.polish.loss == "l2"


def test_cli_reconstruct_evaluate_render(tmp_path):
    root, _ = make_scene(tmp_path / "scene", n_views=8, size=48)
    out = tmp_path / "run"
    env_py = [sys.executable, "-m", "studio"]
    r = subprocess.run(
        env_py + ["reconstruct", str(root), "--out", str(out), "--iterations", "30", "--holdout", "4", "--hull-resolution", "16"],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("mesh.ply", "shader.pt", "config.json", "losses.csv", "session.pt"):
        assert (out / f).exists(), f
    assert json.loads((out / "config.json").read_text())["run"]["pixel_offset"] == 0.0  # evaluate/render reload with it
    r = subprocess.run(env_py + ["evaluate", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    for k in ("iou", "psnr", "ssim", "ssim_full", "chamfer", "chamfer_rel", "accuracy", "completeness", "normal_consistency", "fscore_0.5", "fscore_1"):
        assert k in m, k
    assert m["views"] == 2 and m["iou"] > 0.8
    assert (out / "heldout.png").exists()
    r = subprocess.run(env_py + ["render", str(out), "--mode", "shaded", "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(list((tmp_path / "r").glob("*.png"))) == 8
    # bad input: a clear one-line error and exit code 2, no traceback
    r = subprocess.run(env_py + ["reconstruct", str(tmp_path / "nope"), "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr


def test_kill_9_mid_run_then_resume_matches_an_uninterrupted_run(tmp_path):
    """Checkpoints are atomic: a hard kill loses at most --snapshot-every iterations and resume is exact."""
    import os
    import signal
    import time

    root, _ = make_scene(tmp_path / "scene", n_views=8, size=48)
    base = [sys.executable, "-m", "studio", "reconstruct", str(root), "--iterations", "30", "--hull-resolution", "16",
            "--precision", "fp32", "--snapshot-every", "10"]
    ref = tmp_path / "ref"
    r = subprocess.run(base + ["--out", str(ref)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]

    out = tmp_path / "killed"
    p = subprocess.Popen(base + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not (out / "snapshots" / "mesh_00020.ply").exists():
        assert p.poll() is None and time.time() - t0 < 240, "run ended before the kill"
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    state = torch.load(out / "session.pt", weights_only=False)  # never half-written
    assert state["iteration"] >= 10  # at most --snapshot-every iterations lost
    killed_rows = np.loadtxt(out / "losses.csv", delimiter=",", skiprows=1, ndmin=2)
    r = subprocess.run(base + ["--out", str(out), "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    a = np.loadtxt(ref / "losses.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(out / "losses.csv", delimiter=",", skiprows=1)
    assert a.shape == b.shape == (30, 7)  # iteration + total + 5 terms
    # Tell a run-to-run difference (the killed process already differed before the kill) from an
    # inexact resume when this fails. It once failed on CI because processes differed: MKL's VML
    # start-up race (fixed by studio.numerics, tests/test_numerics.py).
    pre = killed_rows[: len(a)]
    differ = np.nonzero(~np.isclose(pre, a[: len(pre)], rtol=1e-4, atol=1e-6).all(1))[0]
    where = f"the killed run itself differed from the reference from row {differ[0]} (before the kill at row {len(pre)})" \
        if len(differ) else f"the rows before the kill (1-{len(pre)}) match; the difference comes after the resume"
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, err_msg=where)


def test_nds_preset_is_nds_as_published_and_default_differs_only_by_the_measured_levers():
    from studio.nds.losses import LossWeights
    from studio.nds.shader import ShaderConfig

    nds = preset("nds")
    assert nds.preset == "nds" and nds.polish.steps == 0
    assert nds.shader == ShaderConfig() and (nds.shader.hidden_features, nds.shader.hidden_layers, nds.shader.head_features) == (256, 3, 128)
    assert nds.weights == LossWeights() and nds.weights.shading_pixels == 0 and nds.weights.shading_fraction == 0.75
    assert (nds.optim.iterations, nds.optim.lr_vertices, nds.optim.lr_shader) == (2000, 1e-3, 1e-3)
    assert nds.remesh.iterations == (500, 1000, 1500) and nds.remesh.min_edge_pixels == 0.0
    assert nds.init.kind == "hull" and nds.init.hull_resolution == 32
    d = preset("default")
    changed = {k for k, v in config_to_dict(d).items() if config_to_dict(nds)[k] != v}
    assert changed <= {"preset", "shader", "weights", "remesh", "polish"}, changed
    for cfg in (d, nds):  # the CLI and the studio take every preset by name
        assert cfg.preset in PRESETS


def test_a_256_wide_shader_checkpoint_of_an_older_default_still_loads(tmp_path):
    from studio.nds.shader import NeuralShader, ShaderConfig, load_shader, save_shader

    old = NeuralShader(ShaderConfig(hidden_features=256))
    save_shader(old, tmp_path / "shader.pt")
    new = load_shader(tmp_path / "shader.pt")
    assert new.config.hidden_features == 256
    x = torch.rand(5, 3)
    n = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    torch.testing.assert_close(new(x, n, n), old.eval()(x, n, n))


def test_remesh_never_goes_below_the_pixel_floor(tmp_path):
    s, _, _ = _session(tmp_path, iterations=20, precision="fp32")
    s.config.remesh.min_edge_pixels = 1.0
    s.config.remesh.edge_length_factor = 0.01  # asks for edges far below a pixel
    from studio.geometry import mean_edge_length

    assert s.remesh()
    # the floor is one pixel of the median view at the box centre (computed here independently)
    c = s.cameras.centers.norm(dim=-1) / s.cameras.K[:, 0, 0]
    floor = float(c.median())
    mel = float(mean_edge_length(s.vertices, s.faces))
    assert 0.7 * floor < mel < 1.5 * floor, (mel, floor)
    assert any("under 1 px" in m for m in s.messages)


def test_cli_checkpoints_by_wall_time_so_an_early_kill_can_be_resumed(tmp_path):
    """Before any --snapshot-every iteration: session.pt appears by wall time, and --resume finishes the run."""
    import os
    import signal
    import time

    root, _ = make_scene(tmp_path / "scene", n_views=8, size=48)
    base = [sys.executable, "-m", "studio", "reconstruct", str(root), "--iterations", "400", "--hull-resolution", "16",
            "--precision", "fp32", "--snapshot-every", "500", "--checkpoint-seconds", "1", "--set", "polish.steps=0"]
    out = tmp_path / "run"
    p = subprocess.Popen(base + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not (out / "session.pt").exists():
        assert p.poll() is None and time.time() - t0 < 240, "run ended before any checkpoint"
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    it = torch.load(out / "session.pt", weights_only=False)["iteration"]
    assert 0 < it < 400
    r = subprocess.run(base + ["--out", str(out), "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"resumed from {out / 'session.pt'} at iteration {it}" in r.stdout
    assert json.loads((out / "config.json").read_text())["iteration"] == 400
