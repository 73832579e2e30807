"""The studio without a browser: GUI callbacks, run control, render threads, exports, server."""

from __future__ import annotations

import json
import math
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("viser")

from studio.nds.config import config_from_dict, preset  # noqa: E402

from studio.nds.session import ReconstructionSession
from studio.nds.shader import load_shader, read_shader_checkpoint  # noqa: E402
from studio.runfolder import RunFolder, RunInfo, mesh_bytes  # noqa: E402
from studio.ui import RenderOptions, Studio, StudioOptions, camera_from_viser  # noqa: E402
from studio.ui.panels.remesh import parse_schedule  # noqa: E402
from studio.ui.demo import sphere_dataset  # noqa: E402
from studio.ui.render_thread import VISER_MAX_DEPTH, ClientRenderer, background_depth  # noqa: E402
from studio.overrides import with_settings


from conftest import FakeClock, holds_for, wait_until  # noqa: E402
from net_utils import free_port  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return sphere_dataset(n_views=8, size=48, holdout=4, root=tmp_path_factory.mktemp("sphere"))


def make_session(ds) -> ReconstructionSession:
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "sphere"})
    cfg = with_settings(cfg, {"init.sphere_subdivisions": 2})
    cfg = with_settings(cfg, {"optim.iterations": 10_000})
    cfg = with_settings(cfg, {"polish.steps": 15, "polish.batch": 2048, "polish.epochs": 0.0})  # a short shader polish (15 steps) whenever training completes
    return ReconstructionSession.from_dataset(ds, cfg, profile=True)


@pytest.fixture
def studio(dataset, tmp_path):
    opts = StudioOptions(autostart=False, eval_every=0, mesh_hz=20.0, gui_hz=20.0, plot_seconds=0.05)
    st = Studio(make_session(dataset), dataset, port=free_port(), options=opts, run_dir=tmp_path / "run").start()
    yield st
    st.stop()
    assert st.errors == [], st.errors  # no studio thread failed behind the test's back


# ------------------------------------------------------------------------------ cameras
def test_camera_from_viser_inverts_viser_poses(dataset):
    cams = dataset.cameras
    for i, pose in enumerate(cams.viser_poses()):
        c = camera_from_viser(pose["wxyz"], pose["position"], pose["fov"], pose["aspect"], cams.width)
        assert (c.width, c.height) == (cams.width, cams.height)
        torch.testing.assert_close(c.R[0], cams.R[i], atol=1e-5, rtol=0)
        torch.testing.assert_close(c.t[0], cams.t[i], atol=1e-4, rtol=0)
        torch.testing.assert_close(c.K[0], cams.K[i], atol=1e-3, rtol=0)


def test_camera_from_viser_long_side_and_aspect():
    c = camera_from_viser([1, 0, 0, 0], [0, 0, 0], math.radians(60), 2.0, 128)
    assert (c.width, c.height) == (128, 64)
    c = camera_from_viser([1, 0, 0, 0], [0, 0, 0], math.radians(60), 0.5, 128)
    assert (c.width, c.height) == (64, 128)
    # vertical fov is kept whatever the size
    assert float(c.fov_y[0]) == pytest.approx(math.radians(60), abs=1e-5)


def test_background_depth_marks_background_far_and_gives_up_beyond_viser_range():
    depth = np.array([[0.0, 2.0], [3.0, 0.0]], np.float32)
    mask = depth > 0
    d = background_depth(depth, mask)
    assert d[0, 1] == 2.0 and d[1, 0] == 3.0
    assert d[0, 0] == pytest.approx(VISER_MAX_DEPTH) and d[1, 1] == pytest.approx(VISER_MAX_DEPTH)
    assert background_depth(depth * 1000, mask) is None  # millimetre scenes: no compositing depth


