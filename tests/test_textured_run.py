"""A run through the commands a user runs, texture stage included: ``reconstruct`` leaves a
textured ``mesh.glb`` / ``mesh.obj`` that trimesh opens with its colours, ``evaluate`` scores
the neural and the textured appearance side by side, ``render --mode textured`` renders it,
and ``--resume`` continues with the saved settings (a flag given with it is applied and said)."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import torch
import pytest
import trimesh

from scene_utils import cli, make_scene
from studio.cli import main


@pytest.fixture(scope="module")
def textured_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("textured")
    data, _ = make_scene(tmp / "scene", n_views=12, size=64)
    out = tmp / "run"
    assert cli("reconstruct", str(data), "--out", str(out), "--preset", "fast", "--iterations", "60", "--hull-resolution",
               "16", "--holdout", "4", "--set", "polish.epochs=1", "texture.steps=60") == 0
    return data, out


def _texel_colours(path) -> tuple[np.ndarray, np.ndarray]:
    """(texture image [S, S, 3] uint8, the colours trimesh gives the vertices from their UVs)."""
    scene = trimesh.load(path)
    mesh = next(iter(scene.geometry.values())) if isinstance(scene, trimesh.Scene) else scene
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals), type(mesh.visual)
    mat = mesh.visual.material
    img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
    assert img is not None and mesh.visual.uv is not None and len(mesh.visual.uv) == len(mesh.vertices)
    return np.asarray(img.convert("RGB")), mesh.visual.to_color().vertex_colors[:, :3]


def test_reconstruct_writes_a_textured_mesh_that_trimesh_opens_with_its_colours(textured_run):
    _, out = textured_run
    for name in ("mesh.glb", "mesh.obj", "mesh.mtl", "mesh.png", "appearance.pt", "mesh.ply", "shader.pt"):
        assert (out / name).is_file(), name
    tex, colours = _texel_colours(out / "mesh.glb")
    assert tex.shape[0] == tex.shape[1] >= 256 and tex.std() > 5  # a texture, not a flat fill
    assert colours.std() > 5  # the vertices take their colours from it
    tex_obj, colours_obj = _texel_colours(out / "mesh.obj")
    assert np.array_equal(tex_obj, tex)
    assert np.abs(colours_obj.astype(int) - colours.astype(int)).max() <= 1
    assert "map_Kd mesh.png" in (out / "mesh.mtl").read_text()
    # the PNG holds the exported base colour (albedo plus the view term averaged over the views
    # that saw each texel), which appearance.pt records beside the albedo; not the bare albedo
    app = torch.load(out / "appearance.pt", weights_only=True)
    assert app["base"] is not None and app["base"].shape == app["albedo"].shape
    base8 = (app["base"].float().clamp(0, 1) * 255).round().numpy()
    assert np.abs(base8 - tex.astype(np.float64)).max() <= 1  # float16 on disk, 8 bits in the PNG
    assert np.abs(app["base"].float() - app["albedo"].float()).mean() > 1e-4
    log = (out / "log.txt").read_text()
    assert "texture:" in log and "charts" in log


def test_evaluate_scores_the_neural_and_the_textured_appearance(textured_run):
    _, out = textured_run
    assert cli("evaluate", str(out)) == 0
    m = json.loads((out / "metrics.json").read_text())
    for k in ("iou", "psnr", "ssim", "ssim_full"):
        assert np.isfinite(m[k]) and np.isfinite(m[f"{k}_textured"]), k
    assert m["iou_textured"] > 0.8  # the textured mesh covers the object as the neural one does
    assert abs(m["iou_textured"] - m["iou"]) < 0.05
    assert m["psnr_textured"] > 15
    assert all("psnr_textured" in v for v in m["per_view"])
    panel = iio.imread(out / "heldout.png")
    assert panel.shape[1] == 4 * 64  # true | neural | error | textured


def test_render_mode_textured(textured_run, tmp_path):
    data, out = textured_run
    assert cli("render", str(out), "--mode", "textured", "--out", str(tmp_path / "tex")) == 0
    pngs = sorted((tmp_path / "tex").glob("*.png"))
    assert len(pngs) == 12
    img = iio.imread(pngs[0])
    assert img.shape == (64, 64, 3) and img.max() > 50


def test_render_mode_textured_without_a_texture_names_the_file(tmp_path, textured_run):
    _, out = textured_run
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("mesh.ply", "shader.pt", "config.json"):
        (bare / name).write_bytes((out / name).read_bytes())
    with pytest.raises(SystemExit) as e:
        main(["render", str(bare), "--mode", "textured", "--out", str(tmp_path / "x")])
    assert e.value.code == 2


def test_resume_keeps_the_saved_settings_and_says_which_flags_change_them(textured_run, tmp_path, capsys):
    import shutil

    data, out = textured_run
    again = tmp_path / "again"
    shutil.copytree(out, again)
    saved = json.loads((again / "config.json").read_text())["recon"]
    assert saved["preset"] == "fast" and saved["polish"]["epochs"] == 1.0
    # no setting flags: the saved run's settings, not today's defaults (preset default, 2000 iterations)
    assert cli("reconstruct", str(data), "--out", str(again), "--holdout", "4", "--resume") == 0
    resumed = json.loads((again / "config.json").read_text())["recon"]
    assert resumed["preset"] == "fast" and resumed["optim"]["iterations"] == 60
    assert resumed["polish"]["epochs"] == 1.0 and resumed["texture"]["steps"] == 60
    # a flag given with --resume changes that setting, and the change is printed
    capsys.readouterr()
    assert cli("reconstruct", str(data), "--out", str(again), "--holdout", "4", "--resume", "--iterations", "70",
               "--set", "texture.steps=20") == 0
    printed = capsys.readouterr().out
    assert "resuming with changed settings" in printed and "optim.iterations 60 -> 70" in printed
    resumed = json.loads((again / "config.json").read_text())
    assert resumed["iteration"] == 70 and resumed["recon"]["optim"]["iterations"] == 70
    assert resumed["recon"]["preset"] == "fast" and resumed["recon"]["texture"]["steps"] == 20
