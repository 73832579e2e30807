"""The studio's training runner without a browser (no viser): run state, publication and the
threading contract under GUI callbacks racing the training thread; and run folders from the
CLI and the studio opened for inspection (``python app.py RUN_DIR``)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
import torch

from conftest import FakeClock, wait_until
from net_utils import free_port
from studio.nds.config import preset
from studio.nds.session import ReconstructionSession
from studio.runfolder import RunInfo
from studio.ui.demo import sphere_dataset
from studio.ui.runner import Runner, RunnerOptions
from studio.overrides import with_settings

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return sphere_dataset(n_views=8, size=40, holdout=4, root=tmp_path_factory.mktemp("sphere"))


def make_session(ds, iterations: int = 10_000) -> ReconstructionSession:
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "sphere"})
    cfg = with_settings(cfg, {"init.sphere_subdivisions": 2})
    cfg = with_settings(cfg, {"optim.iterations": iterations})
    cfg = with_settings(cfg, {"remesh.iterations": (15, 40)})
    cfg = with_settings(cfg, {"polish.steps": 5, "polish.batch": 1024, "polish.epochs": 0.0})
    return ReconstructionSession.from_dataset(ds, cfg, profile=True)


def check_consistent(runner: Runner) -> None:
    """What must hold between any two operations, whatever interleaving produced the state."""
    s = runner.session
    with s.lock:
        n = s.iteration
        assert all(len(v) == n for v in s.history.values()), {k: len(v) for k, v in s.history.items()}
        assert s.history["iteration"] == list(range(1, n + 1))
        assert s.offsets.shape == s.base_vertices.shape
        assert int(s.faces.max()) < s.base_vertices.shape[0]
        assert runner.state in ("training", "paused", "completed")
    pub = runner.published
    assert pub.iteration <= s.iteration or runner.resets  # never from the future
    assert pub.vertices.shape[1] == 3 and pub.faces.shape[1] == 3 and int(pub.faces.max()) < len(pub.vertices)


def test_runner_state_machine(dataset):
    runner = Runner(make_session(dataset, iterations=6), dataset, RunnerOptions(autostart=False, eval_every=0)).start()
    try:
        assert runner.state == "paused" and not runner.started
        runner.step_once()
        assert runner.session.iteration == 1 and runner.published.iteration == 1
        v = runner.published.version
        assert runner.resume() and runner.state == "training" and runner.started
        assert wait_until(lambda: runner.state == "completed", timeout=60)
        assert runner.session.iteration == 6 and not runner.session.polish_pending  # polished, then done
        assert runner.wait_published(v, timeout=5).version > v
        assert not runner.resume() and runner.state == "completed"  # nothing left to do
        runner.set_iterations(8)
        assert runner.state == "paused"  # more to do: it may be resumed
        runner.reset()
        assert runner.session.iteration == 0 and runner.published.iteration == 0 and runner.resets == 1
        assert runner.errors == []
    finally:
        runner.stop()
    assert not any(t.is_alive() for t in runner.threads)


def test_gui_callbacks_racing_the_training_thread(dataset):
    """Four "GUI" threads hammer pause / resume / step / reset / settings while training runs
    (remeshes included): no thread fails, every intermediate state is consistent, and the
    runner trains on afterwards."""
    session = make_session(dataset)
    session.set_schedule(iterations=60)
    runner = Runner(session, dataset, RunnerOptions(autostart=True, eval_every=7, eval_resolution=32, mesh_hz=50.0)).start()
    failures: list[str] = []
    ops = {
        "pause": runner.pause, "resume": runner.resume, "toggle": runner.toggle, "step": runner.step_once,
        "reset": runner.reset, "remesh": runner.remesh_now,
        "weight": lambda: runner.set_weight("laplacian", random.uniform(1, 40)),
        "lr": lambda: runner.set_lr(vertices=random.uniform(1e-4, 2e-3), shader=random.uniform(1e-4, 2e-3)),
        "schedule": lambda: runner.set_remesh(schedule=(random.randint(5, 30), 45)),
        "iterations": lambda: runner.set_iterations(random.randint(40, 80)),
        "check": lambda: check_consistent(runner),
        "snapshot": lambda: runner.render_view(dataset.cameras[0], "mask"),
    }
    names = list(ops)
    weights = [3, 3, 2, 2, 1, 1, 2, 2, 1, 1, 4, 2]

    def gui(seed: int) -> None:
        rng = random.Random(seed)
        for _ in range(40):
            name = rng.choices(names, weights)[0]
            try:
                ops[name]()
            except Exception as e:  # noqa: BLE001 - collected and reported by the assertion
                failures.append(f"{name}: {type(e).__name__}: {e}")
            time.sleep(rng.uniform(0, 0.01))

    threads = [threading.Thread(target=gui, args=(k,)) for k in range(4)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=240)
        assert not any(t.is_alive() for t in threads)
        assert failures == [] and runner.errors == [], (failures, runner.errors)
        check_consistent(runner)
        # still alive: training goes on to the end from wherever the race left it
        runner.set_iterations(session.iteration + 5)
        assert runner.resume()
        assert wait_until(lambda: runner.state == "completed", timeout=120)
        check_consistent(runner)
        assert runner.errors == []
        print(f"measured: {session.iteration} iterations, {runner.resets} resets, {session.remesh_count} remeshes "
              f"after the race")
    finally:
        runner.stop()


# ------------------------------------------------------------------ run folders, inspected
def _wait_for_line(proc: subprocess.Popen, prefix: str, timeout: float) -> str:
    lines: list[str] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no {prefix!r} line; output:\n{''.join(lines)}")


def _inspect_in_app(run_dir: Path) -> str:
    """``python app.py RUN_DIR`` serves the run without training: the page loads, the run's
    iteration is reported, and it still holds after a while (nothing trains)."""
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "app.py", str(run_dir), "--port", str(port)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        head = _wait_for_line(proc, f"{run_dir}: run at iteration", timeout=120)
        url = _wait_for_line(proc, "studio running at", timeout=60).split()[-4]
        assert url == f"http://127.0.0.1:{port}"
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200
        return head
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "kill"])
def test_training_studio_stops_cleanly_on_ctrl_c_and_on_kill_also_as_a_background_job(tmp_path, sig):
    """SIGINT and SIGTERM end a training studio through its own stop (threads joined, servers
    closed, exit status 0) within seconds, also when it inherited SIGINT ignored."""
    from scene_utils import make_scene

    data, _ = make_scene(tmp_path / "scene", n_views=6, size=32)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    app = [sys.executable, "app.py", str(data), "--preset", "fast", "--holdout", "0", "--port", str(free_port()),
           "--run-dir", str(tmp_path / "run"), "--set", "init.kind=sphere", "init.sphere_subdivisions=2"]
    # SIGINT ignored, as a shell leaves it for a job it starts in the background (`app.py ... &`)
    proc = subprocess.Popen(["sh", "-c", 'trap "" INT; exec "$@"', "sh", *app], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for_line(proc, "studio running at", timeout=120)
        proc.send_signal(sig)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, rest
    assert "Traceback" not in rest, rest


def test_app_inspects_run_folders_written_by_the_cli_and_by_the_studio(tmp_path):
    from scene_utils import make_scene
    from studio.cli import main
    from studio.data import load_dataset
    from studio.ui.inspect import open_run

    data, _ = make_scene(tmp_path / "scene", n_views=8, size=40)
    dataset = load_dataset(data, holdout=4)
    cli_run = tmp_path / "cli_run"
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", str(data), "--out", str(cli_run), "--preset", "fast", "--iterations", "12",
              "--holdout", "4", "--init", "sphere", "--set", "init.sphere_subdivisions=2"])
    assert e.value.code == 0
    # the studio's "Save run" writes through the same writer (the runner's save_run)
    session = make_session(dataset, iterations=9)
    runner = Runner(session, dataset, RunnerOptions(autostart=False, eval_every=0),
                    RunInfo(str(data), holdout=4, device="cpu"))
    for _ in range(9):
        runner.step_once()
    studio_run = runner.save_run(tmp_path / "studio_run")
    for run_dir, its in ((cli_run, 12), (studio_run, 9)):
        cfg = json.loads((run_dir / "config.json").read_text())
        assert cfg["run"]["holdout"] == 4 and cfg["iteration"] == its and "recon" in cfg
        s, ds, info = open_run(run_dir)
        assert s.iteration == its and not s.polish_pending and ds.heldout is not None and len(ds.heldout) == 2
        assert info.holdout == 4
        saved = torch.load(run_dir / "session.pt", weights_only=False)
        torch.testing.assert_close(s.vertices, saved["base_vertices"] + saved["offsets"])
        assert _inspect_in_app(run_dir).startswith(f"{run_dir}: run at iteration {its}")


def test_the_runner_checkpoints_the_run_while_it_trains(dataset, tmp_path):
    """After each remesh, by wall time, and at completion, atomically, as ``reconstruct`` does."""
    from studio.runfolder import load_run, load_session_state

    session = make_session(dataset, iterations=30)
    session.set_schedule(remesh_at=(15,))
    out = tmp_path / "autosave"
    runner = Runner(session, dataset, RunnerOptions(autostart=False, eval_every=0, checkpoint_seconds=0.0),
                    RunInfo(str(dataset.root)), autosave_dir=out).start()
    try:
        runner.set_iterations(16)
        assert runner.resume()
        assert wait_until(lambda: (out / "session.pt").is_file(), timeout=60)
        assert load_session_state(out)["iteration"] == 16  # the step that remeshed (iteration 15 -> 16)
        assert wait_until(lambda: runner.state == "completed", timeout=60)
        runner.options.checkpoint_seconds = 0.2  # now by time as well
        runner.set_iterations(30)
        assert runner.resume()
        assert wait_until(lambda: runner.state == "completed", timeout=60)
        assert load_session_state(out)["iteration"] == 30 and load_run(out).config["iteration"] == 30
        assert not list(out.glob(".*.tmp"))  # no half-written file left behind
        assert runner.errors == []
    finally:
        runner.stop()


class _TimeOn:
    """The ``time`` module with ``monotonic`` read from ``clock`` (everything else the real one)."""

    def __init__(self, clock) -> None:
        self.monotonic = clock

    def __getattr__(self, name):
        return getattr(time, name)


def test_held_out_evaluations_take_at_most_their_share_of_the_time(dataset, monkeypatch):
    """``eval_duty``: after an evaluation of ``d`` seconds the next starts ``d / eval_duty`` after
    it began at the earliest, however small ``eval_every``; the score at the last iteration
    still comes. On a fake clock that moves 10 ms a step and 50 ms an evaluation (standing still
    for the steps that run beside it), so how many evaluations the duty allows does not depend
    on the machine's speed."""
    import studio.ui.runner as runner_module
    from studio.ui.runstats import DutyCycle

    clock = FakeClock(start=0.0)
    spans: list[tuple[float, float]] = []
    scores = runner_module.mean_scores
    evaluating = threading.Event()

    def timed_scores(snap, views):
        evaluating.set()
        t0 = clock()
        clock.advance(0.05)  # what an evaluation costs
        out = scores(snap, views)
        spans.append((t0, clock()))
        evaluating.clear()
        return out

    monkeypatch.setattr(runner_module, "mean_scores", timed_scores)
    # the runner times its evaluations with time.monotonic and asks its DutyCycle when the next may start
    monkeypatch.setattr(runner_module, "time", _TimeOn(clock))
    session = make_session(dataset, iterations=80)
    step = session.step

    def timed_step():
        if not evaluating.is_set():
            clock.advance(0.01)  # what a step costs
        return step()

    session.step = timed_step
    duty = 0.1
    runner = Runner(session, dataset, RunnerOptions(autostart=True, eval_every=1, eval_duty=duty, eval_resolution=32))
    runner._eval_pace = DutyCycle(clock=clock)
    runner.start()
    try:
        assert wait_until(lambda: runner.state == "completed" and 80 in runner.eval_history["iteration"], timeout=120)
        its = runner.eval_history["iteration"]
        assert len(its) == len(spans) and its == sorted(its)
        for (a0, a1), (b0, _), it in zip(spans, spans[1:], its[1:]):
            if it < 80:  # the last iteration's score is owed whatever the duty
                assert b0 - a0 >= (a1 - a0) / duty - 1e-9, (a0, a1, b0, it)
        # 80 steps and the evaluations took clock() seconds; after the first, each evaluation
        # before the last iteration needs 0.05 / duty = 0.5 of them: at most 3 (eval_every alone: 79)
        early = [it for it in its if it < 80]
        print(f"measured: evaluations at iterations {its}, {clock():.2f} s of the fake clock")
        assert 1 <= len(early) <= 1 + clock() / (0.05 / duty) <= 3, (its, clock())
        assert runner.errors == []
    finally:
        runner.stop()


