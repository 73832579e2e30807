"""Tests of studio.poses.colmap and the SfM-or-silhouettes decision of ``studio poses``.

The textured scene is a bumpy ellipsoid ("rock") under a noise texture, rendered by
``studio.data.synth`` (30 tumbling views, 320 px, 45 deg field of view, lit from the camera so
every visible face has texture). pycolmap's tests skip cleanly without the ``colmap`` extra; the
fallback tests run either way.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh

from studio.data import load_dataset
from studio.poses import PosesConfig, load_views
from studio.poses.rotations import so3_exp_np

# Measured on this scene (seed 0): 30 of 30 registered, 0.94 deg mean geodesic rotation error,
# 0.91 % translation, reprojection 0.13 px. The truth's cameras reproject COLMAP's own tracks to
# 0.13 px too: the residual error is the ambiguity of short tracks on a convex object, not a
# convention error (which would show as degrees at tens of pixels).
MAX_DEG, MAX_TRANS_PCT = 2.0, 2.0
N_VIEWS, SIZE = 30, 320


def _rock(path: Path, seed: int = 0) -> Path:
    """A bumpy ellipsoid with a multi-scale colour-noise texture (spherical UVs), as a GLB."""
    from PIL import Image

    from studio.data.textures import value_noise

    rng = np.random.default_rng(seed)
    tex = np.zeros((512, 512, 3))
    for cells, w in ((8, 0.3), (32, 0.4), (128, 0.3)):
        for c in range(3):
            tex[..., c] += w * value_noise(rng, (512, 512), cells)
    tex = (tex - tex.min((0, 1))) / np.ptp(tex, (0, 1))
    m = trimesh.creation.icosphere(subdivisions=4)
    n = m.vertices
    V = n * np.array([1.0, 0.8, 0.6])
    V = V * (1 + 0.15 * np.sin(3 * V[:, 0] + 1) * np.cos(2 * V[:, 1]) + 0.1 * np.sin(5 * V[:, 2]))[:, None]
    uv = np.stack([0.5 + np.arctan2(n[:, 1], n[:, 0]) / (2 * np.pi), 0.5 + np.arcsin(np.clip(n[:, 2], -1, 1)) / np.pi], 1)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray((tex * 255).astype(np.uint8)))
    trimesh.Trimesh(V, m.faces, process=False, visual=visual).export(path)
    return path


@pytest.fixture(scope="module")
def textured(tmp_path_factory) -> Path:
    from studio.data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("rock")
    synthesize(SynthConfig(mesh=_rock(root / "rock.glb"), out=root / "scene", views=N_VIEWS, resolution=SIZE, seed=0,
                           fov=45.0, light_frame="camera", sun=2.0, specular=0.0, tumble_turns=0.6, supersample=2))
    return root / "scene"


@pytest.fixture(scope="module")
def featureless(tmp_path_factory) -> Path:
    """12 views of a uniform grey silhouette-only object (the rock's masks, one colour)."""
    from studio.data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("flat")
    synthesize(SynthConfig(mesh=_rock(root / "rock.glb"), out=root / "render", views=12, resolution=64, seed=1,
                           supersample=1))
    views = root / "scene" / "views"
    views.mkdir(parents=True)
    for p in sorted((root / "render" / "views").glob("*.png")):
        a = iio.imread(p)
        a[..., :3] = np.where(a[..., 3:] > 0, 128, 0)
        iio.imwrite(views / p.name, a)
    (root / "scene" / "poses.json").write_text((root / "render" / "poses.json").read_text())
    return root / "scene"


def test_colmap_camera_convention_round_trip():
    """reconstruction_cameras: COLMAP's projection of a point equals ours, K (R X + t), shifted by
    COLMAP's half-pixel convention (the centre of the top-left pixel at (0.5, 0.5))."""
    pycolmap = pytest.importorskip("pycolmap")
    from studio.poses.colmap import reconstruction_cameras

    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=200, height=150, params=[180.0, 175.0, 97.3, 80.1], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    names = ["b.png", "a.png"]
    poses = []
    for i, name in enumerate(names):
        R = so3_exp_np(rng.normal(size=3))
        t = rng.normal(size=3) + np.array([0, 0, 6.0])
        poses.append((R, t))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                         pycolmap.Rigid3d(np.hstack([R, t[:, None]])))
    reg, R, t, K = reconstruction_cameras(rec, ["a.png", "b.png", "c.png"])
    assert reg.tolist() == [True, True, False] and np.isnan(R[2]).all()
    X = rng.normal(size=3)
    for ours, theirs in ((0, 2), (1, 1)):
        np.testing.assert_allclose(R[ours], poses[theirs - 1][0], atol=1e-12)
        x = K[ours] @ (R[ours] @ X + t[ours])
        uv_colmap = np.asarray(rec.image(theirs).project_point(X))
        np.testing.assert_allclose(x[:2] / x[2] + 0.5, uv_colmap, atol=1e-9)


