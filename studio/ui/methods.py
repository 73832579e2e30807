"""What the studio's runner needs to know about a training method, behind one small interface.

The runner (``studio/ui/runner.py``) drives any session that has ``step()``, a re-entrant
``lock``, ``iteration``, ``state.iterations``, ``history``, ``polish_pending``,
``snapshot()``, ``state_dict()`` / ``load_state_dict()``, ``last_views``, ``messages``, ``log``
and ``profiler``: :class:`~studio.nds.session.ReconstructionSession` (the mesh method) and
:class:`~studio.nerf.session.NerfSession` (the volumetric baseline) both do. What differs lives
in a :class:`Method`:

- **the mesh the view shows.** The mesh method's mesh *is* the model: cheap to read, new after
  every step (:class:`MeshMethod` publishes it at ``mesh_hz``). A radiance field's mesh is a
  marching-cubes pass of seconds (``NerfSession.mesh_world``), so :class:`NerfMethod` extracts
  it every ``RunnerOptions.mesh_every`` iterations, at completion and on request, and says
  whether the current one is extracted already (``mesh_current``: the autosave by time waits for
  one, since writing a NeRF run folder needs the mesh of its iteration);
- **render snapshots:** the network that is copied into the runner's pooled snapshot buffers
  (``module``: the shader, or the field) and the snapshot built around such a copy;
- **reset, steering and run folders:** reset (the mesh session's own; a field goes back to
  its state when the runner took it), the loss weights and learning rates a panel steers, and
  the run-folder writer (``studio.trainer.write_run``, the one ``reconstruct`` uses).

Every method here that touches the model takes ``session.lock`` (re-entrant) itself or is
called by the runner with it held; none takes the runner's own locks.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch

from studio.runfolder import RunFolder, RunInfo
from studio.trainer import write_run


class Method:
    """The method-specific part of the runner (see the module doc); one per runner."""

    name = "method"
    loss_terms: tuple[str, ...] = ()
    """Keys of ``session.history`` the loss plot shows."""
    loss_title = "losses"
    live_mesh = True
    """Whether the mesh follows every step (cheap to read) rather than being extracted."""
    reset_label = "Reset"
    run_files = ""
    """The files "Save run" writes, for the notice."""

    def __init__(self, session, options=None) -> None:
        self.session = session
        self.options = options
        """The runner's :class:`~studio.ui.runner.RunnerOptions` (read live: ``mesh_hz``, ``mesh_every``)."""

    def start(self) -> None:
        """Called from the thread that starts the runner, before its threads run."""

    # ------------------------------------------------------------------ the mesh of the view
    def mesh_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The mesh to publish, world units: (V [V, 3] float32, F [F, 3] int32); may be empty."""
        return self.session.mesh_world()

    def topology(self) -> int:
        """Changes whenever the published faces may change (the view then sends the whole mesh)."""
        raise NotImplementedError

    def publish_due(self, published, now: float, force: bool) -> bool:
        """After a step (lock held): whether to publish a new mesh now."""
        raise NotImplementedError

    def stale(self, published) -> bool:
        """While nothing trains: whether ``published`` no longer shows the model (re-publish it)."""
        return published.iteration != self.session.iteration

    def mesh_current(self) -> bool:
        """Whether ``mesh_world()`` of the current iteration is at hand without new work."""
        return True

    # ------------------------------------------------------------------ render snapshots
    def module(self) -> torch.nn.Module:
        """The live network that pooled snapshots copy (lock held)."""
        raise NotImplementedError

    def snapshot(self, module: torch.nn.Module):
        """A render snapshot (``RenderSnapshot.render``'s contract) around ``module``, a pooled
        copy of :meth:`module` (lock held)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ steering, run folders
    def reset(self) -> None:
        raise NotImplementedError

    def remesh(self) -> bool:
        """Remesh now; False when refused (or the method has no mesh to remesh)."""
        self.session.log(f"remeshing does not apply to the {self.name} method")
        return False

    def set_weight(self, key: str, value: float) -> None:
        raise NotImplementedError

    def set_lr(self, **rates: float | None) -> None:
        raise NotImplementedError

    def set_remesh(self, schedule: tuple[int, ...] | None = None, edge_length_factor: float | None = None) -> None:
        raise ValueError(f"remeshing does not apply to the {self.name} method")

    def save(self, out: str | Path, info: RunInfo) -> Path:
        """Write the run folder (``studio.trainer.write_run``: the writer ``reconstruct`` uses)."""
        write_run(self.session, RunFolder(out), info)
        return Path(out)

    def load_state(self, state: dict) -> None:
        """Continue from a ``session.pt`` state (lock held)."""
        self.session.load_state_dict(state)

    def status(self) -> str:
        """One line about the model for the "Run" panel."""
        return ""


class MeshMethod(Method):
    """Neural Deferred Shading (:class:`~studio.nds.session.ReconstructionSession`)."""

    name = "mesh"
    loss_title = "losses (terms unweighted, total weighted)"
    reset_label = "Reset to the initial mesh"
    run_files = "mesh.ply, shader.pt, config.json, losses.csv, session.pt"

    def __init__(self, session, options=None) -> None:
        from studio.nds.snapshot import LOSS_TERMS

        super().__init__(session, options)
        self.loss_terms = LOSS_TERMS

    def start(self) -> None:
        from studio.geometry.remesh import init_pymeshlab

        init_pymeshlab()  # from this thread, before a remesh in the training thread loads it

    def topology(self) -> int:
        return self.session.topology_version

    def publish_due(self, published, now: float, force: bool) -> bool:
        hz = self.options.mesh_hz if self.options is not None else 4.0
        return (force or published is None or self.session.topology_version != published.topology
                or now - published.time >= 1.0 / hz)

    def module(self) -> torch.nn.Module:
        return self.session.shader

    def snapshot(self, module: torch.nn.Module):
        from studio.nds.snapshot import RenderSnapshot

        s = self.session  # session.vertices is a new tensor every call and faces are replaced, never edited
        return RenderSnapshot(s.vertices, s.faces, module, s.norm, s.precision, s.light_camera, s.neighbors)

    def reset(self) -> None:
        self.session.reset()

    def remesh(self) -> bool:
        return self.session.remesh()

    def set_weight(self, key: str, value: float) -> None:
        self.session.set_weight(key, value)

    def set_lr(self, vertices: float | None = None, shader: float | None = None) -> None:
        self.session.set_lr(vertices=vertices, shader=shader)

    def set_remesh(self, schedule: tuple[int, ...] | None = None, edge_length_factor: float | None = None) -> None:
        self.session.set_schedule(remesh_at=schedule, edge_length_factor=edge_length_factor)

    def status(self) -> str:
        s = self.session
        return f"{len(s.faces):,} faces · {s.remesh_count} remeshes"


class NerfMethod(Method):
    """The radiance field (:class:`~studio.nerf.session.NerfSession`).

    Args:
        session: the field's session.
        options: the runner's options (``mesh_every``).
        mesh: (V, F) world-unit mesh of the session's current iteration when it is known
            already (an inspected run folder's ``mesh.ply``): shown without marching cubes.
    """

    name = "nerf"
    loss_title = "NeRF: loss terms, batch PSNR (dB), samples and evaluations per ray"
    live_mesh = False
    reset_label = "Reset to the initial field"
    run_files = "field.pt, mesh.ply, config.json, losses.csv, session.pt"

    def __init__(self, session, options=None, mesh: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        from studio.nerf.session import NERF_LOSS_TERMS

        super().__init__(session, options)
        self.loss_terms = NERF_LOSS_TERMS
        self._initial = session.state_dict()  # what "Reset" returns to (a deep copy)
        self._generation = 0  # +1 on reset / load: a cached mesh of an equal iteration is not this one's
        self._extractions = 0
        self._mesh: tuple[tuple[int, int], np.ndarray, np.ndarray] | None = None
        if mesh is not None:
            self._store(np.asarray(mesh[0], np.float32), np.asarray(mesh[1], np.int32))

    def _key(self) -> tuple[int, int]:
        return (self._generation, int(self.session.iteration))

    def _store(self, V: np.ndarray, F: np.ndarray) -> None:
        self._mesh = (self._key(), V, F)
        self._extractions += 1

    def mesh_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The marching-cubes mesh of this iteration (extracted once; empty before training)."""
        s = self.session
        with s.lock:
            if not self.mesh_current():
                if s.iteration == 0:  # an untrained field has no surface to extract
                    V, F = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
                else:
                    V, F = s.mesh_world()
                self._store(V, F)
            return self._mesh[1], self._mesh[2]

    def mesh_current(self) -> bool:
        return self._mesh is not None and self._mesh[0] == self._key()

    def topology(self) -> int:
        return self._extractions

    def publish_due(self, published, now: float, force: bool) -> bool:
        every = int(getattr(self.options, "mesh_every", 250) or 0)
        it = self.session.iteration
        return published is None or (every > 0 and it % every == 0 and it != published.iteration)

    def stale(self, published) -> bool:
        return False  # refreshed on its schedule, at completion and on request, not per step

    def module(self) -> torch.nn.Module:
        return self.session.field

    def snapshot(self, module: torch.nn.Module):
        # the grid copied by the session (the live grid's in-place updates do not reach it)
        return self.session.snapshot(module)

    def reset(self) -> None:
        with self.session.lock:
            live = copy.deepcopy(self.session.state)  # the user's live settings outlast a reset
            self.session.load_state_dict(copy.deepcopy(self._initial))
            self.session.state = live
            self._generation += 1

    def load_state(self, state: dict) -> None:
        with self.session.lock:
            self.session.load_state_dict(state)
            self._generation += 1

    def set_weight(self, key: str, value: float) -> None:
        self.session.set_weight(key, value)

    def set_lr(self, lr: float | None = None, lr_final: float | None = None, **_unused: Any) -> None:
        """The schedule's peak (after warm-up) and final learning rates (``NerfSession.lr_at``)."""
        self.session.set_schedule(lr=lr, lr_final=lr_final)

    def status(self) -> str:
        s = self.session
        faces = len(self._mesh[2]) if self._mesh is not None else 0
        return f"radiance field · learning rate {s.lr_at(s.iteration):.3g} · mesh {faces:,} faces"


def method_for(session, options=None) -> Method:
    """The :class:`Method` of a session: :class:`NerfMethod` for a ``NerfSession``, else :class:`MeshMethod`."""
    from studio.nerf.session import NerfSession

    if isinstance(session, NerfSession):
        return NerfMethod(session, options)
    return MeshMethod(session, options)