# ------------------------------------------------------------------------- gui callbacks
def test_gui_weights_and_learning_rates_reach_the_session(studio):
    s = studio.session
    for key, value in (("mask", 3.5), ("shading", 0.25), ("laplacian", 12.0), ("normal", 0.05), ("shading_fraction", 0.4)):
        studio.panels.weights.weights[key].value = value
        assert getattr(s.weights, key) == pytest.approx(value), key
    studio.panels.weights.lr_vertices.value = 5e-4
    studio.panels.weights.lr_shader.value = 2e-3
    assert s.lr_vertices == pytest.approx(5e-4)
    assert all(g["lr"] == pytest.approx(5e-4) for g in s.vertex_optimizer.param_groups)
    assert s.lr_shader == pytest.approx(2e-3) and s.config.optim.lr_shader == pytest.approx(1e-3)
    assert all(g["lr"] == pytest.approx(2e-3) for g in s.shader_optimizer.param_groups)
    # the next step uses the new weights: the total is the weighted sum with them
    studio.runner.step_once()
    h = s.history
    w = s.weights
    total = w.mask * h["mask"][-1] + w.shading * h["shading"][-1] + w.laplacian * h["laplacian"][-1] + w.normal * h["normal"][-1]
    assert h["total"][-1] == pytest.approx(total, rel=1e-4)


def test_a_gui_edit_gets_the_session_lock_while_training_runs(studio):
    s = studio.session
    studio.runner.resume()
    assert wait_until(lambda: s.iteration >= 2)  # the training thread steps, taking the lock each step
    n = s.iteration
    assert s.lock.acquire(timeout=60)  # handed over between two steps: the trainer yields to a waiter
    try:
        at = s.iteration
        assert studio.runner.state == "training" and at >= n
    finally:
        s.lock.release()
    assert wait_until(lambda: s.iteration > at)  # and it goes on after
    studio.runner.pause()


def test_gui_remesh_controls_and_iterations(studio):
    s = studio.session
    studio.panels.remesh.schedule.value = "30, 10 20"
    assert s.state.remesh_at == (10, 20, 30)
    studio.panels.remesh.schedule.value = "10, banana"  # rejected: the schedule stays and the text reverts
    assert s.state.remesh_at == (10, 20, 30)
    assert studio.panels.remesh.schedule.value == "10, 20, 30"
    studio.panels.remesh.edge_factor.value = 0.7
    assert s.state.edge_length_factor == pytest.approx(0.7)
    studio.panels.run.iterations.value = 123
    assert s.state.iterations == 123 and s.config.optim.iterations != 123  # the recipe stays
    with pytest.raises(ValueError, match="-5"):
        parse_schedule("-5")


def test_gui_shows_weights_the_session_changed_itself(studio):
    s = studio.session
    lap = s.weights.laplacian
    assert studio.runner.remesh_now()
    assert s.weights.laplacian == pytest.approx(lap * s.config.remesh.laplacian_factor)
    assert wait_until(lambda: studio.panels.weights.weights["laplacian"].value == pytest.approx(s.weights.laplacian))
    assert wait_until(lambda: studio.panels.weights.lr_vertices.value == pytest.approx(s.lr_vertices))


# ------------------------------------------------------------------------- run control
def test_pause_stops_iterations_and_resume_goes_on(studio):
    s = studio.session
    assert studio.panels.run.button.label == "Start"
    studio.panels.run.button.value = True  # the button's callbacks, as a click
    assert studio.runner.state == "training"
    assert wait_until(lambda: s.iteration >= 3)
    assert studio.panels.run.button.label == "Pause"
    studio.panels.run.button.value = True
    assert studio.runner.state == "paused"
    with s.lock:  # a step in flight has ended; the trainer looks at the state under this lock before each step
        it = s.iteration
    assert holds_for(lambda: s.iteration == it, 0.5), (it, s.iteration)  # so none starts while paused
    assert studio.panels.run.button.label == "Resume"
    studio.runner.resume()
    assert wait_until(lambda: s.iteration > it + 2)
    studio.runner.pause()


