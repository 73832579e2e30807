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
from studio.normalization import Normalization
from studio.poses.rotations import so3_exp

__all__ = ["corrected", "recentre_", "to_world"]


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
