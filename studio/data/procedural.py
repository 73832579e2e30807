"""Procedural objects built in code, as meshes only: a satellite (the default scene rendered from
it, and cached, is :mod:`studio.data.default_scene`).

The satellite (units: metres, bus centred at the origin, +z towards the dish) is a trimesh
``Scene`` of textured parts, the same kind of object ``trimesh.load`` returns for a GLB, so
:mod:`studio.data.synth` renders it through the same path as a file (and it can be exported
with ``satellite().export("satellite.glb")``):

- bus: a 1.2 x 1.2 x 1.6 m box wrapped in crinkled gold foil (+-x, +-z) and silver foil
  (+-y, the faces that carry the arrays);
- two solar arrays (2.2 x 1.1 m, 4 cm thick) on short booms along +-y: dark blue cells with
  thin grid lines on the +x face, a light kapton back;
- a parabolic high-gain dish (0.55 m rim radius, focal length 0.3 m; an open paraboloid of
  revolution, shaded double-sided) on a strut above the bus, tilted 25 deg towards +x, with
  its feed on a thin support at the focus;
- an antenna mast (2 cm radius, 1 m) below the bus, off the axis.

The dish tilt and the off-axis mast break the symmetries, so every pose is distinguishable.
The seed only changes the texture noise; the geometry is fixed. Everything is deterministic.
"""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from studio.data.textures import foil_texture, solar_cell_texture

GOLD = (0.86, 0.66, 0.26)
SILVER = (0.78, 0.79, 0.82)