def test_training_completes_at_the_iteration_count(studio):
    s = studio.session
    studio.panels.run.iterations.value = 4
    studio.runner.resume()
    assert wait_until(lambda: studio.runner.state == "completed")
    assert s.iteration == 4
    assert s.polished_at == 4 and len(s.polish_history) == 15  # the shader polish ran before "completed"
    assert any("shader polished" in m for m in s.messages)
    studio.runner.resume()  # nothing more to do
    assert studio.runner.state == "completed"
    studio.panels.run.iterations.value = 6
    studio.runner.resume()
    assert wait_until(lambda: studio.runner.state == "completed" and s.iteration == 6)
    assert s.polished_at == 6 and len(s.polish_history) == 30  # polished again on the new mesh


def test_step_once_and_reset_restore_the_initial_mesh(studio):
    s = studio.session
    studio.panels.view.mode.value = "mesh only"  # the mesh node in view: its vertices follow each step
    V0, F0 = s.mesh_world()
    for _ in range(3):
        studio.runner.step_once()
    assert s.iteration == 3 and studio.runner.state == "paused"
    V1, _ = s.mesh_world()
    assert np.abs(V1 - V0).max() > 0
    assert wait_until(lambda: np.allclose(studio.scene.mesh.vertices * studio.scene.scale, V1))  # the browser's copy follows
    studio.runner.reset()
    assert s.iteration == 0
    V2, F2 = s.mesh_world()
    np.testing.assert_allclose(V2, V0, atol=1e-6)
    np.testing.assert_array_equal(F2, F0)
    assert wait_until(lambda: np.allclose(studio.scene.mesh.vertices * studio.scene.scale, V0, atol=1e-6))


def test_a_hidden_mesh_gets_no_vertex_pushes_and_the_newest_mesh_when_shown(studio):
    view, scene = studio.panels.view, studio.scene
    assert view.mode.value == "neural shading" and not scene.mesh_visible  # the rendered image shows the surface
    V0, n0 = scene.mesh.vertices.copy(), len(studio.mesh_pushes)
    for _ in range(3):
        studio.runner.step_once()
    assert wait_until(lambda: studio._seen == studio.runner.published.version)  # the ui thread has handled the steps
    assert len(studio.mesh_pushes) == n0 and np.array_equal(scene.mesh.vertices, V0)  # nothing sent for a hidden node
    V1, _ = studio.session.mesh_world()
    assert np.abs(V1 - V0 * scene.scale).max() > 1e-4
    view.wireframe.value = True  # drawn over the image: shown, with the newest vertices first
    assert scene.mesh_visible and len(studio.mesh_pushes) == n0 + 1
    np.testing.assert_allclose(scene.mesh.vertices * scene.scale, V1, atol=1e-5)


def test_remesh_replaces_the_browser_mesh(studio):
    s = studio.session
    n_faces = len(s.faces)
    studio.panels.remesh.edge_factor.value = 0.5
    studio.panels.remesh.button.value = True
    assert len(s.faces) > n_faces
    assert wait_until(lambda: len(studio.scene.mesh.faces) == len(s.faces)), (len(studio.scene.mesh.faces), studio.errors)
    assert any(p["full"] for p in studio.mesh_pushes)


def test_frustum_highlight_follows_the_sampled_view(studio):
    studio.runner.step_once()
    (v,) = studio.session.last_views
    assert wait_until(lambda: tuple(studio.scene.frusta[v].color) != tuple(studio.scene.frusta[(v + 1) % len(studio.scene.frusta)].color))


