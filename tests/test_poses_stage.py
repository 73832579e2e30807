"""Tests of the studio's pose stage (studio.ui.poses_live.PoseStage): which views each method
registered, shown as frustum colours and in the stage's panel (issue 34).

The dataset is ``studio synth --procedural satellite`` at 12 views of 64 x 64 with its camera
files removed (``poses.json``, the truth, stays: the recovery never sees it). Each test drives a
real ``viser.ViserServer`` on 127.0.0.1; the frustum handles and the panel's markdown are read
back from the stage.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from studio.data import load_dataset
from studio.poses.cli import REPORT_FILE
from studio.ui.poses_live import METHOD_COLORS, PoseStage, read_without_cameras

N_VIEWS, SIZE, FOV = 12, 64, 25.0
WAIT_S = 300.0  # a deadline for a hang, not a timing: the runs here take seconds


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: the CPU is shared (as in test_poses.py)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """``studio synth --procedural satellite`` (12 views, 64 px): the NDS folder, with cameras."""
    from studio.data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("satellite")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        synthesize(SynthConfig(procedural="satellite", out=root / "scene", views=N_VIEWS, resolution=SIZE, fov=FOV,
                               supersample=1, seed=0))
    finally:
        torch.set_num_threads(n)
    return root / "scene"


@pytest.fixture
def nocams(scene, tmp_path) -> Path:
    """The scene's views without their camera files (and the truth beside them)."""
    views = tmp_path / "nocams" / "views"
    views.mkdir(parents=True)
    for f in sorted((scene / "views").glob("*.png")):
        shutil.copyfile(f, views / f.name)
    shutil.copyfile(scene / "poses.json", tmp_path / "nocams" / "poses.json")
    return tmp_path / "nocams"


@pytest.fixture
def server():
    import viser
    from net_utils import free_port

    s = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    yield s
    s.stop()


def _stage(server, data: Path, out: Path) -> PoseStage:
    """A pose stage with the cheapest silhouette settings, recording the panel at every event."""
    stage = PoseStage(server, data, out, fov=FOV, preset="fast", min_interval=0.0, seq=read_without_cameras(data))
    cfg = stage.config
    cfg.starts, cfg.search_steps, cfg.steps, cfg.rounds, cfg.threads = 8, 6, 10, 0, 1
    stage.events = []  # type: ignore[attr-defined]  # (kind, label, panel text) per callback
    show, on_method = stage.show, stage.on_method

    def recording_show(R, t, label):
        show(R, t, label)
        stage.events.append(("progress", label, stage.text))  # type: ignore[attr-defined]

    def recording_on_method(method, label, R=None, t=None):
        on_method(method, label, R, t)
        stage.events.append((method, label, stage.text))  # type: ignore[attr-defined]

    stage.show, stage.on_method = recording_show, recording_on_method  # type: ignore[method-assign]
    return stage


def _colors(stage: PoseStage) -> dict[str, tuple | None]:
    """View name -> its frustum's colour (None: no frustum or hidden)."""
    names = stage.seq.names
    out: dict[str, tuple | None] = {n: None for n in names}
    for n, h in zip(names, stage.frusta):
        if h is not None and h.visible:
            out[n] = tuple(int(c) for c in h.color)
    return out


