"""The NDS session end to end on a small synthetic scene, plus guards and persistence."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from scene_utils import make_scene
from studio.data import load_dataset
from studio.metrics import surface_metrics
from studio.nds.config import PRESETS, config_from_dict, preset
from studio.overrides import apply_overrides, config_to_dict, with_settings
from studio.nds.session import ReconstructionSession
from studio.trainer import Trainer


def _session(tmp_path, iterations=300, **kw):
    root, gt = make_scene(tmp_path / "scene", n_views=12, size=64)
    ds = load_dataset(root)
    cfg = preset("default")
    cfg = with_settings(cfg, {"optim.iterations": iterations})
    cfg = with_settings(cfg, {"remesh.iterations": (100, 200)})
    cfg = with_settings(cfg, {"init.hull_resolution": 16})
    cfg = with_settings(cfg, {"polish.steps": 0})  # the geometry is what these tests check; test_polish.py covers the polish
    cfg = with_settings(cfg, {f"optim.{k}": v for k, v in kw.items()})
    logs = []
    s = ReconstructionSession.from_dataset(ds, cfg, log=logs.append)
    return s, gt, logs


def _chamfer(session, gt):
    V, F = session.mesh_world()
    return surface_metrics(V, F, gt.vertices, gt.faces, n_samples=20000)["chamfer"]


def test_optimization_reduces_surface_distance_from_the_visual_hull(tmp_path):
    s, gt, logs = _session(tmp_path)
    before = _chamfer(s, gt)
    Trainer(s).run()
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
    for key in ("mask", "shading", "laplacian", "normal"):
        s.set_weight(key, 0.0)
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
    cfg = with_settings(cfg, {"remesh.iterations": (3, 7)})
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


# ``python -m studio ARGS`` with ReconstructionSession.step wrapped: each step is followed by
# ``pad`` seconds of sleep, and once the session reached ``hold_at`` iterations, or once the file
# ``hold_when`` exists, the step does not return: it writes the file ``held`` (the iteration)
# and waits for the test's kill -9. So the run can never finish before the test kills it,
# however fast the machine; the resume runs the plain CLI.
_GATED_CLI = r"""
import os, runpy, sys, time
pad, hold_at, hold_when, held = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
sys.argv = [sys.argv[0]] + sys.argv[5:]
from studio.nds.session import ReconstructionSession
from studio.overrides import with_settings
step = ReconstructionSession.step
def gated_step(self, *args, **kwargs):
    r = step(self, *args, **kwargs)
    time.sleep(pad)
    if self.iteration >= hold_at or (hold_when and os.path.exists(hold_when)):
        with open(held + ".tmp", "w") as f:
            f.write(str(self.iteration))
        os.replace(held + ".tmp", held)
        time.sleep(600)  # killed long before
        os._exit(3)
    return r