# ----------------------------------------------------------------------------- primitives
def _quad(corner, du, dv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One rectangle (2 triangles) with UV (0,0) at ``corner``; the normal is ``du x dv``.

    Seen from the side the normal points to, ``du`` is right and ``dv`` is up, so the texture
    appears unmirrored.
    """
    c, du, dv = (np.asarray(a, dtype=np.float64) for a in (corner, du, dv))
    v = np.stack([c, c + du, c + du + dv, c + dv])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)
    return v, f, uv


def _box_faces(center, size) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The six faces of an axis-aligned box, keyed "+x", "-x", ..., each with its own vertices
    (so the normals are flat) and a [0, 1]^2 UV square. Outward counter-clockwise winding."""
    c, h = np.asarray(center, dtype=np.float64), np.asarray(size, dtype=np.float64) / 2
    e = np.eye(3)
    faces = {}
    for k, axis in enumerate("xyz"):
        a, b = (k + 1) % 3, (k + 2) % 3  # e_a x e_b = e_k
        for s in (1, -1):
            if s < 0:
                a, b = b, a
            du, dv = 2 * h[a] * e[a], 2 * h[b] * e[b]
            corner = c + s * h[k] * e[k] - h[a] * e[a] - h[b] * e[b]
            faces[("+" if s > 0 else "-") + axis] = _quad(corner, du, dv)
    return faces


def _concat(pieces) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    vs, fs, uvs, n = [], [], [], 0
    for v, f, uv in pieces:
        vs.append(v)
        fs.append(f + n)
        uvs.append(uv)
        n += len(v)
    uv = None if any(u is None for u in uvs) else np.concatenate(uvs)
    return np.concatenate(vs), np.concatenate(fs), uv


def _frame(axis) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``axis`` to a right-handed orthonormal frame."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, axis)
    x /= np.linalg.norm(x)
    return x, np.cross(axis, x)


def _cylinder(p0, p1, radius: float, sections: int = 16) -> tuple[np.ndarray, np.ndarray, None]:
    """A capped cylinder from ``p0`` to ``p1``: a smooth side and flat caps (separate vertices)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    x, y = _frame(p1 - p0)
    ang = 2 * np.pi * np.arange(sections) / sections
    ring = radius * (np.cos(ang)[:, None] * x + np.sin(ang)[:, None] * y)  # [S, 3]
    i = np.arange(sections)
    j = (i + 1) % sections
    side_v = np.concatenate([p0 + ring, p1 + ring])
    side_f = np.concatenate([np.stack([i, j, sections + j], 1), np.stack([i, sections + j, sections + i], 1)])
    top_v = np.concatenate([p1[None], p1 + ring])
    top_f = np.stack([np.zeros_like(i), 1 + i, 1 + j], 1)
    bot_v = np.concatenate([p0[None], p0 + ring])
    bot_f = np.stack([np.zeros_like(i), 1 + j, 1 + i], 1)
    v, f, _ = _concat([(side_v, side_f, None), (top_v, top_f, None), (bot_v, bot_f, None)])
    return v, f, None


def _paraboloid(radius: float, focal: float, rings: int = 10, sections: int = 32):
    """An open dish ``z = r^2 / (4 focal)`` for r <= radius, vertex at the origin, opening to +z.

    Winding makes the normal point into the bowl (+z at the vertex). Returns (V, F, UV) with a
    planar UV projection.
    """
    r = radius * np.arange(1, rings + 1) / rings
    ang = 2 * np.pi * np.arange(sections) / sections
    rr, aa = np.meshgrid(r, ang, indexing="ij")  # [rings, sections]
    ring_v = np.stack([rr * np.cos(aa), rr * np.sin(aa), rr**2 / (4 * focal)], -1).reshape(-1, 3)
    v = np.concatenate([np.zeros((1, 3)), ring_v])
    idx = 1 + np.arange(rings * sections).reshape(rings, sections)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.zeros(sections, dtype=np.int64), idx[0], nxt[0]], 1)]
    for k in range(rings - 1):
        a, b, c, d = idx[k], nxt[k], nxt[k + 1], idx[k + 1]
        faces += [np.stack([a, d, c], 1), np.stack([a, c, b], 1)]
    f = np.concatenate(faces)
    uv = 0.5 + 0.5 * v[:, :2] / radius
    return v, f, uv


def _rotation(axis, angle_deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.radians(angle_deg), axis)[:3, :3]


# ------------------------------------------------------------------------------ the object
def _material(name: str, color, metallic: float, roughness: float, texture: np.ndarray | None = None):
    factor = np.round(np.append(np.asarray(color, dtype=np.float64), 1.0) * 255).astype(np.uint8)
    return trimesh.visual.material.PBRMaterial(
        name=name,
        baseColorFactor=[255, 255, 255, 255] if texture is not None else factor,
        baseColorTexture=None if texture is None else Image.fromarray(texture),
        metallicFactor=metallic,
        roughnessFactor=roughness,
        doubleSided=True,
    )


def satellite_parts(seed: int = 0) -> list[dict]:
    """The satellite as plain arrays: one dict per part with ``name``, ``vertices`` [V, 3],
    ``faces`` [F, 3] (int64), ``uv`` [V, 2] or None, ``texture`` [h, w, 3] uint8 or None,
    ``color`` (RGB in [0, 1]), ``metallic``, ``roughness``."""
    gold, silver = foil_texture(seed, color=GOLD), foil_texture(seed + 1, color=SILVER)
    cells = solar_cell_texture(seed + 2, cells=(6, 12))
    parts: list[dict] = []

    def add(name, geom, color=(1, 1, 1), metallic=0.0, roughness=0.5, texture=None):
        v, f, uv = geom
        parts.append(dict(name=name, vertices=v, faces=f, uv=uv if texture is not None else None,
                          texture=texture, color=tuple(color), metallic=metallic, roughness=roughness))

    bus = _box_faces((0, 0, 0), (1.2, 1.2, 1.6))
    add("bus_gold_foil", _concat([bus[k] for k in ("+x", "-x", "+z", "-z")]), metallic=1.0, roughness=0.35, texture=gold)
    add("bus_silver_foil", _concat([bus["+y"], bus["-y"]]), metallic=1.0, roughness=0.3, texture=silver)

    booms, fronts, backs, edges = [], [], [], []
    for s in (1, -1):
        booms.append(_concat(_box_faces((0, s * 0.8, 0), (0.06, 0.4, 0.06)).values()))
        wing = _box_faces((0, s * 2.1, 0), (0.04, 2.2, 1.1))
        fronts.append(wing["+x"])
        backs.append(wing["-x"])
        edges += [wing[k] for k in ("+y", "-y", "+z", "-z")]
    add("solar_array_cells", _concat(fronts), metallic=0.0, roughness=0.25, texture=cells)
    add("solar_array_back", _concat(backs), color=(0.80, 0.76, 0.62), roughness=0.8)
    add("solar_array_frame", _concat(edges), color=(0.55, 0.55, 0.58), metallic=1.0, roughness=0.4)
    add("booms", _concat(booms), color=(0.6, 0.6, 0.62), metallic=1.0, roughness=0.4)

    # Dish assembly, built at the origin pointing +z, then tilted about y and put on the strut.
    R_tilt = _rotation([0, 1, 0], 25.0)
    base = np.array([0.0, 0.0, 1.0])

    def place(geom):
        v, f, uv = geom
        return base + v @ R_tilt.T, f, uv

    add("dish_strut", _cylinder((0, 0, 0.8), base, 0.05, 12), color=(0.6, 0.6, 0.62), metallic=1.0, roughness=0.4)
    add("dish", place(_paraboloid(0.55, 0.3)), color=(0.9, 0.9, 0.88), roughness=0.6)
    add("dish_feed_support", place(_cylinder((0, 0, 0), (0, 0, 0.27), 0.015, 8)), color=(0.7, 0.7, 0.7), roughness=0.5)
    add("dish_feed", place(_concat(_box_faces((0, 0, 0.3), (0.07, 0.07, 0.07)).values())), color=(0.85, 0.85, 0.85), roughness=0.5)
    add("antenna_mast", _cylinder((0.35, 0.35, -0.8), (0.35, 0.35, -1.8), 0.02, 10), color=(0.7, 0.7, 0.72), metallic=1.0, roughness=0.3)
    return parts


def satellite(seed: int = 0) -> trimesh.Scene:
    """The procedural satellite as a trimesh Scene of textured parts (PBR materials)."""
    scene = trimesh.Scene()
    for p in satellite_parts(seed):
        mat = _material(p["name"], p["color"], p["metallic"], p["roughness"], p["texture"])
        visual = trimesh.visual.TextureVisuals(uv=p["uv"], material=mat)
        mesh = trimesh.Trimesh(p["vertices"], p["faces"], visual=visual, process=False)
        scene.add_geometry(mesh, geom_name=p["name"], node_name=p["name"])
    return scene


PROCEDURAL = {"satellite": satellite}
"""Procedural objects by name (``synth --procedural NAME``): name -> ``f(seed) -> trimesh.Scene``."""


def procedural_scene(name: str, seed: int = 0) -> trimesh.Scene:
    if name not in PROCEDURAL:
        raise ValueError(f"unknown procedural object {name!r}; available: {', '.join(sorted(PROCEDURAL))}")
    return PROCEDURAL[name](seed)