def test_stage_runs_the_decision_and_shows_the_silhouette_registration(nocams, tmp_path, server, monkeypatch):
    """The real decision path, end to end: SfM is tried (here unavailable), the panel says so,
    then the silhouette stages; afterwards the panel names the method, the reason and the counts
    from pose_report.json, and every frustum has the silhouettes' colour."""
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # the same path with or without the extra
    stage = _stage(server, nocams, tmp_path / "out")
    out = stage.start().wait(log=lambda m: None, timeout=WAIT_S)
    assert stage.error is None
    kinds = [e[0] for e in stage.events]
    assert kinds[:3] == ["sfm", "sfm", "silhouettes"], kinds
    assert "sfm: structure from motion on 12 views" in stage.events[0][2]
    assert "unavailable" in stage.events[1][1]
    live = [e for e in stage.events if e[0] == "progress"]
    assert live[0][1].startswith("coarse search") and "silhouettes: coarse search" in live[0][2]
    assert "(estimating)" in live[0][2] and live[-1][1] == "done"

    rep = json.loads((out / REPORT_FILE).read_text())
    assert stage.report == rep and rep["method"] == "silhouettes"
    text = stage.text
    assert "**camera poses: silhouettes**: 12 of 12 views registered" in text, text
    assert "SfM unavailable" in text and "decision:" in text
    assert "silhouettes: 12 of 12" in text and "not registered" not in text and "(estimating)" not in text
    assert "vs truth: rotation" in text  # poses.json was beside the views
    assert set(_colors(stage).values()) == {METHOD_COLORS["silhouettes"]}
    assert len(load_dataset(out)) == N_VIEWS
    stage.clear()
    assert stage.frusta == []


def _sfm_stub(scene: Path, missing: list[int]):
    """run_sfm's stand-in: the true cameras (in a rotated, scaled, shifted frame, as SfM's is
    arbitrary) with the views ``missing`` unregistered and a small reprojection error."""
    from studio.poses import load_views
    from studio.poses.colmap import SfMResult
    from studio.poses.rotations import so3_exp_np

    seq = load_views(scene)
    Q, s, c = so3_exp_np(np.array([0.3, -0.5, 0.8])), 2.5, np.array([0.4, -1.0, 0.7])
    R = np.einsum("nij,kj->nik", seq.R, Q)  # X = s Q X_true + c: R' = R Q^T, t' = s t - R' c
    t = s * seq.t - np.einsum("nij,j->ni", R, c)
    model = np.zeros(len(seq), dtype=np.int64)
    model[missing] = -1
    R[missing], t[missing] = np.nan, np.nan
    keep = [int(i) for i in np.nonzero(model == 0)[0]]
    res = SfMResult(seq.names, model, R, t, seq.K.copy(), models=[{"views": keep, "points": 500, "mean_reprojection_px": 0.4}],
                    features=np.full(len(seq), 400), verified_pairs=40, intrinsics="fixed")

    def run_sfm(seq_, known, cfg, log=print, workdir=None):
        return res

    return run_sfm


def test_stage_shows_the_views_sfm_left_out(scene, nocams, tmp_path, server, monkeypatch):
    """SfM accepted with 10 of 12 views (COLMAP stubbed; the acceptance and the report are the
    CLI's): the registered frusta are SfM's colour, the two it missed have none and are named in
    the panel as left out of the dataset; the silhouette solver never runs."""
    from studio.poses import cli

    monkeypatch.setattr(cli, "run_sfm", _sfm_stub(scene, [3, 7]))
    def recover_poses(*a, **kw):
        raise AssertionError("the silhouette solver ran")

    monkeypatch.setattr(cli, "recover_poses", recover_poses)
    stage = _stage(server, nocams, tmp_path / "out")
    # Measured: the masks' hull under the *true* cameras explains these 64 px masks to a Dice loss
    # of 0.26 (the panels are a pixel thick); the default bar (0.15) is for real image sizes.
    stage.config.sfm.accept_mask_dice = 0.4
    out = stage.start().wait(log=lambda m: None, timeout=WAIT_S)
    assert stage.error is None
    assert [e[0] for e in stage.events] == ["sfm", "sfm"]  # started; accepted (no progress: views missing)
    assert stage.events[1][1].startswith("accepted: 10 of 12 views registered")
    assert "sfm: accepted: 10 of 12" in stage.events[1][2] and "sfm: 10 of 12" in stage.events[1][2]

    rep = json.loads((out / REPORT_FILE).read_text())
    assert rep["method"] == "sfm" and rep["registration"]["003"] == "none" and rep["registration"]["007"] == "none"
    colors = _colors(stage)
    for name, how in rep["registration"].items():
        assert colors[name] == (None if how == "none" else METHOD_COLORS[how]), (name, how, colors[name])
    assert stage.frusta[3] is None and stage.frusta[7] is None
    text = stage.text
    assert "**camera poses: sfm**: 10 of 12 views registered" in text, text
    assert "decision: sfm: 10 of 12 views registered (\\>= 80 %)" in text  # the report's verdict, escaped
    assert "sfm: 10 of 12" in text and "not registered, left out of the dataset: 2 of 12: 003, 007" in text
    assert "**warning:** 2 views not registered" in text
    ds = load_dataset(out)
    assert ds.names == [n for n in stage.seq.names if n not in ("003", "007")]
    # the frusta stand where the written cameras are
    C = ds.cameras.centers.double().numpy()
    np.testing.assert_allclose(np.array([h.position for h in stage.frusta if h is not None]), C, atol=1e-4)


