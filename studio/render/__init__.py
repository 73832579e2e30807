"""Differentiable rasterizer in pure PyTorch (CPU and CUDA), split like nvdiffrast.

``rasterize`` -> ``interpolate`` / ``interpolate_packed`` -> ``antialias``.
"""

from studio.render.antialias import antialias, face_neighbors
from studio.render.interpolate import interpolate, interpolate_packed
from studio.render.rasterize import Fragments, rasterize

__all__ = ["Fragments", "antialias", "face_neighbors", "interpolate", "interpolate_packed", "rasterize"]