_SFM_RUNS: dict = {}  # the CLI's SfM result on the textured scene, reused by the partial-registration test


def test_sfm_recovers_the_cameras_of_a_textured_scene(textured, tmp_path, capsys, monkeypatch):
    """``studio poses`` chooses SfM on a textured set, registers every view, writes the object
    frame (hull centred at 0, radius 1) that load_dataset reads, and says so."""
    pytest.importorskip("pycolmap")
    import studio.poses.cli as cli

    real = cli.run_sfm
    monkeypatch.setattr(cli, "run_sfm", lambda *a, **kw: _SFM_RUNS.setdefault("textured", real(*a, **kw)))
    out = tmp_path / "out"
    assert PosesConfig(textured, out=out, threads=1).run() == 0
    rep = json.loads((out / "pose_report.json").read_text())
    assert rep["method"] == "sfm", rep["decision"]
    assert rep["sfm"]["registered"] == N_VIEWS and set(rep["registration"].values()) == {"sfm"}
    assert rep["sfm"]["intrinsics"] == "fixed"  # views/*_k.txt
    assert rep["sfm"]["mean_reprojection_px"] < 0.5
    e = rep["errors"]
    assert e["rotation_error_deg"]["mean_geodesic"] < MAX_DEG, e["rotation_error_deg"]
    assert e["translation_error_pct"]["mean"] < MAX_TRANS_PCT, e["translation_error_pct"]
    assert rep["dice_loss"]["mean"] < 0.1  # the masks' hull under the SfM cameras explains them
    assert "poses: sfm: sfm 30 of 30" in capsys.readouterr().out
    ds = load_dataset(out)
    assert len(ds) == N_VIEWS and (out / "model.ply").is_file()
    V = np.asarray(trimesh.load(out / "model.ply", process=False).vertices)
    assert abs(np.linalg.norm(V - 0.5 * (V.min(0) + V.max(0)), axis=1).max() - 1) < 1e-6
    assert (ds.bbox[0] < 0).all() and (ds.bbox[1] > 0).all()


def test_sfm_intrinsics_are_refined_without_calibration(textured, tmp_path):
    """No K anywhere: COLMAP refines a shared focal length; the error stays within the bound."""
    pytest.importorskip("pycolmap")
    from studio.poses.colmap import SfMConfig, run_sfm

    seq = load_views(textured)
    seq.K = None
    res = run_sfm(seq, None, SfMConfig(threads=1), log=lambda m: None)
    assert res.registered.all() and res.intrinsics.startswith("refined")
    f_true = float(np.loadtxt(textured / "views" / "000_k.txt")[0, 0])
    f = float(np.nanmean(res.K[:, 0, 0]))
    assert abs(f / f_true - 1) < 0.1, (f, f_true)


def _fast(data: Path, out: Path, **kw) -> PosesConfig:
    return PosesConfig(data, out=out, fov=25.0, preset="fast", threads=1, **kw)


