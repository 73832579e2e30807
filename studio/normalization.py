"""The world <-> normalized coordinate map both methods optimize in, and the default light.

Like NDS, every method runs in a normalized space where the dataset's bounding box becomes a
cube centred at 0 with half side 1 (a uniform scale, so angles and intrinsics are unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from studio.cameras import Cameras


@dataclass
class Normalization:
    """World <-> normalized space: ``X_world = scale * X_norm + center``."""

    center: Tensor  # [3]
    scale: float

    @staticmethod
    def from_bbox(bbox: Tensor) -> "Normalization":
        bbox = bbox.double()
        return Normalization(((bbox[0] + bbox[1]) / 2).float(), float((bbox[1] - bbox[0]).max() / 2))

    def to_world(self, V: Tensor) -> Tensor:
        return V * self.scale + self.center.to(V)

    def to_norm(self, V: Tensor) -> Tensor:
        return (V - self.center.to(V)) / self.scale

    def as_dict(self) -> dict:
        """``{"center": [x, y, z], "scale": s}``: how run folders record it."""
        return {"center": [float(c) for c in self.center.cpu().tolist()], "scale": float(self.scale)}

    @staticmethod
    def from_dict(d: dict) -> "Normalization":
        import torch

        return Normalization(torch.tensor(d["center"], dtype=torch.float32), float(d["scale"]))

    def cameras(self, cams: Cameras) -> Cameras:
        """The same cameras seeing normalized points: ``t' = (R c + t) / s``."""
        c = self.center.to(cams.t)
        t = (cams.R @ c + cams.t) / self.scale
        return Cameras(cams.K, cams.R, t, cams.width, cams.height)


HEADLIGHT = (0.0, 0.0, -1.0)
"""Camera-axes light direction towards the viewer (the fallback of light-aware shaders)."""