# ------------------------------------------------------------------------- panels
def test_plots_timings_and_heldout_metrics(studio):
    for _ in range(3):
        studio.runner.step_once()
    assert wait_until(lambda: len(studio.panels.plots.loss.data[0]) == 3)
    assert "rasterization" in studio.panels.plots.timings.content
    rows = studio.runner.timing_rows()
    it = next(r for r in rows if r["stage"] == "iteration")
    assert it["window_ms"] > 0
    res = studio.runner.evaluate_heldout()
    assert 0 <= res["iou"] <= 1 and math.isfinite(res["psnr"]) and 0 <= res["ssim"] <= 1
    assert wait_until(lambda: len(studio.panels.plots.eval.data[0]) == 1)
    click = type("Event", (), {"client": None})()
    studio._frustum_click_handler("heldout", 1)(click)
    assert "held-out view" in studio.panels.view.compare_text.content
    assert not studio.scene.heldout_frusta[1].visible  # the camera sits in it: its thumbnail would cover the view
    studio._frustum_click_handler("train", 2)(click)
    assert studio.scene.heldout_frusta[1].visible and not studio.scene.frusta[2].visible
    stats = studio.show_comparison("train", 0)
    assert 0 <= stats["iou"] <= 1
    img = studio.panels.view.compare.image
    assert img.shape[1] > 3 * img.shape[0] - 1  # photo | render | error side by side


def test_eval_thread_runs_every_n_iterations(dataset):
    opts = StudioOptions(autostart=True, eval_every=3)
    st = Studio(make_session(dataset), dataset, port=free_port(), options=opts).start()
    try:
        assert wait_until(lambda: len(st.runner.eval_history["iteration"]) >= 2)
    finally:
        st.stop()
    assert st.errors == []


# ------------------------------------------------------------------------- render thread
class FakeCamera:
    def __init__(self, pose):
        self.wxyz = np.asarray(pose["wxyz"])
        self.position = np.asarray(pose["position"])
        self.fov = pose["fov"]
        self.aspect = 1.0
        self._cbs = []

    def on_update(self, fn):
        self._cbs.append(fn)
        return fn

    def move(self, dz: float) -> None:
        self.position = self.position * (1 + dz)
        for fn in self._cbs:
            fn(self)


class FakeScene:
    def __init__(self):
        self.images: list[tuple] = []
        self.lock = threading.Lock()

    clock = staticmethod(time.monotonic)  # the renderer's, where a test gives it a fake one

    def set_background_image(self, image, format="auto", jpeg_quality=None, depth=None):
        with self.lock:
            self.images.append((None if image is None else image.shape, depth is not None, self.clock()))


class FakeClient:
    client_id = 99

    def __init__(self, pose):
        self.camera = FakeCamera(pose)
        self.scene = FakeScene()


def test_render_thread_low_res_while_moving_full_res_when_still(dataset):
    """The thread's decisions read its clock: on a fake one that stands still the camera moves
    for as long as the test says, however slowly the thread gets to it."""
    session = make_session(dataset)
    client = FakeClient(dataset.cameras.viser_poses()[0])
    mode = ["neural shading"]
    clock = FakeClock()
    opts = RenderOptions(moving_resolution=32, still_resolution=96, still_delay=0.2, max_moving_fps=50)
    r = ClientRenderer(client, session.render, lambda: mode[0], lambda: 0, opts, clock=clock)
    try:
        for _ in range(5):  # before the thread looks: it never sees the camera still before the moves
            client.camera.move(0.01)
            clock.advance(0.05)  # 50 ms between camera updates: moving
        r.start()
        assert wait_until(lambda: r.rendered_low >= 1)
        assert r.rendered_full == 0  # no full view while the camera moves
        clock.advance(opts.still_delay)  # no update for still_delay: the camera is still
        r.notify()
        assert wait_until(lambda: r.settled, what="the full-resolution view of the last camera")
        shapes = [im[0] for im in client.scene.images]
        assert (32, 32, 3) in shapes and shapes.count((96, 96, 3)) == r.rendered_full >= 1
        assert shapes[-1] == (96, 96, 3)
        assert all(im[1] for im in client.scene.images)  # depth sent for compositing
        n = r.rendered
        for _ in range(3):  # still camera, unchanged model: nothing more to render, however long
            clock.advance(10.0)
            ticks = r.ticks
            r.notify()
            assert wait_until(lambda: r.ticks > ticks)
        assert r.rendered == n and r.settled
        mode[0] = "mesh only"
        r.notify()
        assert wait_until(lambda: client.scene.images[-1][0] is None)
        assert r.errors == []
    finally:
        r.stop()


