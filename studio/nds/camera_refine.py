"""Per-view camera corrections optimized jointly with the mesh and the shader.

Where photos do not register through the mesh (DTU's scans, cameras recovered by structure from
motion: ``docs/appearance.md``), a few pixels of camera error blur every view's detail. As
nerfstudio's camera optimizer and BARF do, each training view gets a small correction applied on
the camera side, ``x_cam' = Exp(w) (R x + t) + tau`` with ``delta = (w, tau)`` (axis-angle in
radians, translation in normalized units), optimized by Adam beside the vertices and the shader
(``optim.lr_cameras``; 0 keeps the cameras fixed, as NDS does). The gauge (a rigid motion of all
cameras together, which the images cannot see) is held by keeping the corrections' mean at zero,
so held-out cameras of the same calibration stay in the frame of the refined ones.
"""

from __future__ import annotations

import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.method import fused_adam
from studio.normalization import Normalization
from studio.overrides import with_settings
from studio.poses.rotations import so3_exp

__all__ = ["CameraCorrections", "corrected", "for_dataset", "recentre_", "to_world"]


def corrected(cams: Cameras, delta: Tensor) -> Cameras:
    """Cameras (N views) with corrections ``delta`` [N, 6] (w, tau) applied on the camera side:
    ``R' = Exp(w) R``, ``t' = Exp(w) t + tau``. Differentiable with respect to ``delta``."""
    assert delta.shape == (len(cams), 6), (delta.shape, len(cams))
    Rd = so3_exp(delta[:, :3].to(cams.R.dtype))
    R = Rd @ cams.R
    t = (Rd @ cams.t[..., None])[..., 0] + delta[:, 3:].to(cams.t.dtype)
    return Cameras(cams.K, R, t, cams.width, cams.height)


@torch.no_grad()
def recentre_(delta: Tensor) -> Tensor:
    """Hold the gauge: subtract the mean correction from every view's, in place ([N, 6])."""
    delta.sub_(delta.mean(0, keepdim=True))
    return delta


def to_world(cams: Cameras, norm: Normalization) -> Cameras:
    """The inverse of :meth:`Normalization.cameras`: cameras of normalized points -> of world
    points (``t = s t' - R c``)."""
    c = norm.center.to(cams.t)
    t = norm.scale * cams.t - (cams.R @ c[:, None])[..., 0]
    return Cameras(cams.K, cams.R, t, cams.width, cams.height)


def for_dataset(config, ds) -> tuple[object, list[str]]:
    """``config`` (a ``ReconConfig``) with the settings that the dataset decides, and what was decided: cameras that
    ``studio poses`` recovered are refined with the mesh at ``optim.lr_cameras_recovered`` where
    ``optim.lr_cameras`` is 0. Idempotent (a run saved with the result resumes with it)."""
    o = config.optim
    if not (ds.cameras_recovered and o.lr_cameras == 0 and o.lr_cameras_recovered > 0):
        return config, []
    note = (f"cameras recovered from the images ({ds.root / 'pose_report.json'}): refined with the mesh "
            f"(optim.lr_cameras={o.lr_cameras_recovered:g}; --set optim.lr_cameras_recovered=0 keeps them as given)")
    return with_settings(config, {"optim.lr_cameras": o.lr_cameras_recovered}), [note]


class CameraCorrections:
    """The session's side of the corrections (a mixin of ``ReconstructionSession``): it needs
    ``cameras`` / ``cameras_world`` (N training views), ``n_views``, ``device``, ``norm`` and
    ``config.optim.lr_cameras``, and keeps ``camera_delta`` [N, 6] and ``camera_optimizer``."""

    def _new_camera_corrections(self) -> None:
        """Zero corrections [N, 6] of the training cameras, and their optimizer when refined."""
        self.camera_delta = torch.zeros(self.n_views, 6, device=self.device, requires_grad=True)
        lr = self.config.optim.lr_cameras
        self.camera_optimizer = fused_adam([self.camera_delta], lr) if lr > 0 else None

    def training_cameras(self, idx: Tensor | None = None) -> Cameras:
        """The training cameras (normalized space) the loss sees: as given, or with their
        corrections when ``optim.lr_cameras`` > 0 (differentiable in ``camera_delta``)."""
        cams = self.cameras if idx is None else self.cameras[idx]
        if self.camera_optimizer is None:
            return cams
        return corrected(cams, self.camera_delta if idx is None else self.camera_delta[idx])

    def training_cameras_world(self) -> Cameras:
        """The training cameras in world units, corrected (detached) when refined: what the
        texture stage bakes and fits with."""
        if self.camera_optimizer is None:
            return self.cameras_world
        with torch.no_grad():
            return to_world(self.training_cameras(), self.norm)
