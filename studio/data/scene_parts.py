"""Mesh input of ``studio synth``: a mesh file or scene read as material parts (:class:`Part`), and
the parts merged into one :class:`RenderMesh` (long edges subdivided) for
:func:`studio.data.truth_render.render`."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
import trimesh
from torch import Tensor


class SynthError(ValueError):
    """The input cannot be rendered; the message is one line and names the file."""


@dataclasses.dataclass
class Part:
    """One material group of a mesh, in world (mesh) coordinates.

    Attributes:
        name: node name.
        vertices: [V, 3] float64.
        faces: [F, 3] int64.
        normals: [V, 3] shading normals.
        uv: [V, 2] texture coordinates ((0, 0) = bottom-left of the image) or None.
        texture: [h, w, 3] uint8 base colour image or None.
        color: [3] base colour factor in [0, 1].
        vertex_colors: [V, 3] in [0, 1] or None.
        metallic: glTF metallic factor (tints the highlight).
        roughness: glTF roughness factor, or None if unknown.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    color: np.ndarray
    vertex_colors: np.ndarray | None
    metallic: float
    roughness: float | None


def _rgb01(c) -> np.ndarray:
    """A colour factor (uint8 0-255 or float 0-1, RGB or RGBA) -> [3] float in [0, 1]."""
    a = np.asarray(c)
    rgb = a.astype(np.float64).reshape(-1)[:3]
    return rgb / 255.0 if np.issubdtype(a.dtype, np.integer) or rgb.max(initial=0) > 1.0 else rgb


