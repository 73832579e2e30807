"""A volumetric baseline: a radiance field fitted to the same views, splits and metrics as the
mesh method (issue 18; LEO's NeRF comparison).

Instant-NGP's design in pure PyTorch, made for 2-core CPUs: a multi-resolution hash encoding
(:mod:`~studio.nerf.hashgrid`), small density and colour MLPs (:mod:`~studio.nerf.field`;
the colour sees each view's sun direction where the dataset records one), an occupancy grid
carved from the masks and refreshed from the density (:mod:`~studio.nerf.occupancy`), ray
marching inside the bounding box with early termination and compositing over black
(:mod:`~studio.nerf.render`), the masks as an opacity loss (:mod:`~studio.nerf.session`),
and marching cubes of the density at the level that matches the training masks
(:mod:`~studio.nerf.mesh`).

Use::

    from studio.data import load_dataset
    from studio.nerf import NerfSession, nerf_preset, save_nerf_run, load_nerf_run
    from studio.runfolder import RunInfo

    ds = load_dataset(path, holdout=6)               # train views; ds.heldout for scoring
    cfg = nerf_preset("default")                     # a NerfConfig; --set style edits:
    #   studio.nds.config.apply_overrides(cfg, ["optim.iterations=500"]) works on it too
    session = NerfSession.from_dataset(ds, cfg, device="cpu", log=print)
    session.run(callback=lambda r: ...)              # or: r = session.step() (r.iteration, r.losses)
    snap = session.snapshot()                        # FieldSnapshot, renders without the lock
    out = snap.render(camera, "shaded", light_dir=ds.heldout.light_dir(0))
    #   {"image" [H,W,3] float32, "mask" [H,W] bool, "depth" [H,W] float32}: RenderSnapshot's
    #   contract, so studio.evaluation.scored_views(snap, ds.heldout) scores it
    V, F = session.mesh_world()                      # marching cubes, world units
    save_nerf_run(session, "runs/x", RunInfo(str(path), holdout=6))   # field.pt, mesh.ply, ...
    snap, config = load_nerf_run("runs/x")           # RunError naming the file if broken
    session.load_state_dict(torch.load("runs/x/session.pt", weights_only=False))  # --resume

``load_field(path)`` (:mod:`studio.nerf.field`) rebuilds the network from ``field.pt`` in a
process that never imports the training code; ``is_nerf_run(dir)`` tells NeRF run folders from
mesh ones. Names are imported lazily, so that ``import studio.nerf.field`` stays light.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "NerfConfig": "studio.nerf.config",
    "HashGridConfig": "studio.nerf.config",
    "FieldConfig": "studio.nerf.config",
    "MarchConfig": "studio.nerf.config",
    "OccupancyConfig": "studio.nerf.config",
    "NerfOptimConfig": "studio.nerf.config",
    "NerfLossConfig": "studio.nerf.config",
    "NerfMeshConfig": "studio.nerf.config",
    "NERF_PRESETS": "studio.nerf.config",
    "nerf_preset": "studio.nerf.config",
    "nerf_config_to_dict": "studio.nerf.config",
    "nerf_config_from_dict": "studio.nerf.config",
    "RadianceField": "studio.nerf.field",
    "save_field": "studio.nerf.field",
    "load_field": "studio.nerf.field",
    "read_field_checkpoint": "studio.nerf.field",
    "FieldSnapshot": "studio.nerf.render",
    "NerfSession": "studio.nerf.session",
    "NerfStepResult": "studio.nerf.session",
    "NerfError": "studio.nerf.session",
    "NERF_LOSS_TERMS": "studio.nerf.session",
    "save_nerf_run": "studio.nerf.run",
    "load_nerf_run": "studio.nerf.run",
    "is_nerf_run": "studio.nerf.run",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'studio.nerf' has no attribute {name!r}")
