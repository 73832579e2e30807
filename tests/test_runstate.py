"""Frozen configs and the separate running state (issue 35): the recipe a run starts from never
changes while it runs; what the studio sets live lives in ``session.state``, is saved with the
session, and a resume keeps a live change while an explicit new flag wins over an untouched one."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from studio.nds.config import PRESETS, config_from_dict, preset
from studio.nds.session import ReconstructionSession
from studio.nds.state import MeshRunState
from studio.nerf.config import NerfConfig, nerf_config_from_dict, nerf_config_to_dict, nerf_preset
from studio.nerf.state import NerfRunState
from studio.overrides import apply_overrides, config_to_dict, replace_path, with_settings
from studio.runfolder import RunFolder, RunInfo
from studio.ui.demo import sphere_dataset


@pytest.mark.parametrize("make", [lambda: preset("default"), lambda: nerf_preset("default")])
def test_configs_are_frozen_at_every_level(make):
    cfg = make()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.optim.iterations = 5
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        if dataclasses.is_dataclass(section):
            assert type(section).__dataclass_params__.frozen, f.name


def test_changes_make_new_configs_and_leave_the_old_one():
    cfg = preset("default")
    before = config_to_dict(cfg)
    new = with_settings(cfg, {"optim.iterations": 60, "remesh.iterations": (10, 20)}, seed=4)
    assert (new.optim.iterations, new.remesh.iterations, new.seed) == (60, (10, 20), 4)
    assert config_to_dict(cfg) == before  # untouched
    assert new.shader is cfg.shader  # sections off the path are shared, not copied
    assert apply_overrides(cfg, ["weights.laplacian=20"]).weights.laplacian == 20.0 and cfg.weights.laplacian != 20.0
    with pytest.raises(ValueError, match="no such setting"):
        replace_path(cfg, "optim.no_such_field", 1)
    with pytest.raises(ValueError, match="hidden_features"):  # the section's own checks still run
        apply_overrides(cfg, ["shader.hidden_features=0"])


@pytest.mark.parametrize("name", list(PRESETS))
def test_the_dict_round_trip_of_every_preset(name):
    cfg = preset(name)
    assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    n = nerf_preset("fast")
    assert nerf_config_from_dict(json.loads(json.dumps(nerf_config_to_dict(n)))) == n


def test_mesh_restore_keeps_live_changes_and_follows_explicit_new_settings():
    saved_cfg = preset("default")  # iterations 2000, remesh at 500/1000/1500, edge factor 0.5
    state = MeshRunState.from_config(saved_cfg)
    state.iterations = 2500  # set live in the studio before the save
    state.weights = dataclasses.replace(state.weights, laplacian=160.0)  # moved by two remeshes
    state.lr_vertices = 5e-4
    saved = {"state": state.as_dict()}
    # the resumed run asks for another remesh schedule and another length (explicit flags)
    new_cfg = with_settings(saved_cfg, {"optim.iterations": 3000, "remesh.iterations": (700,), "remesh.edge_length_factor": 0.6})
    got = MeshRunState.restore(saved, saved_cfg, new_cfg)
    assert got.iterations == 2500  # the live change outlasts the save
    assert got.remesh_at == (700,) and got.edge_length_factor == 0.6  # untouched ones follow the new settings
    assert got.weights.laplacian == 160.0 and got.lr_vertices == 5e-4  # running values continue
    # a state saved before MeshRunState existed: weights and step sizes at the top level
    old = {"weights": dataclasses.asdict(saved_cfg.weights), "lr_vertices": 2e-4, "lr_shader": 3e-4}
    got = MeshRunState.restore(old, saved_cfg, saved_cfg)
    assert (got.iterations, got.lr_vertices, got.lr_shader) == (2000, 2e-4, 3e-4)


def test_nerf_restore_keeps_live_changes_and_follows_explicit_new_settings():
    saved_cfg = NerfConfig()
    state = NerfRunState.from_config(saved_cfg)
    state.lr = 3e-3
    state.loss = dataclasses.replace(state.loss, opacity=2.0)
    new_cfg = with_settings(saved_cfg, {"optim.iterations": 900, "optim.lr": 7e-3, "loss.distortion": 0.1})
    got = NerfRunState.restore({"state": state.as_dict()}, saved_cfg, new_cfg)
    assert got.lr == 3e-3 and got.loss.opacity == 2.0  # live
    assert got.iterations == 900 and got.loss.distortion == 0.1  # from the new settings
    assert NerfRunState.restore({}, saved_cfg, new_cfg) == NerfRunState.from_config(new_cfg)


def test_live_settings_change_the_state_not_the_recipe(tmp_path):
    ds = sphere_dataset(n_views=6, size=32, holdout=0, root=tmp_path / "sphere")
    cfg = with_settings(preset("fast"), {"init.kind": "sphere", "init.sphere_subdivisions": 1, "optim.iterations": 40,
                                         "remesh.iterations": (20,), "texture.enabled": False, "polish.steps": 0})
    s = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    recipe = config_to_dict(s.config)
    s.set_schedule(iterations=12, remesh_at=(5,), edge_length_factor=0.8)
    s.set_weight("mask", 3.25)
    s.set_lr(vertices=4e-4)
    with pytest.raises(ValueError, match="no loss weight"):
        s.set_weight("nonsense", 1.0)
    while s.iteration < s.state.iterations:
        s.step()
    assert s.iteration == 12 and s.remesh_count == 1  # the live schedule was followed
    assert s.state.weights.mask == 3.25 and s.state.weights.laplacian == pytest.approx(cfg.weights.laplacian * cfg.remesh.laplacian_factor)
    assert config_to_dict(s.config) == recipe  # the recipe did not move
    RunFolder(tmp_path / "run").write_mesh_run(s, RunInfo(str(ds.root)))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["recon"] == json.loads(json.dumps(recipe))
    assert saved["running"]["iterations"] == 12 and saved["running"]["remesh_at"] == [5]
    assert saved["running"]["weights"]["mask"] == 3.25
    # the studio's Resume: a fresh session continues with the saved state, live values included
    s2 = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    s2.load_state_dict(torch.load(tmp_path / "run" / "session.pt", weights_only=False))
    assert s2.state == s.state and s2.iteration == 12