def test_still_view_refreshes_keep_to_their_share_of_the_time(dataset):
    # A model that changes all the time (training) and a still camera: the live refreshes of
    # the still view may take at most refresh_duty of the time, however slow a render is. The
    # renderer runs on a fake clock, driven here as its thread would be if woken every 5 ms
    # (the worst case), and renders cost what the test says: the decisions are exact.
    client = FakeClient(dataset.cameras.viser_poses()[0])
    clock = FakeClock(start=0.0)
    client.scene.clock = clock
    version = [0]
    costs = [0.05, 0.2, 0.01, 0.05, 0.3, 0.02, 0.05]

    def render(cam, mode):
        clock.advance(costs[version[0] % len(costs)])  # what this render costs
        version[0] += 1  # training moved on meanwhile
        H, W = cam.height, cam.width
        return {"image": np.zeros((H, W, 3)), "depth": np.ones((H, W)), "mask": np.ones((H, W), bool)}

    duty, dt = 0.25, 0.005
    opts = RenderOptions(still_resolution=16, still_delay=0.0, refresh_seconds=0.01, refresh_duty=duty)
    r = ClientRenderer(client, render, lambda: "neural shading", lambda: version[0], opts, clock=clock)  # not started: driven here
    while r.rendered_full < 12:
        r.tick()
        clock.advance(dt)
    assert r.errors == [] and r.rendered == r.rendered_full == 12
    sent = [im[2] for im in client.scene.images]
    took = r.render_seconds
    assert took == pytest.approx([costs[i % len(costs)] for i in range(12)])
    for i in range(1, len(sent)):
        # between two sends: the wait after render i-1, then render i itself; and not later than
        # the first look after that wait
        gap = max(opts.refresh_seconds, took[i - 1] * (1 / duty - 1))
        assert gap + took[i] - 1e-9 <= sent[i] - sent[i - 1] <= gap + took[i] + dt + 1e-9, (i, sent, took)


def test_studio_snapshot_does_not_wait_for_training(studio):
    s = studio.session
    with studio.runner.render_snapshot():
        pass
    studio.runner.resume()
    assert wait_until(lambda: s.iteration > 2)
    held, release = threading.Event(), threading.Event()

    def long_step():  # another thread holds the session lock, as a long step would
        with s.lock:
            held.set()
            release.wait(120)

    got: list = []

    def snapshot():
        with studio.runner.render_snapshot() as snap:
            got.append(snap)

    holder, taker = threading.Thread(target=long_step), threading.Thread(target=snapshot)
    holder.start()
    try:
        assert held.wait(60)
        taker.start()
        # the snapshot comes while the lock is still held: it never waits for the step
        assert wait_until(lambda: got, what="a render snapshot while a step holds the session lock")
    finally:
        release.set()
        holder.join(60)
        if taker.ident is not None:
            taker.join(60)
    assert got[0] is not None
    studio.runner.pause()


class WatchedCondition(threading.Condition):
    """A condition that says when a thread waits on it (``waiting``)."""

    def __init__(self) -> None:
        super().__init__()
        self.waiting = threading.Event()

    def wait(self, timeout=None):
        self.waiting.set()
        try:
            return super().wait(timeout)
        finally:
            self.waiting.clear()