@pytest.fixture
def silhouette_stub(monkeypatch) -> list:
    """The silhouette solver replaced by a stand-in that records its call (the solver itself is
    tested in test_poses.py; here only the decision to call it is): cameras on a circle around
    a unit box, the frame the solver writes."""
    import studio.poses.cli as cli
    from studio.poses.pipeline import PoseResult

    calls = []

    def recover(masks, K, cfg, mesh, init_cams, log=print, progress=None):
        calls.append(masks.shape)
        N = masks.shape[0]
        R = np.stack([so3_exp_np(np.array([0.0, 2 * np.pi * i / N, 0.0])) for i in range(N)])
        t = np.tile([0.0, 0.0, 6.0], (N, 1))
        box = trimesh.creation.box((1.0, 1.0, 1.0))
        return PoseResult(R, t, K.double().numpy(), np.full(N, 0.05), np.asarray(box.vertices), np.asarray(box.faces), "stub")

    monkeypatch.setattr(cli, "recover_poses", recover)
    return calls


def test_featureless_views_fall_back_to_the_silhouettes(featureless, tmp_path, capsys, silhouette_stub):
    """A uniform grey object: SIFT finds nothing, the CLI says so and uses the silhouettes; with
    --method sfm it is an error naming why, not a dataset."""
    pytest.importorskip("pycolmap")
    from studio.cli import run_command

    out = tmp_path / "out"
    assert _fast(featureless, out).run() == 0
    rep = json.loads((out / "pose_report.json").read_text())
    assert rep["method"] == "silhouettes" and rep["sfm"]["registered"] == 0 and silhouette_stub == [(12, 64, 64)]
    assert "featureless" in rep["decision"], rep["decision"]
    assert set(rep["registration"].values()) == {"silhouettes"}
    captured = capsys.readouterr()
    assert "falling back to the silhouette solver" in captured.err
    assert "poses: silhouettes: silhouettes 12 of 12" in captured.out
    assert len(load_dataset(out)) == 12

    bad = tmp_path / "bad"
    assert run_command(_fast(featureless, bad, method="sfm")) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "featureless" in err and len(err.strip().splitlines()) == 1
    assert not (bad / "views").exists() and len(silhouette_stub) == 1  # --method sfm never falls back


def test_without_pycolmap_it_says_so_and_falls_back(featureless, tmp_path, capsys, monkeypatch, silhouette_stub):
    from studio.poses.colmap import import_pycolmap

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap -> ImportError
    with pytest.raises(ImportError, match=r"pip install -e \.\[colmap\]"):
        import_pycolmap()
    out = tmp_path / "out"
    assert _fast(featureless, out).run() == 0
    rep = json.loads((out / "pose_report.json").read_text())
    assert rep["method"] == "silhouettes" and "SfM unavailable" in rep["decision"] and len(silhouette_stub) == 1
    assert "pip install -e .[colmap]" in capsys.readouterr().err


def test_partial_registration_is_reported_and_views_left_out(textured, tmp_path, monkeypatch):
    """Accepted with some views unregistered: those views are named and left out of the dataset
    (no camera is written for a view nothing placed)."""
    pytest.importorskip("pycolmap")
    import copy

    import studio.poses.cli as cli
    from studio.poses.colmap import SfMConfig, run_sfm

    seq = load_views(textured)
    if "textured" not in _SFM_RUNS:  # this test alone
        _SFM_RUNS["textured"] = run_sfm(seq, seq.K, SfMConfig(threads=1), log=lambda m: None)
    res = copy.deepcopy(_SFM_RUNS["textured"])
    res.model[[3, 17]] = -1  # as if COLMAP had not registered views 3 and 17
    res.R[[3, 17]], res.t[[3, 17]] = np.nan, np.nan
    monkeypatch.setattr(cli, "run_sfm", lambda *a, **kw: res)
    out = tmp_path / "out"
    assert PosesConfig(textured, out=out, threads=1).run(seq=seq) == 0
    rep = json.loads((out / "pose_report.json").read_text())
    assert rep["method"] == "sfm" and rep["registration"]["003"] == "none" and rep["registration"]["017"] == "none"
    assert "003" in rep["warning"] and "017" in rep["warning"]
    ds = load_dataset(out)
    assert len(ds) == N_VIEWS - 2 and "003" not in ds.names and "017" not in ds.names
    assert rep["errors"]["rotation_error_deg"]["mean_geodesic"] < MAX_DEG
    assert torch.isfinite(ds.cameras.R).all()