ReconstructionSession.step = gated_step
runpy.run_module("studio", run_name="__main__", alter_sys=True)
"""


def _gated_reconstruct(args: list[str], held, pad: float = 0.0, hold_at: int = 10**9, hold_when="") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _GATED_CLI, str(pad), str(hold_at), str(hold_when), str(held), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _kill_when(p: subprocess.Popen, ready, what: str, timeout: float = 600) -> None:
    """Poll ``ready()`` until it holds (the gated run cannot end first), then kill -9 ``p``."""
    import os
    import signal
    import time

    end = time.monotonic() + timeout
    try:
        while not ready():
            assert p.poll() is None, f"the run ended (exit {p.returncode}) before {what}"
            assert time.monotonic() < end, f"no {what} in {timeout} s"
            time.sleep(0.05)
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
        p.wait()


def test_kill_9_mid_run_then_resume_matches_an_uninterrupted_run(tmp_path):
    """Checkpoints are atomic: a hard kill loses at most --snapshot-every iterations and resume is exact."""
    root, _ = make_scene(tmp_path / "scene", n_views=8, size=48)
    args = ["reconstruct", str(root), "--iterations", "30", "--hull-resolution", "16",
            "--precision", "fp32", "--snapshot-every", "10"]
    base = [sys.executable, "-m", "studio"] + args
    ref = tmp_path / "ref"
    r = subprocess.run(base + ["--out", str(ref)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]

    out = tmp_path / "killed"
    # killed at some moment between the snapshot of iteration 20 and iteration 25 (where the gate holds)
    p = _gated_reconstruct(args + ["--out", str(out)], tmp_path / "held", hold_at=25)
    _kill_when(p, lambda: (out / "snapshots" / "mesh_00020.ply").exists(), "the snapshot of iteration 20")
    state = torch.load(out / "session.pt", weights_only=False)  # never half-written
    assert 10 <= state["iteration"] <= 25  # at most --snapshot-every iterations lost
    killed_rows = np.loadtxt(out / "losses.csv", delimiter=",", skiprows=1, ndmin=2)
    r = subprocess.run(base + ["--out", str(out), "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"at iteration {state['iteration']}" in r.stdout, r.stdout[-2000:]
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
    # ... and by the texture stage after the polish, which NDS does not have (its appearance is the shader)
    assert changed <= {"preset", "shader", "weights", "remesh", "polish", "texture"}, changed
    assert not nds.texture.enabled and d.texture.enabled
    for cfg in (d, nds):  # the CLI and the studio take every preset by name
        assert cfg.preset in PRESETS


FIXTURE_5E9E8B3 = Path(__file__).resolve().parent / "fixtures" / "run_5e9e8b3"


def test_a_run_folder_written_by_release_5e9e8b3_still_loads(tmp_path):
    """A run folder committed as written by release 5e9e8b3 (tests/fixtures/run_5e9e8b3/README.txt:
    8 iterations, one remesh 320 -> 1280 faces, a 32-wide shader, not today's default width):
    today's readers load every file, the files agree with each other, and today's session
    renders and shades it as the release itself did (expected.json, computed by the release)."""
    from studio.nds.shader import load_shader, read_shader_checkpoint
    from studio.runfolder import load_run, load_session_state

    expected = json.loads((FIXTURE_5E9E8B3 / "expected.json").read_text())
    run = load_run(FIXTURE_5E9E8B3)
    assert run.config["iteration"] == 8 and run.holdout == 3 and run.precision == "fp32"
    assert run.faces.shape == (1280, 3) and run.vertices.shape[1] == 3
    assert run.norm.scale == pytest.approx(0.85) and run.shader is not None
    state = load_session_state(FIXTURE_5E9E8B3)
    assert (state["iteration"], state["remesh_count"], state["polished_at"]) == (8, 1, 8)
    np.testing.assert_array_equal(state["faces"].numpy(), run.faces)  # session.pt and mesh.ply: one mesh

    # today's session, made from the run's own recipe on the same scene, takes the state
    cfg = config_from_dict(run.config["recon"])
    assert cfg.shader.hidden_features == 32 and cfg.remesh.iterations == (4,)
    root, _ = make_scene(tmp_path / "scene", n_views=6, size=32)
    ds = load_dataset(root, holdout=run.holdout)
    s = ReconstructionSession.from_dataset(ds, cfg)
    assert s.faces.shape[0] == 320 and s.norm.scale == pytest.approx(run.norm.scale)
    s.load_state_dict(state)
    assert s.iteration == 8 and s.faces.shape == (1280, 3) and s.remesh_count == 1 and s.polished_at == 8
    assert s.history["iteration"] == list(range(1, 9))
    V, F = s.mesh_world()
    np.testing.assert_allclose(V, run.vertices, atol=1e-5)
    np.testing.assert_array_equal(F, run.faces)

    # shader.pt: today's loader rebuilds the release's shader; it is session.pt's and shades as the release did
    shader = load_shader(FIXTURE_5E9E8B3 / "shader.pt")
    assert shader.config.hidden_features == 32 and shader.config.head_features == 16
    assert read_shader_checkpoint(FIXTURE_5E9E8B3 / "shader.pt")["extra"]["normalization"]["scale"] == pytest.approx(0.85)
    for (name, a), b in zip(shader.state_dict().items(), state["shader"].values()):
        torch.testing.assert_close(a, b, msg=name)
    e = expected["shader"]
    x, n, v = (torch.tensor(e[k]) for k in ("x", "n", "view_dir"))
    with torch.no_grad():
        torch.testing.assert_close(shader(x, n, v), torch.tensor(e["rgb"]), atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(s.shader.eval()(x, n, v), torch.tensor(e["rgb"]), atol=1e-5, rtol=1e-4)

    # it renders: the mask of training view 0 is the release's (not empty, not the whole image)
    out = s.render(ds.cameras[0], "shaded")
    mask = np.asarray(out["mask"], bool)
    want = np.array([[c == "1" for c in row] for row in expected["view0"]["mask_rows"]])
    assert mask.shape == want.shape == (32, 32)
    assert 0.2 < want.mean() < 0.9 and (mask != want).sum() <= 3, (mask != want).sum()
    np.testing.assert_allclose(np.asarray(out["image"])[mask].mean(0), expected["view0"]["image_mean_in_mask"], atol=0.01)

    # and training goes on from it: its optimizer states are usable
    r = s.step()
    assert s.iteration == 9 and math.isfinite(r.losses["total"]) and torch.isfinite(s.vertices).all()


def test_remesh_never_goes_below_the_pixel_floor(tmp_path):
    s, _, _ = _session(tmp_path, iterations=20, precision="fp32")
    s.config = with_settings(s.config, {"remesh.min_edge_pixels": 1.0})
    s.set_schedule(edge_length_factor=0.01)  # asks for edges far below a pixel
    from studio.geometry import mean_edge_length

    assert s.remesh()
    # the floor is one pixel of the median view at the box centre (computed here independently)
    c = s.cameras.centers.norm(dim=-1) / s.cameras.K[:, 0, 0]
    floor = float(c.median())
    mel = float(mean_edge_length(s.vertices, s.faces))
    assert 0.7 * floor < mel < 1.5 * floor, (mel, floor)
    assert any("under 1 px" in m for m in s.messages)


def test_cli_checkpoints_by_wall_time_so_an_early_kill_can_be_resumed(tmp_path):
    """Before any --snapshot-every iteration or remesh: session.pt appears by wall time, and
    --resume finishes the run. Each step of the killed run is padded to >= 20 ms, so one second
    passes before iteration 50 on any machine (the first remesh is at 100, the end at 400), and
    the run holds once session.pt exists, so the kill always comes mid-run."""
    root, _ = make_scene(tmp_path / "scene", n_views=8, size=48)
    args = ["reconstruct", str(root), "--iterations", "400", "--hull-resolution", "16",
            "--precision", "fp32", "--snapshot-every", "500", "--checkpoint-seconds", "1", "--set", "polish.steps=0"]
    out = tmp_path / "run"
    held = tmp_path / "held"
    p = _gated_reconstruct(args + ["--out", str(out)], held, pad=0.02, hold_when=out / "session.pt")
    _kill_when(p, held.exists, "checkpoint")  # held: the step after the first checkpoint, nothing written since
    it = torch.load(out / "session.pt", weights_only=False)["iteration"]
    assert 0 < it < 100 and int(held.read_text()) == it + 1, (it, held.read_text())  # by wall time: not the remesh at 100
    assert json.loads((out / "config.json").read_text())["iteration"] == it
    rows = np.loadtxt(out / "losses.csv", delimiter=",", skiprows=1, ndmin=2)
    assert rows[-1, 0] == it  # the whole run folder is of that iteration
    r = subprocess.run([sys.executable, "-m", "studio"] + args + ["--out", str(out), "--resume"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"resumed from {out / 'session.pt'} at iteration {it}" in r.stdout
    assert json.loads((out / "config.json").read_text())["iteration"] == 400