def test_priority_render_holds_training_back(studio, dataset):
    s, runner = studio.session, studio.runner
    studio.options.priority_wait = 60.0  # longer than the test looks: the hold is the render's, not a timeout's
    runner._priority_cv = cv = WatchedCondition()  # the training thread waits on it before each step
    runner.resume()
    assert wait_until(lambda: s.iteration > 1)
    with cv:
        runner._priority_renders += 1  # a still view is being rendered
    try:
        assert wait_until(cv.waiting.is_set, what="the training thread holding back for the still view")
        with s.lock:  # (it holds no lock while it waits)
            it = s.iteration
        assert holds_for(lambda: s.iteration == it and cv.waiting.is_set(), 0.5), (it, s.iteration)
    finally:
        with cv:
            runner._priority_renders -= 1
            cv.notify_all()
    assert wait_until(lambda: s.iteration > it)
    pose = dataset.cameras.viser_poses()[0]
    cam = camera_from_viser(pose["wxyz"], pose["position"], pose["fov"], 1.0, 32)
    assert studio.render_view(cam, "shaded", priority=True)["image"].shape == (32, 32, 3)
    assert runner._priority_renders == 0
    runner.pause()


def test_snapshot_pool_never_overwrites_a_shader_in_use(studio):
    with studio.runner.render_snapshot() as held:
        frozen = [p.detach().clone() for p in held.shader.parameters()]
        for _ in range(3):
            studio.runner.step_once()
            with studio.runner.render_snapshot() as newer:  # paused: a current snapshot at once
                assert newer.shader is not held.shader
        for a, b in zip(frozen, held.shader.parameters()):
            torch.testing.assert_close(a, b)  # untouched while in use
    # the newest snapshot equals the session's shader and shades like it; the pool stays small
    with studio.runner.render_snapshot() as snap:
        for a, b in zip(snap.shader.parameters(), studio.session.shader.parameters()):
            torch.testing.assert_close(a, b.detach())
        x = torch.rand(1500, 3)
        n = torch.nn.functional.normalize(torch.randn(1500, 3), dim=-1)
        with torch.no_grad():
            torch.testing.assert_close(snap.shader(x, n, -n), studio.session.shader(x, n, -n))
    assert len(studio.runner._model_pool) <= 3


# ------------------------------------------------------------------------- export and server
def test_mesh_bytes_round_trip():
    import io

    import trimesh

    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    for fmt in ("ply", "obj", "glb"):
        m = trimesh.load(io.BytesIO(mesh_bytes(V, F, fmt)), file_type=fmt, force="mesh", process=False)
        assert len(m.faces) == 4 and np.allclose(sorted(map(tuple, m.vertices)), sorted(map(tuple, V))), fmt


def test_save_run_writes_a_loadable_run_folder(studio, tmp_path):
    import trimesh

    studio.runner.step_once()
    out = RunFolder(tmp_path / "run").write_mesh_run(studio.session, RunInfo("/data/sphere", holdout=4))
    V, F = studio.session.mesh_world()
    m = trimesh.load(out / "mesh.ply", process=False)
    np.testing.assert_allclose(m.vertices, V, atol=1e-5)  # world units
    shader = load_shader(out / "shader.pt")
    extra = read_shader_checkpoint(out / "shader.pt")["extra"]
    norm = studio.session.norm
    assert extra["normalization"]["scale"] == pytest.approx(norm.scale)
    np.testing.assert_allclose(extra["normalization"]["center"], norm.center.numpy(), atol=1e-6)
    assert extra["iteration"] == 1
    for a, b in zip(shader.state_dict().values(), studio.session.shader.state_dict().values()):
        torch.testing.assert_close(a, b.cpu())
    cfg_dict = json.loads((out / "config.json").read_text())
    assert cfg_dict["run"]["data"].endswith("sphere") and cfg_dict["run"]["holdout"] == 4 and cfg_dict["iteration"] == 1
    cfg = config_from_dict(cfg_dict["recon"])
    assert cfg.remesh.iterations == studio.session.config.remesh.iterations  # the recipe
    # the GUI's button writes the same layout into the folder typed in the run folder field,
    # resolved inside the runs root (the fixture's run_dir is tmp_path / "run")
    assert studio.runs_root == tmp_path.resolve()
    studio.panels.export.run_dir.value = "run2"
    studio.panels.export.save.value = True
    assert (tmp_path / "run2" / "shader.pt").is_file() and (tmp_path / "run2" / "mesh.ply").is_file()
    for outside in ("../escaped", "/tmp/studio-escaped-run"):
        studio.panels.export.run_dir.value = outside
        studio.panels.export.save.value = True
    assert len(studio.save_errors) == 2 and "outside" in studio.save_errors[0]
    assert not (tmp_path.parent / "escaped").exists() and not Path("/tmp/studio-escaped-run").exists()