def test_colours_and_counts_follow_the_report_not_the_live_estimates(nocams, tmp_path, server):
    """After the run the panel and the colours are the report's, whatever the live estimates said:
    a (fake) run that streamed silhouette cameras for every view but reports a mix (SfM, the
    silhouettes, a method the stage has no colour for, one view left out) is shown as reported."""
    from conftest import wait_until

    stage = _stage(server, nocams, tmp_path / "out")
    names = stage.seq.names
    reg = {n: "sfm" for n in names[:6]} | {n: "silhouettes" for n in names[6:10]} | {names[10]: "none", names[11]: "hybrid"}
    release = __import__("threading").Event()

    def fake_run(progress=None, seq=None, on_method=None):
        from studio.poses.rotations import so3_exp_np

        N = len(seq)
        R = np.stack([so3_exp_np(np.array([0.0, 2 * np.pi * i / N, 0.0])) for i in range(N)])
        t = np.tile([0.0, 0.0, 6.0], (N, 1))
        on_method("silhouettes", "silhouette solver on 12 views (--method silhouettes)", None, None)
        progress(R, t, "coarse search")
        release.wait(30)
        progress(R, t, "done")
        rep = {"method": "sfm", "decision": "sfm: a test's mix", "registration": reg,
               "written_views": [n for n in names if reg[n] != "none"], "seconds": 0.5}
        Path(stage.out).mkdir(parents=True, exist_ok=True)
        (Path(stage.out) / REPORT_FILE).write_text(json.dumps(rep))
        return 0

    stage.config.run = fake_run  # type: ignore[method-assign]
    stage.start()
    wait_until(lambda: stage.updates >= 1, timeout=WAIT_S, what="the first estimate")
    assert set(_colors(stage).values()) == {METHOD_COLORS["silhouettes"]}  # live: the running method's colour
    assert "silhouettes: 12 of 12 (estimating)" in stage.text
    release.set()
    stage.wait(log=lambda m: None, timeout=WAIT_S)
    colors = _colors(stage)
    for n in names[:6]:
        assert colors[n] == METHOD_COLORS["sfm"]
    for n in names[6:10]:
        assert colors[n] == METHOD_COLORS["silhouettes"]
    assert colors[names[10]] is None and stage.frusta[10] is not None  # drawn live, hidden: not in the dataset
    assert colors[names[11]] not in (None, *METHOD_COLORS.values())  # an unknown method: a colour of its own
    text = stage.text
    assert "**camera poses: sfm**: 11 of 12 views registered (0.5 s)" in text, text
    assert "decision: sfm: a test's mix" in text
    for line in ("sfm: 6 of 12", "silhouettes: 4 of 12", "hybrid: 1 of 12", f"left out of the dataset: 1 of 12: {names[10]}"):
        assert line in text, (line, text)


def test_a_failed_run_says_why(nocams, tmp_path, server):
    stage = PoseStage(server, nocams, tmp_path / "out", fov=FOV, seq=read_without_cameras(nocams))

    def failing_run(progress=None, seq=None, on_method=None):
        on_method("sfm", "structure from motion on 12 views", None, None)
        raise ValueError("structure from motion was not accepted: featureless")

    stage.config.run = failing_run  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="featureless"):
        stage.start().wait(log=lambda m: None, timeout=WAIT_S)
    assert "**pose recovery failed:** ValueError: structure from motion was not accepted: featureless" in stage.text
    stage.clear()
