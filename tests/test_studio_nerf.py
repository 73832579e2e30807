"""The NeRF baseline in the studio: the runner drives a ``NerfSession`` (run state, a mesh
extracted on its schedule and on request rather than per step, render snapshots, reset, run
folders), the browser view shows its panels and loss terms, ``python app.py RUN_DIR`` opens a
NeRF run folder, and ``RUN_A --compare RUN_B`` renders two runs side by side (refusing runs of
other data)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from net_utils import free_port, wait_until
from scene_utils import make_scene
from studio.data import load_dataset
from studio.recipe import build_nerf_config
from studio.runfolder import RunError, RunInfo
from studio.ui.runner import Runner, RunnerOptions
from studio.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
# a field sized to a 32 x 32 scene (the presets are sized to 256-400 px captures), as tests/test_nerf_cli.py
SMALL = ("optim.rays=1024", "optim.min_rays=256", "occupancy.resolution=48", "grid.levels=8", "grid.finest_resolution=128")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    data, _ = make_scene(tmp_path_factory.mktemp("studio_nerf") / "scene", n_views=8, size=32)
    return data, load_dataset(data, holdout=4)


def nerf_session(ds, iterations: int = 40, profile: bool = False):
    from studio.nerf import NerfSession

    return NerfSession.from_dataset(ds, build_nerf_config("fast", iterations, SMALL), profile=profile)


@pytest.fixture(scope="module")
def runs(scene, tmp_path_factory):
    """A NeRF run folder (40 iterations) and a mesh run folder (12) of the same scene."""
    from studio.cli import main
    from studio.nerf import save_nerf_run

    data, ds = scene
    tmp = tmp_path_factory.mktemp("runs")
    s = nerf_session(ds)
    Trainer(s).run()
    nerf_dir = save_nerf_run(s, tmp / "nerf_run", RunInfo(str(data.resolve()), holdout=4))
    mesh_dir = tmp / "mesh_run"
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", str(data), "--out", str(mesh_dir), "--preset", "fast", "--iterations", "12",
              "--holdout", "4", "--init", "sphere", "--set", "init.sphere_subdivisions=2", "polish.steps=5",
              "polish.epochs=0"])
    assert e.value.code == 0
    return nerf_dir, mesh_dir


# ------------------------------------------------------------------------------ the runner
def test_the_runner_drives_a_nerf_session(scene, tmp_path):
    from studio.nerf.run import is_nerf_run

    data, ds = scene
    session = nerf_session(ds, profile=True)
    initial = {k: v.clone() for k, v in session.field.state_dict().items()}
    runner = Runner(session, ds, RunnerOptions(autostart=False, eval_every=0, mesh_every=20, checkpoint_seconds=0.0),
                    RunInfo(str(data), holdout=4), autosave_dir=tmp_path / "auto").start()
    try:
        assert runner.method.name == "nerf" and runner.state == "paused"
        pub = runner.published
        assert pub.iteration == 0 and len(pub.faces) == 0  # an untrained field: nothing to extract
        runner.step_once()
        assert session.iteration == 1 and runner.published.version == pub.version  # no marching cubes per step
        assert runner.remesh_now() is False
        runner.set_lr(lr=5e-3, lr_final=1e-4)
        runner.set_weight("opacity", 2.0)
        assert (session.state.lr, session.state.lr_final, session.state.loss.opacity) == (5e-3, 1e-4, 2.0)
        with pytest.raises(ValueError, match="weights"):
            runner.set_weight("laplacian", 1.0)
        assert runner.resume() and wait_until(lambda: runner.state == "completed", timeout=60)
        pub = runner.published
        assert session.iteration == 40 and pub.iteration == 40 and len(pub.faces) > 50
        assert pub.version == 3  # iteration 20 and the last: the mesh follows its schedule, not the frames
        mc = [r for r in session.profiler.rows() if r["stage"] == "marching cubes"]
        assert mc and mc[0]["count"] == 2
        assert pub.vertices.dtype == np.float32 and np.abs(pub.vertices).max() < 1.0  # world units of the scene
        # autosaved at completion through the NeRF saver, with the mesh just extracted
        cfg = json.loads((tmp_path / "auto" / "config.json").read_text())
        assert is_nerf_run(tmp_path / "auto") and cfg["iteration"] == 40 and cfg["run"]["holdout"] == 4
        # renders from a pooled snapshot: RenderSnapshot's contract, any size
        out = runner.render_view(ds.cameras[0], "shaded")
        assert out["image"].shape == (32, 32, 3) and out["mask"].shape == (32, 32) and out["depth"].shape == (32, 32)
        assert out["mask"].any() and out["image"].dtype == np.float32
        for mode in ("normals", "mask"):
            assert runner.render_view(ds.cameras[1], mode)["image"].shape == (32, 32, 3)
        # paused: steps publish nothing until a mesh is asked for (extracted in the training thread)
        runner.set_iterations(45)
        assert runner.state == "paused"
        runner.step_once()
        runner.step_once()
        assert runner.published.iteration == 40
        runner.request_mesh()
        assert wait_until(lambda: runner.published.iteration == 42, timeout=30)
        saved = runner.save_run(tmp_path / "saved")
        assert (saved / "field.pt").is_file() and json.loads((saved / "config.json").read_text())["iteration"] == 42
        # reset: the field as the runner got it, iteration 0, no mesh
        runner.reset()
        assert session.iteration == 0 and runner.resets == 1 and len(runner.published.faces) == 0
        for k, v in session.field.state_dict().items():
            torch.testing.assert_close(v, initial[k])
        assert all(len(v) == 0 for v in session.history.values())
        assert runner.errors == []
    finally:
        runner.stop()
    assert not any(t.is_alive() for t in runner.threads)


def test_the_studio_shows_a_nerf_session_with_its_own_panels(scene, tmp_path):
    pytest.importorskip("viser")
    from studio.nerf import NERF_LOSS_TERMS
    from studio.ui import Studio, StudioOptions

    data, ds = scene
    opts = StudioOptions(autostart=False, eval_every=0, mesh_every=5, gui_hz=20.0, plot_seconds=0.05)
    st = Studio(nerf_session(ds, iterations=10), ds, port=free_port(), options=opts, run_dir=tmp_path / "run").start()
    try:
        p = st.panels
        assert hasattr(p, "nerf") and not hasattr(p, "weights") and not hasattr(p, "remesh")
        assert p.plots.terms == NERF_LOSS_TERMS and p.export.download_shader is None
        assert p.run.reset.label == "Reset to the initial field"
        p.nerf.lr.value = 3e-3  # a GUI edit reaches the session
        assert st.session.state.lr == pytest.approx(3e-3)
        p.run.button.value = True  # "Start", as a click
        assert wait_until(lambda: st.runner.state == "completed", timeout=60)
        assert wait_until(lambda: st._pushed[0] == st.runner.published.version, timeout=10)  # the mesh reached the scene
        assert st.runner.published.iteration == 10 and len(st.runner.published.faces) > 0
        p.plots.refresh_slow()
        p.nerf.refresh()
        assert "iteration 10" in p.nerf.info.content
        assert st.render_view(ds.cameras[2], "shaded")["image"].shape == (32, 32, 3)
    finally:
        st.stop()
    assert st.errors == [], st.errors


# ------------------------------------------------------------------------------ run folders, compare
def test_a_nerf_run_folder_opens_for_inspection(runs):
    from studio.nerf import NerfSession
    from studio.runfolder import load_run
    from studio.ui.inspect import inspect_method, open_run

    nerf_dir, _ = runs
    session, ds, info = open_run(nerf_dir)
    assert isinstance(session, NerfSession) and session.iteration == 40 and info.holdout == 4 and len(ds.heldout) == 2
    method = inspect_method(session, nerf_dir)
    V, F = method.mesh_world()  # mesh.ply as it was saved: no marching cubes on opening
    run = load_run(nerf_dir, need_shader=False)
    assert np.array_equal(F, run.faces) and np.allclose(V, run.vertices)
    out = method.snapshot(method.module()).render(ds.heldout.cameras[0], "shaded")
    assert out["mask"].any()


def test_compare_renders_both_runs_split_in_one_view(runs, scene, tmp_path):
    pytest.importorskip("viser")
    from studio.ui import Studio, StudioOptions
    from studio.ui.compare import crop_camera, open_comparison
    from studio.ui.inspect import inspect_method, open_run

    nerf_dir, mesh_dir = runs
    session, ds, info = open_run(nerf_dir)
    compare = open_comparison(nerf_dir, info, "nerf", mesh_dir)
    assert compare.label_a == "nerf · nerf_run" and compare.label_b == "mesh · mesh_run" and compare.warnings == []
    opts = StudioOptions(autostart=False, eval_every=0, eval_resolution=32)
    st = Studio(session, ds, port=free_port(), options=opts, info=info, run_dir=nerf_dir, training=False,
                method=inspect_method(session, nerf_dir), compare=compare).start()
    try:
        cam = ds.cameras[1]
        out = st.render_view(cam, "shaded")
        assert out["image"].shape == (32, 32, 3) and out["depth"].shape == (32, 32)
        with st.runner.render_snapshot() as snap:
            left = snap.render(crop_camera(cam, 0, 16), "shaded")
        right = compare.snap_b.render(crop_camera(cam, 16, 32), "shaded")
        rows = slice(20, 32)  # below the labels
        np.testing.assert_allclose(out["image"][rows, :16], left["image"][rows], atol=1 / 255)
        np.testing.assert_allclose(out["image"][rows, 17:], right["image"][rows, 1:], atol=1 / 255)
        np.testing.assert_array_equal(out["depth"], np.concatenate([left["depth"], right["depth"]], 1))
        panel = st.panels.compare
        panel.thread.join(timeout=60)
        assert panel.errors == [] and all(0.0 <= panel.scores[k]["iou"] <= 1.0 for k in "AB")
        assert "IoU" in panel.text.content and "mesh · mesh_run" in panel.text.content
        st.panels.run.refresh()
        assert st.panels.run.status.content.startswith("**inspecting a run** · iteration **40**")  # not "paused · 0 it/s"
    finally:
        st.stop()
    assert st.errors == [], st.errors


def test_compare_refuses_runs_of_other_data_and_warns_on_a_moved_copy(runs, scene, tmp_path):
    from studio.ui.compare import open_comparison
    from studio.ui.inspect import open_run

    nerf_dir, mesh_dir = runs
    data, _ = scene
    _, _, info = open_run(nerf_dir)

    def run_on(data_dir: Path, name: str) -> Path:
        d = tmp_path / name
        shutil.copytree(mesh_dir, d)
        cfg = json.loads((d / "config.json").read_text())
        cfg["run"]["data"] = str(data_dir)
        (d / "config.json").write_text(json.dumps(cfg))
        return d

    shutil.copytree(data, tmp_path / "copy")  # the same views in another folder
    moved = open_comparison(nerf_dir, info, "nerf", run_on(tmp_path / "copy", "moved"))
    assert any("same cameras" in w for w in moved.warnings)
    other, _ = make_scene(tmp_path / "other", n_views=6, size=32)
    bad = run_on(other, "other_run")
    with pytest.raises(RunError, match="not the same data") as e:
        open_comparison(nerf_dir, info, "nerf", bad)
    assert str(bad / "config.json") in str(e.value)
    with pytest.raises(RunError, match="is not there"):
        open_comparison(nerf_dir, info, "nerf", run_on(tmp_path / "gone", "gone_run"))
    # the app says it in one line and exit code 2
    r = subprocess.run([sys.executable, "app.py", str(nerf_dir), "--compare", str(bad), "--port", str(free_port())],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    err = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert r.returncode == 2 and len(err) == 1 and "not the same data" in err[0], r.stderr


def test_app_serves_a_nerf_run_compared_with_a_mesh_run(runs):
    nerf_dir, mesh_dir = runs
    port = free_port()
    proc = subprocess.Popen([sys.executable, "app.py", str(nerf_dir), "--compare", str(mesh_dir), "--port", str(port)],
                            cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end and not any(x.startswith("studio running at") for x in lines):
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            lines.append(line)
        text = "".join(lines)
        assert f"{nerf_dir}: run at iteration 40" in text and "(nerf)" in text, text
        assert "left A = nerf · nerf_run, right B = mesh · mesh_run" in text, text
        with urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=10) as resp:
            assert resp.status == 200
    finally:
        proc.terminate()
        proc.wait(timeout=30)