def test_headless_server_starts_and_stops(dataset):
    port = free_port()
    st = Studio(make_session(dataset), dataset, port=port, options=StudioOptions(autostart=False)).start()
    try:
        assert st.port == port
        with urllib.request.urlopen(st.url, timeout=10) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read(2000).lower()
    finally:
        st.stop()
    assert len(st.threads) == 3 and not any(t.is_alive() for t in st.threads)
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=2)


def test_render_view_matches_the_dataset_camera(dataset):
    """The novel-view path renders a training camera like the session's own renderer would."""
    session = make_session(dataset)
    st = Studio(session, dataset, port=free_port(), options=StudioOptions(autostart=False))
    pose = dataset.cameras.viser_poses()[2]
    cam = camera_from_viser(pose["wxyz"], pose["position"], pose["fov"], pose["aspect"], dataset.width)
    a = st.render_view(cam, "mask")
    b = session.render(dataset.cameras[2], "mask")
    assert (a["mask"] != b["mask"]).mean() < 0.01
    assert a["mask"].mean() > 0.05


def test_dataset_upload_is_checked_extracted_and_validated(studio, tmp_path):
    import io
    import zipfile

    from scene_utils import make_scene
    from studio.data import load_dataset
    from studio.ui.upload import UploadError

    root, _ = make_scene(tmp_path / "scene", n_views=6, size=32)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for p in sorted(root.rglob("*")):
            if p.is_file() and p.suffix in (".png", ".txt"):
                z.write(p, Path("scene") / p.relative_to(root))
    out = studio.accept_upload("scene.zip", buf.getvalue())
    assert studio.uploads_root.resolve() in out.parents
    assert len(load_dataset(out)) == 6
    # an archive of harmless files that is no dataset is removed again
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("notes.txt", "hello")
    before = set(studio.uploads_root.iterdir())
    with pytest.raises(UploadError, match="not a usable dataset"):
        studio.accept_upload("notes.zip", buf.getvalue())
    assert set(studio.uploads_root.iterdir()) == before
    with pytest.raises(UploadError, match="escapes"):
        bad = io.BytesIO()
        with zipfile.ZipFile(bad, "w") as z:
            z.writestr("../../evil.png", b"\x89PNG\r\n\x1a\n")
        studio.accept_upload("evil.zip", bad.getvalue())


def test_a_run_saved_in_the_studio_is_evaluated_and_resumed_by_the_cli(studio, dataset, tmp_path):
    import torch

    from studio.cli import Evaluate, run_command

    for _ in range(3):
        studio.runner.step_once()
    from scene_utils import make_scene

    out = studio.save_run(tmp_path / "saved")
    data, _ = make_scene(tmp_path / "scene", n_views=4, size=32)  # any dataset on disk will do
    assert run_command(Evaluate(run_dir=out, data=data)) == 0
    assert "iou" in json.loads((out / "metrics.json").read_text())
    state = torch.load(out / "session.pt", weights_only=False)
    assert state["iteration"] == studio.session.iteration


