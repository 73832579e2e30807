"""What changes while a mesh run goes, kept apart from the frozen recipe it started from.

A :class:`~studio.nds.config.ReconConfig` is the recipe: frozen, saved as ``config.json``, the
same at the end of a run as at its start. :class:`MeshRunState` holds the values that move
during the run: the studio's controls (iterations, the remesh schedule and edge factor, loss
weights, step sizes), the x4 weight multipliers after each remesh and a roll-back's halved step
sizes. It starts from the config (:meth:`MeshRunState.from_config`) and is saved in
``session.pt`` (:meth:`MeshRunState.as_dict`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from studio.nds.config import ReconConfig
from studio.nds.losses import LossWeights

# the fields a user sets as the recipe (a flag, --set) and may also change live; the rest
# (weights, step sizes) evolve with the run and always continue from the saved state
SCHEDULE = {"iterations": "optim.iterations", "remesh_at": "remesh.iterations", "edge_length_factor": "remesh.edge_length_factor"}


@dataclass
class MeshRunState:
    """The running values of a mesh session (see the module docstring)."""

    iterations: int
    """Iterations of the training phase (the polish and the texture follow)."""
    remesh_at: tuple[int, ...]
    """Iterations at which to remesh."""
    edge_length_factor: float
    """A remesh's target edge length as a fraction of the current mean edge length."""
    weights: LossWeights
    """Loss weights (the Laplacian and normal ones x ``remesh.*_factor`` after each remesh); frozen,
    so a change replaces the object (``dataclasses.replace``)."""
    lr_vertices: float
    """Adam step size of the vertex offsets (x ``remesh.lr_vertices_factor`` after each remesh)."""
    lr_shader: float
    """Adam step size of the shader (halved by a roll-back, like ``lr_vertices``)."""

    @classmethod
    def from_config(cls, cfg: ReconConfig) -> "MeshRunState":
        return cls(iterations=int(cfg.optim.iterations), remesh_at=tuple(cfg.remesh.iterations),
                   edge_length_factor=float(cfg.remesh.edge_length_factor), weights=cfg.weights,
                   lr_vertices=float(cfg.optim.lr_vertices), lr_shader=float(cfg.optim.lr_shader))

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["remesh_at"] = list(self.remesh_at)
        return d

    @classmethod
    def restore(cls, saved: dict, saved_config: ReconConfig, config: ReconConfig) -> "MeshRunState":
        """The state a session continues with from a ``session.pt`` dict ``saved``.

        ``saved_config`` is the config the state was saved under, ``config`` the one the session
        continues with. A schedule field (``SCHEDULE``) changed live before the save keeps its
        saved value; one left as its recipe said follows ``config``, so ``--resume --iterations
        N`` takes effect. Weights and step sizes continue from the save. A state saved before
        this class existed (top-level ``weights`` / ``lr_*`` keys) is read too.
        """
        d = dict(saved.get("state") or {})
        for k in ("weights", "lr_vertices", "lr_shader"):
            if k not in d and k in saved:
                d[k] = saved[k]
        then, now = cls.from_config(saved_config), cls.from_config(config)
        vals = {}
        for f in dataclasses.fields(cls):
            if f.name in SCHEDULE:
                live = d.get(f.name, getattr(then, f.name))
                live = tuple(live) if f.name == "remesh_at" else live
                vals[f.name] = live if live != getattr(then, f.name) else getattr(now, f.name)
            elif f.name == "weights":
                vals[f.name] = LossWeights(**d["weights"]) if "weights" in d else now.weights
            else:
                vals[f.name] = float(d.get(f.name, getattr(now, f.name)))
        return cls(**vals)
