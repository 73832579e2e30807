"""Procedural texture images (numpy, deterministic given a seed) and bilinear texture lookup.

Texture images are ``[h, w, 3]`` uint8, row 0 at the top. UV coordinates follow trimesh and
OBJ: ``(u, v) = (0, 0)`` is the *bottom*-left corner of the image, ``v`` grows upwards, and
coordinates outside [0, 1] repeat (the glTF default wrap mode).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def value_noise(rng: np.random.Generator, size: tuple[int, int], cells: int) -> np.ndarray:
    """[h, w] smooth noise in [0, 1]: a ``cells`` x ``cells`` random lattice, bicubically
    (smoothstep) interpolated and tiling seamlessly."""
    h, w = size
    lattice = rng.random((cells, cells))
    y = np.arange(h) * cells / h
    x = np.arange(w) * cells / w
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    fy, fx = y - y0, x - x0
    sy, sx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    y1, x1 = (y0 + 1) % cells, (x0 + 1) % cells
    a = lattice[y0][:, x0] * (1 - sx) + lattice[y0][:, x1] * sx
    b = lattice[y1][:, x0] * (1 - sx) + lattice[y1][:, x1] * sx
    return a * (1 - sy[:, None]) + b * sy[:, None]


def _voronoi(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Tiling Voronoi of jittered lattice points over the unit square.

    Args:
        x, y: [h, w] sample coordinates in [0, 1).

    Returns:
        the id of the nearest point and the gap ``d2 - d1`` (distance to the second nearest
        minus the nearest, in cell units: 0 on the facet borders), both [h, w].
    """
    jitter = rng.random((cells, cells, 2))
    gx, gy = x * cells, y * cells
    cx, cy = np.floor(gx).astype(int), np.floor(gy).astype(int)
    d1 = np.full(x.shape, np.inf)
    d2 = np.full(x.shape, np.inf)
    nearest = np.zeros(x.shape, dtype=np.int64)
    for oy in (-1, 0, 1):
        for ox in (-1, 0, 1):
            ix, iy = cx + ox, cy + oy
            jx, jy = ix % cells, iy % cells
            px, py = ix + jitter[jy, jx, 0], iy + jitter[jy, jx, 1]
            d = np.hypot(px - gx, py - gy)
            closer = d < d1
            d2 = np.where(closer, d1, np.minimum(d2, d))
            nearest = np.where(closer, jy * cells + jx, nearest)
            d1 = np.where(closer, d, d1)
    return nearest, d2 - d1


def foil_texture(seed: int, size: int = 256, color=(0.86, 0.66, 0.26)) -> np.ndarray:
    """Crinkled multi-layer-insulation foil: flat facets of random brightness (a noise-warped
    Voronoi pattern at two scales) separated by dark creases, tinting a base colour (gold by
    default; ``(0.78, 0.79, 0.82)`` gives silver). Tiles seamlessly.

    Returns:
        [size, size, 3] uint8.
    """
    rng = np.random.default_rng(seed)
    y, x = (np.mgrid[0:size, 0:size] + 0.5) / size
    # domain warp: bends the straight Voronoi borders into wrinkles
    wx = x + 0.08 * (value_noise(rng, (size, size), 5) - 0.5) + 0.02 * (value_noise(rng, (size, size), 16) - 0.5)
    wy = y + 0.08 * (value_noise(rng, (size, size), 5) - 0.5) + 0.02 * (value_noise(rng, (size, size), 16) - 0.5)
    wx, wy = wx % 1.0, wy % 1.0
    shade = np.ones((size, size))
    for cells, spread, width, depth in ((6, 0.6, 0.08, 0.4), (17, 0.35, 0.06, 0.15)):
        facet, gap = _voronoi(rng, wx, wy, cells)
        bright = 1 + spread * (rng.random(cells * cells) - 0.5)
        shade *= bright[facet] * (1 - depth * np.exp(-((gap / width) ** 2)))
    shade *= 0.92 + 0.16 * value_noise(rng, (size, size), 48)
    img = np.clip(shade[..., None] * np.asarray(color)[None, None], 0, 1)
    return np.round(img * 255).astype(np.uint8)


def solar_cell_texture(
    seed: int,
    cells: tuple[int, int] = (6, 14),
    cell_px: int = 24,
    line_px: int = 2,
    cell_color=(0.05, 0.09, 0.28),
    line_color=(0.62, 0.64, 0.68),
) -> np.ndarray:
    """A solar array face: dark blue cells with thin light grid lines and a frame.

    Args:
        cells: (rows, columns) of cells.
        cell_px: pixel pitch of one cell; ``line_px`` of it is grid line.

    Returns:
        [rows * cell_px + line_px, cols * cell_px + line_px, 3] uint8.
    """
    rng = np.random.default_rng(seed)
    rows, cols = cells
    h, w = rows * cell_px + line_px, cols * cell_px + line_px
    img = np.empty((h, w, 3))
    # per-cell tone variation (cells are cut from different wafers)
    tone = 0.85 + 0.3 * rng.random((rows, cols))
    yy, xx = np.mgrid[0:h, 0:w]
    r, c = np.minimum(yy // cell_px, rows - 1), np.minimum(xx // cell_px, cols - 1)
    img[:] = np.asarray(cell_color)[None, None] * tone[r, c][..., None]
    img *= 0.9 + 0.2 * value_noise(rng, (h, w), 32)[..., None]
    line = ((yy % cell_px) < line_px) | ((xx % cell_px) < line_px)
    img[line] = line_color
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def sample_texture(texture: Tensor, uv: Tensor) -> Tensor:
    """Bilinear texture lookup with repeat wrapping.

    Args:
        texture: [h, w, C] float texture image (row 0 at the top).
        uv: [P, 2] texture coordinates, (0, 0) = bottom-left corner of the image.

    Returns:
        [P, C] colours. Texel centres are at ``((j + 0.5) / w, 1 - (i + 0.5) / h)``, so a
        lookup there returns texel (i, j) exactly.
    """
    assert texture.dim() == 3, texture.shape
    assert uv.dim() == 2 and uv.shape[1] == 2, uv.shape
    h, w, C = texture.shape
    if len(uv) == 0:
        return texture.new_zeros(0, C)
    uv = uv.to(texture.dtype)
    uv = uv - torch.floor(uv)  # repeat
    # Pad one texel of wrap-around so that bilinear filtering across the seam wraps too.
    tex = torch.cat([texture[-1:], texture, texture[:1]], 0)
    tex = torch.cat([tex[:, -1:], tex, tex[:, :1]], 1)
    x = (uv[:, 0] * w + 1) / (w + 2) * 2 - 1  # align_corners=False coordinates of the padded image
    y = ((1 - uv[:, 1]) * h + 1) / (h + 2) * 2 - 1
    grid = torch.stack([x, y], -1)[None, None]  # [1, 1, P, 2]
    out = torch.nn.functional.grid_sample(
        tex.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out[0, :, 0].T