def test_resume_button_restores_a_saved_session(studio, tmp_path):
    for _ in range(4):
        studio.runner.step_once()
    studio.save_run(tmp_path / "ckpt")
    V_saved = studio.session.vertices.clone()
    for _ in range(3):
        studio.runner.step_once()
    assert studio.session.iteration == 7
    assert studio.resume_from("ckpt") == 4
    assert torch.equal(studio.session.vertices, V_saved)
    with pytest.raises(Exception, match="outside"):
        studio.resume_from("../../etc")


def test_render_budget_bounds_the_duty_of_all_threads():
    """Four clients rendering as fast as the shared budget lets them spend at most duty x time
    (plus one burst and one reservation each), in turn. On a fake clock, the clients' threads
    as events (a poll, or a render's end), so the schedule is the same on every machine."""
    import heapq

    from studio.ui import RenderBudget

    clock = FakeClock(start=0.0)
    duty, burst, estimate = 0.25, 0.05, 0.01
    budget = RenderBudget(duty=duty, burst=burst, clock=clock)
    cost = [0.01, 0.01, 0.015, 0.008]  # what the renders really take: settle() charges that
    renders = [0] * 4
    events = [(0.0, k, "poll") for k in range(4)]
    horizon = 20.0
    while events[0][0] <= horizon:
        t, k, what = heapq.heappop(events)
        clock.set(t)
        if what == "poll":
            wait = budget.acquire(estimate, k)
            if wait > 0:  # the clients poll at different rates
                heapq.heappush(events, (t + min(wait, 0.02 * (k + 1)), k, "poll"))
            else:
                heapq.heappush(events, (t + cost[k], k, "done"))
        else:
            budget.settle(estimate, cost[k])
            renders[k] += 1
            heapq.heappush(events, (t, k, "poll"))
            # at any moment: at most duty of the time so far, plus the burst and one render per client
            assert budget.spent <= duty * t + burst + 4 * max(cost), (t, budget.spent)
    assert budget.spent >= 0.95 * duty * horizon, budget.spent  # and it does let them render: the whole share
    assert min(renders) >= 0.6 * max(renders), renders  # in turn: the slow pollers are not starved
    with pytest.raises(ValueError):
        RenderBudget(duty=0.0)


def test_loss_plot_labels_its_log_axis_by_decade(studio):
    from studio.ui.panels.plots import log_ticks

    assert log_ticks(3e-5, 0.8) == ((1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0), ("1e-05", "0.0001", "0.001", "0.01", "0.1", "1"))
    assert log_ticks(0.02, 0.03) == ((0.01, 0.1), ("0.01", "0.1"))
    for _ in range(4):
        studio.runner.step_once()
    studio.panels.plots.refresh_slow()
    y_axis = studio.panels.plots.loss.axes[1]
    labels = list(y_axis["values"])
    assert len(labels) >= 2 and "0" not in labels, labels  # uPlot's own labels rounded small decades to "0"
    assert all(float(v) > 0 for v in labels)


def test_a_port_probe_logs_one_line_not_a_traceback(studio, capfd):
    import logging
    import socket

    from studio.ui.server import _HANDSHAKE_FILTER

    # the filter itself, on the record websockets writes for a failed handshake
    try:
        raise EOFError("connection closed while reading HTTP request line")
    except EOFError:
        import sys

        rec = logging.LogRecord("websockets.server", logging.ERROR, __file__, 1, "opening handshake failed", (), sys.exc_info())
    assert _HANDSHAKE_FILTER.filter(rec) and rec.exc_info is None and rec.levelno == logging.INFO
    assert "\n" not in logging.Formatter().format(rec) and "EOFError" in rec.getMessage()
    # and a real probe of the port: connect and hang up, a few times
    for _ in range(3):
        with socket.create_connection(("127.0.0.1", studio.port), timeout=5):
            pass
    time.sleep(0.5)  # an interval for the server to log what it logs (nothing waits on it)
    err = capfd.readouterr().err
    assert "Traceback" not in err, err