def test_duty_cycle_timing_window_and_step_rate_decide_on_their_clock():
    """The runner's time-based decisions, on a fake clock: exact on every machine."""
    from studio.ui.runstats import DutyCycle, StepRate, TimingWindow

    clock = FakeClock(start=100.0)
    d = DutyCycle(clock=clock)
    assert d.ready()
    d.record(100.0, 100.5, 0.25)  # 0.5 s of work at a 25 % duty: the next from 102.0
    assert not d.ready()
    clock.set(101.999)
    assert not d.ready()
    clock.set(102.0)
    assert d.ready()
    d.record(102.0, 103.0, 0.1)
    clock.set(111.9)
    assert not d.ready()
    d.reset()  # after a reset: at once
    assert d.ready()
    for full in (1.0, 0.0):  # a duty of 1 or none: any time
        d.record(120.0, 130.0, full)
        assert d.ready()

    w = TimingWindow(clock=clock)
    def rows(total, count):
        return [{"stage": "iteration", "total_s": total, "count": count, "mean_ms": 1e3 * total / count}]
    clock.set(0.0)
    assert w.rows(rows(1.0, 10), 5.0)[0]["window_count"] == 0  # nothing in the window yet: the overall mean
    clock.set(3.0)
    r = w.rows(rows(2.0, 20), 5.0)[0]
    assert (r["window_count"], r["window_ms"]) == (10, pytest.approx(100.0))
    clock.set(6.0)
    r = w.rows(rows(2.5, 30), 5.0)[0]  # the window reaches back to t=0 until a later sample is 5 s old
    assert (r["window_count"], r["window_ms"]) == (20, pytest.approx(75.0))
    clock.set(9.0)
    r = w.rows(rows(2.6, 40), 5.0)[0]  # from t=3 on: 20 steps in 0.6 s
    assert (r["window_count"], r["window_ms"]) == (20, pytest.approx(30.0))

    rate = StepRate(clock=clock)
    assert rate.per_second() == 0.0
    for i in range(11):
        rate.tick(50.0 + 0.1 * i)
    clock.set(51.0)
    assert rate.per_second(window=5.0) == pytest.approx(10.0)
    clock.set(55.95)  # only the last tick in the window: the rate of the last two
    assert rate.per_second(window=5.0) == pytest.approx(10.0)
    clock.set(57.0)  # none: stopped
    assert rate.per_second(window=5.0) == 0.0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_held_out_evaluations_run_at_a_lower_priority_than_training(dataset, monkeypatch):
    import studio.ui.runner as runner_module

    def priority() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    base = priority()
    seen: dict[str, list[int]] = {"eval": [], "train": []}
    scores = runner_module.mean_scores

    def scoring(snap, views):
        seen["eval"].append(priority())
        return scores(snap, views)

    monkeypatch.setattr(runner_module, "mean_scores", scoring)
    s = make_session(dataset, iterations=6)
    step = s.step

    def stepping():
        seen["train"].append(priority())
        return step()

    s.step = stepping
    opts = RunnerOptions(eval_every=2, eval_duty=1.0, eval_resolution=32, eval_nice=7)
    runner = Runner(s, dataset, opts).start()
    try:
        assert wait_until(lambda: runner.state == "completed" and 6 in runner.eval_history["iteration"], timeout=60)
    finally:
        runner.stop()
    assert set(seen["train"]) == {base}  # training keeps the process's priority
    assert seen["eval"] and set(seen["eval"]) == {min(19, base + 7)}
    assert priority() == base


def test_training_threads_leave_a_core_to_the_view():
    from studio.ui.runner_options import training_threads

    assert [training_threads(0, n) for n in (1, 2, 8)] == [1, 1, 7]
    assert training_threads(3, 2) == 3  # a count the user asks for is taken as it is


@pytest.mark.parametrize("requested", [0, 1, 2])
def test_the_training_thread_steps_with_the_chosen_thread_count(dataset, requested):
    s = make_session(dataset, iterations=4)
    seen: list[int] = []
    step = s.step

    def counting_step():
        seen.append(torch.get_num_threads())
        return step()

    s.step = counting_step
    before = torch.get_num_threads()
    runner = Runner(s, dataset, RunnerOptions(eval_every=0, train_threads=requested)).start()
    try:
        assert wait_until(lambda: runner.state == "completed", timeout=60)
    finally:
        runner.stop()
    expected = requested if requested else max(1, before - 1)
    assert seen and set(seen) == {expected}, seen
    assert torch.get_num_threads() == before  # the caller's thread keeps its count
    assert any(f"training with {expected} of {before} threads" in m for m in s.messages)
