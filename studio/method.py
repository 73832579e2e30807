"""What every training method's session is, as one :class:`Method` protocol, and the pieces
both methods share (written once here).

Two methods implement it: Neural Deferred Shading (:class:`studio.nds.session.ReconstructionSession`,
``method = "mesh"``) and the volumetric baseline (:class:`studio.nerf.session.NerfSession`,
``method = "nerf"``). :class:`studio.trainer.Trainer` drives any of them through training, the
polish and the run folder; the studio's runner (``studio/ui/runner.py``) wraps a trainer in a
thread, and what differs in the view (how the mesh is made, which panels steer it) is its
``studio.ui.methods`` adapter.
"""

from __future__ import annotations

import threading
from typing import Any, Callable, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.normalization import HEADLIGHT, Normalization


@runtime_checkable
class Method(Protocol):
    """A training session of one method: the contract the trainer, the runner and the run
    folders rely on. Everything that touches the model takes ``lock`` (re-entrant)."""

    method: Literal["mesh", "nerf"]
    """Which method: names the run folder's files (``shader.pt`` or ``field.pt``)."""
    lock: threading.RLock
    iteration: int
    config: Any
    """The recipe: the method's frozen dataclass config (``ReconConfig`` / ``NerfConfig``), the
    same at the end of a run as at its start; ``config.json`` records it."""
    state: Any
    """What changes while the run goes (``studio.nds.state.MeshRunState`` /
    ``studio.nerf.state.NerfRunState``), started from the config and saved in ``session.pt``;
    ``state.iterations`` is the training length."""
    history: dict[str, list[float]]
    """Per-iteration loss terms (``losses.csv``)."""
    messages: list[str]
    device: torch.device
    norm: Normalization
    last_views: list[int]

    def step(self) -> Any:
        """One training iteration; returns a result with ``iteration``, ``views``, ``losses``,
        ``seconds`` (the mesh method's also ``remeshed``)."""

    @property
    def polish_pending(self) -> bool:
        """Training is complete and a polish of its appearance is still to run."""

    def polish_step(self) -> float:
        """One polish step (only called while ``polish_pending``); returns its loss."""

    def snapshot(self) -> Any:
        """What renders the current model without the session (``render(camera, mode)``)."""

    def mesh_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The current mesh in world units: (V [V, 3] float32, F [F, 3] int32)."""

    def state_dict(self) -> dict:
        """A deep copy of everything needed to continue exactly (``session.pt``)."""

    def load_state_dict(self, state: dict, keep_settings: bool = False) -> None: ...

    def set_weight(self, key: str, value: float) -> None:
        """Set one running loss weight (``state``), between steps."""
        ...

    def set_schedule(self, iterations: int | None = None, **schedule: Any) -> None:
        """Change the training's length (and the method's own schedule settings) while it runs."""
        ...

    def log(self, msg: str) -> None: ...

    @property
    def light_camera(self) -> Tensor | None:
        """[3] the default light of novel views in camera axes; None without lights."""


def fused_adam(params, lr: float, **kwargs) -> torch.optim.Adam:
    """Adam with the fused kernel where it exists (CPU and CUDA float tensors, torch >= 2.4):
    one pass over each tensor instead of a dozen."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True, **kwargs)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, **kwargs)


def checked_lights(light_dirs: Tensor | None, n_views: int, device: torch.device, error: type[Exception]) -> Tensor:
    """[N, 3] unit light directions (world axes) on ``device``; ``error`` when not finite [N, 3]."""
    L = torch.as_tensor(light_dirs, dtype=torch.float32, device=device)
    if L.shape != (n_views, 3) or not bool(torch.isfinite(L).all()):
        raise error(f"light_dirs must be finite, [{n_views}, 3]; got {tuple(L.shape)}")
    return torch.nn.functional.normalize(L, dim=-1)


def mean_light_camera(cameras: Cameras, light_dirs: Tensor | None) -> Tensor | None:
    """[3] the training views' mean light direction in camera axes (unit): the light novel views
    get by default (the sun-observer geometry of the capture); the headlight when the lights
    come from all around; None without lights."""
    if light_dirs is None:
        return None
    lc = torch.nn.functional.normalize((cameras.R @ light_dirs[:, :, None])[..., 0].mean(0), dim=0)
    if not bool(torch.isfinite(lc).all()) or float(lc.norm()) < 0.5:
        lc = lc.new_tensor(HEADLIGHT)  # lights all around
    return lc


class MessageLog:
    """``log(msg)``: kept in ``messages`` and passed to the session's ``_log_fn``."""

    messages: list[str]
    _log_fn: Callable[[str], None] | None

    def log(self, msg: str) -> None:
        self.messages.append(msg)
        if self._log_fn is not None:
            self._log_fn(msg)