def _image_rgb(img) -> np.ndarray | None:
    if img is None:
        return None
    a = np.asarray(img.convert("RGB") if hasattr(img, "convert") else img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    return np.ascontiguousarray(a[..., :3]).astype(np.uint8)


def _part_from_trimesh(name: str, m: trimesh.Trimesh) -> Part:
    V = np.asarray(m.vertices, dtype=np.float64)
    F = np.asarray(m.faces, dtype=np.int64)
    N = np.asarray(m.vertex_normals, dtype=np.float64)
    uv = tex = vcol = None
    color, metallic, roughness = np.ones(3), 0.0, None
    vis = m.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        if isinstance(mat, trimesh.visual.material.PBRMaterial):
            tex = _image_rgb(mat.baseColorTexture)
            if mat.baseColorFactor is not None:
                color = _rgb01(mat.baseColorFactor)
            # glTF defaults: metallic 1, roughness 1
            metallic = 1.0 if mat.metallicFactor is None else float(mat.metallicFactor)
            roughness = 1.0 if mat.roughnessFactor is None else float(mat.roughnessFactor)
        elif mat is not None:  # SimpleMaterial (OBJ/MTL): Kd * map_Kd
            tex = _image_rgb(getattr(mat, "image", None))
            if getattr(mat, "diffuse", None) is not None:
                color = _rgb01(mat.diffuse)
            glossiness = getattr(mat, "glossiness", None)
            if glossiness is not None and float(glossiness) > 0:
                roughness = float((2.0 / (float(glossiness) + 2.0)) ** 0.25)
        if vis.uv is not None and len(vis.uv) == len(V):
            uv = np.asarray(vis.uv, dtype=np.float64)
        if uv is None:
            tex = None
    elif isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind is not None:
        if vis.kind == "face":  # split vertices so that each face keeps its own colour
            fc = np.asarray(vis.face_colors)[:, :3] / 255.0
            N = N[F].reshape(-1, 3)
            V = V[F].reshape(-1, 3)
            vcol = np.repeat(fc, 3, 0)
            F = np.arange(len(V), dtype=np.int64).reshape(-1, 3)
        else:
            vcol = np.asarray(vis.vertex_colors)[:, :3] / 255.0
    else:
        color = np.full(3, 0.7)
    return Part(name, V, F, N, uv, tex, color, vcol, metallic, roughness)


def load_parts(source: str | Path | trimesh.Scene | trimesh.Trimesh) -> list[Part]:
    """The triangle meshes of a file or scene, each node's transform applied, with materials.

    Args:
        source: a mesh/scene file (anything ``trimesh.load`` reads) or a trimesh object.

    Raises:
        SynthError: unreadable file or no triangles (the message names the file).
    """
    label = str(source) if isinstance(source, (str, Path)) else "<scene>"
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise SynthError(f"{path}: mesh file not found")
        try:
            scene = trimesh.load(path, force="scene", process=False)
        except Exception as e:  # trimesh raises many kinds
            msg = " ".join(str(e).split()) or type(e).__name__
            raise SynthError(f"{path}: cannot read the mesh ({msg})") from e
    elif isinstance(source, trimesh.Trimesh):
        scene = trimesh.Scene(source)
    else:
        scene = source
    parts = []
    for node in scene.graph.nodes_geometry:
        T, gname = scene.graph[node]
        g = scene.geometry.get(gname)
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        g = g.copy()
        g.apply_transform(T)
        parts.append(_part_from_trimesh(str(node), g))
    if not parts:
        raise SynthError(f"{label}: no triangle mesh in the file")
    return parts


@dataclasses.dataclass
class RenderMesh:
    """All parts merged into one triangle list, as torch tensors (float32)."""

    vertices: Tensor  # [V, 3]
    faces: Tensor  # [F, 3] int64
    normals: Tensor  # [V, 3]
    uv: Tensor  # [V, 2] (0 where untextured)
    vertex_colors: Tensor  # [V, 3] (1 where none)
    face_part: Tensor  # [F] part index
    part_color: Tensor  # [P, 3]
    part_metallic: Tensor  # [P]
    part_shininess: Tensor  # [P]
    textures: dict[int, Tensor]  # part index -> [h, w, 3] float in [0, 1]
    names: list[str]

    @property
    def bounds(self) -> Tensor:
        """[2, 3] min and max corners."""
        return torch.stack([self.vertices.min(0).values, self.vertices.max(0).values])


def _shininess(roughness: float | None, override: float | None) -> float:
    if override is not None:
        return float(override)
    r = 0.5 if roughness is None else max(float(roughness), 0.05)
    return float(np.clip(2.0 / r**4 - 2.0, 4.0, 128.0))


def subdivide_long_edges(
    attrs: np.ndarray, faces: np.ndarray, max_edge: float, max_faces: int = 1_000_000, max_iter: int = 12
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every edge longer than ``max_edge`` at its midpoint until none is left (conforming).

    Why: the rasterizer tests every pixel of a triangle's screen bounding box, and the long
    slivers of CAD-like models (a cylinder's sides) have boxes hundreds of times their area
    (Hubble: 1 % of the faces made 95 % of the candidates). Subdividing does not change the
    picture: every attribute is affine over a triangle, so the midpoints interpolate exactly.
    Both faces of a shared edge use the same midpoint, so no T-junctions (cracks) appear.

    Args:
        attrs: [V, C] vertex attributes, the first 3 columns the position.
        faces: [F, 3] int64, counter-clockwise.
        max_edge: longest edge allowed, in position units.
        max_faces: stop refining (leaving some edges long) once the mesh has this many faces.

    Returns:
        attrs [V', C], faces [F', 3] (same winding) and the original face of each new face [F'].
    """
    attrs = np.asarray(attrs, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    origin = np.arange(len(faces))
    for _ in range(max_iter):
        e = np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1)  # [F, 3, 2]
        length = np.linalg.norm(attrs[e[..., 0], :3] - attrs[e[..., 1], :3], axis=-1)  # [F, 3]
        long = length > max_edge
        if not long.any() or len(faces) >= max_faces:
            break
        key = np.sort(e[long], axis=-1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        mid_id = np.full(faces.shape, -1, dtype=np.int64)
        mid_id[long] = len(attrs) + inv.reshape(-1)
        attrs = np.concatenate([attrs, 0.5 * (attrs[uniq[:, 0]] + attrs[uniq[:, 1]])])
        n_long = long.sum(1)
        new_f, new_o = [faces[n_long == 0]], [origin[n_long == 0]]
        for k in (1, 2, 3):
            sel = np.nonzero(n_long == k)[0]
            if not len(sel):
                continue
            # rotate each face so that its pattern is canonical: k = 1: edge 0 (v0 v1) split;
            # k = 2: edges 0 and 1 split (edge 2 kept)
            if k == 1:
                shift = np.argmax(long[sel], axis=1)
            elif k == 2:
                shift = (np.argmin(long[sel], axis=1) + 1) % 3
            else:
                shift = np.zeros(len(sel), dtype=np.int64)
            order = (shift[:, None] + np.arange(3)[None]) % 3
            v = np.take_along_axis(faces[sel], order, 1)
            m = np.take_along_axis(mid_id[sel], order, 1)  # m[:, 0] on v0-v1, m[:, 1] on v1-v2, m[:, 2] on v2-v0
            v0, v1, v2, m01, m12, m20 = v[:, 0], v[:, 1], v[:, 2], m[:, 0], m[:, 1], m[:, 2]
            if k == 1:
                tris = [(v0, m01, v2), (m01, v1, v2)]
            elif k == 2:
                tris = [(m01, v1, m12), (v0, m01, m12), (v0, m12, v2)]
            else:
                tris = [(v0, m01, m20), (m01, v1, m12), (m20, m12, v2), (m01, m12, m20)]
            new_f += [np.stack(t, 1) for t in tris]
            new_o += [origin[sel]] * len(tris)
        faces, origin = np.concatenate(new_f), np.concatenate(new_o)
    return attrs, faces, origin


def merge_parts(parts: list[Part], shininess: float | None = None, max_edge: float | None = None) -> RenderMesh:
    """All parts as one :class:`RenderMesh`; edges longer than ``max_edge`` are subdivided
    (see :func:`subdivide_long_edges`)."""
    attrs, faces, face_part, n = [], [], [], 0
    textures = {}
    for i, p in enumerate(parts):
        nv = len(p.vertices)
        uv = p.uv if p.uv is not None else np.zeros((nv, 2))
        vc = p.vertex_colors if p.vertex_colors is not None else np.ones((nv, 3))
        attrs.append(np.concatenate([p.vertices, p.normals, uv, vc], 1))
        faces.append(p.faces + n)
        face_part.append(np.full(len(p.faces), i, dtype=np.int64))
        if p.texture is not None:
            textures[i] = torch.from_numpy(p.texture.astype(np.float32) / 255.0)
        n += nv
    A, F, FP = np.concatenate(attrs), np.concatenate(faces), np.concatenate(face_part)
    if max_edge is not None:
        A, F, origin = subdivide_long_edges(A, F, max_edge)
        FP = FP[origin]
    A = torch.from_numpy(A.astype(np.float32))
    return RenderMesh(
        vertices=A[:, :3].contiguous(),
        faces=torch.from_numpy(F),
        normals=A[:, 3:6].contiguous(),
        uv=A[:, 6:8].contiguous(),
        vertex_colors=A[:, 8:11].contiguous(),
        face_part=torch.from_numpy(FP),
        part_color=torch.tensor(np.stack([p.color for p in parts]), dtype=torch.float32),
        part_metallic=torch.tensor([p.metallic for p in parts], dtype=torch.float32),
        part_shininess=torch.tensor([_shininess(p.roughness, shininess) for p in parts], dtype=torch.float32),
        textures=textures,
        names=[p.name for p in parts],
    )
