"""The NeRF baseline through the commands a user runs: ``reconstruct --method nerf`` writes a
run folder that ``evaluate``, ``render`` and ``--resume`` understand, with the same metric keys
as a mesh run; a batch can run it too (``studio.recipe.fit_run``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from scene_utils import cli, make_scene

ROOT = Path(__file__).resolve().parents[1]
# a field sized to a 32 x 32 scene (the presets are sized to 256-400 px captures)
SMALL = ("optim.rays=1024", "optim.min_rays=256", "occupancy.resolution=48", "grid.levels=8", "grid.finest_resolution=128")


@pytest.fixture(scope="module")
def nerf_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nerf_cli")
    data, _ = make_scene(tmp / "scene", n_views=8, size=32)
    out = tmp / "run"
    assert cli("reconstruct", str(data), "--out", str(out), "--method", "nerf", "--preset", "fast", "--iterations", "60",
               "--holdout", "4", "--set", *SMALL) == 0
    return data, out


def test_reconstruct_method_nerf_writes_a_nerf_run_folder(nerf_run):
    data, out = nerf_run
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"] == "nerf" and cfg["iteration"] == 60 and cfg["run"]["holdout"] == 4
    for f in ("field.pt", "mesh.ply", "losses.csv", "session.pt"):
        assert (out / f).is_file(), f
    assert len((out / "losses.csv").read_text().splitlines()) == 61


def test_evaluate_and_render_a_nerf_run(nerf_run, tmp_path):
    data, out = nerf_run
    assert cli("evaluate", str(out)) == 0
    m = json.loads((out / "metrics.json").read_text())
    mesh_keys = {"iou", "psnr", "ssim", "ssim_full", "chamfer", "fscore_1"}  # gt_mesh.ply of the scene
    assert mesh_keys <= set(m) and m["views"] == 2 and 0.0 <= m["iou"] <= 1.0
    for mode in ("shaded", "mask", "depth"):
        assert cli("render", str(out), "--out", str(tmp_path / mode), "--mode", mode) == 0
        pngs = sorted((tmp_path / mode).glob("*.png"))
        assert len(pngs) == 8  # every camera of the dataset, named after its view
        img = iio.imread(pngs[0])
        assert img.shape[:2] == (32, 32) and img.std() > 0, mode


def test_resume_a_nerf_run(nerf_run, tmp_path):
    import shutil

    data, out = nerf_run
    again = tmp_path / "again"
    shutil.copytree(out, again)
    assert cli("reconstruct", str(data), "--out", str(again), "--method", "nerf", "--preset", "fast", "--iterations", "70",
               "--holdout", "4", "--resume", "--set", *SMALL) == 0
    cfg = json.loads((again / "config.json").read_text())
    assert cfg["iteration"] == 70
    assert len((again / "losses.csv").read_text().splitlines()) == 71  # the first 60 kept, 10 more


def test_a_mesh_preset_with_method_nerf_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "studio", "reconstruct", str(tmp_path), "--method", "nerf", "--preset", "nds"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "mesh preset" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_fit_run_runs_the_nerf_method_like_a_batch_task(tmp_path):
    from studio.recipe import RunSpec, fit_run

    data, _ = make_scene(tmp_path / "scene", n_views=8, size=32)
    res = fit_run(RunSpec("n", str(data), str(tmp_path / "run"), "fast", 30, SMALL, holdout=4, samples=2000, method="nerf",
                          checkpoint_seconds=0.0))
    assert res["iterations"] == 30 and np.isfinite(res["psnr"]) and (tmp_path / "run" / "metrics.json").is_file()
