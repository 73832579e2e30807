"""Synthetic multi-view datasets: render a textured mesh in satellite-like motion, NDS layout.

``python -m studio synth MESH --out DIR`` (or ``--procedural satellite``) renders truth images
the way passive imagery of an object in orbit looks (the LEO study in REFERENCE.md rendered
Hubble as 60 views of 256 x 256 "in poses representative of satellite motion relative to the
observer"):

- one directional light (the sun), Lambertian diffuse plus a Blinn-Phong highlight, a faint
  ambient term (earth-shine), black sky; textures sampled bilinearly at the interpolated UVs;
  open meshes are shaded double-sided (normals flipped towards the camera);
- supersampled antialiasing: rendered at ``supersample`` x the resolution and box-filtered;
- the mask (PNG alpha) is binary: 255 where the box-filtered coverage is >= 0.5, 0 elsewhere.
  The RGB channels keep the antialiased colour over black (also where alpha is 0).

Shading model, per pixel with albedo ``a = baseColorFactor * texture(uv) * vertex colour``,
unit normal ``n`` (flipped to face the camera), unit sun direction ``l``, view direction
``v``, half vector ``h``::

    rgb = a * (ambient + sun * max(n.l, 0)) + sun * specular * c_s * max(n.h, 0)^s * [n.l > 0]

where ``c_s`` is white for dielectrics and tends to the albedo for metals (glTF
``metallicFactor``; the diffuse term is kept for metals too, since a pure-metal model renders
brushed-metal parts black), and the exponent ``s`` comes from the glTF roughness
(``2 / r^4 - 2``, the Blinn-Phong equivalent of a GGX lobe, clipped to [4, 128]) unless
``shininess`` is given. Colours are used as stored (no colour management, no gamma).

Motion (all at constant rates: no acceleration, see ``trajectory``): the object's centre (the
centre of its bounding box) stays fixed in an inertial frame; the cameras written are the
observer's camera expressed in the object's own (mesh) coordinates, in the mesh's own units.

Written (the NDS layout that ``studio.data.load_dataset`` reads)::

    DIR/views/NNN.png        RGBA, alpha = mask
    DIR/views/NNN_k.txt      3x3 K (pixels; OpenCV, pixel (0, 0) = centre of the top-left pixel)
    DIR/views/NNN_r.txt      3x3 R_camera_world
    DIR/views/NNN_t.txt      3 values, X_camera = R X_world + t
    DIR/bbox.txt             2x3 mesh bounds padded by 5 % of the largest extent
    DIR/gt_mesh.ply          the merged mesh, in the cameras' coordinates
    DIR/poses.json           true cameras, object attitude, sun, trajectory parameters
    DIR/scene.json           render settings and the source
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Literal, Optional

import imageio.v3 as iio
import numpy as np
import torch
import trimesh
import tyro
from torch import Tensor

from studio.cameras import Cameras, intrinsics_from_fov
from studio.data.textures import sample_texture
from studio.render import interpolate_packed, rasterize

Trajectory = Literal["tumble", "orbit", "flyby"]


class SynthError(ValueError):
    """The input cannot be rendered; the message is one line and names the file."""


@dataclasses.dataclass
class SynthConfig:
    """Render a synthetic NDS-layout dataset of a mesh in satellite-like motion."""

    mesh: tyro.conf.Positional[Optional[Path]] = None
    """Mesh or scene file to render (GLB/glTF, OBJ+MTL, PLY, ...); or use --procedural."""
    procedural: Optional[str] = None
    """Built-in procedural object to render instead of a file ("satellite")."""
    out: Path = Path("synth")
    """Output folder (NDS layout)."""
    views: int = 60
    """Number of views (frames, one per time step)."""
    resolution: int = 256
    """Image width and height in pixels."""
    trajectory: Trajectory = "tumble"
    """tumble: the object spins about a fixed axis, the observer drifts; orbit: the observer circles; flyby: it passes on a line."""
    seed: int = 0
    """Seed of the random axes, phases and sun azimuth (and of procedural textures)."""
    fov: float = 25.0
    """Vertical field of view in degrees (narrow, telescope-like)."""
    fill: float = 0.8
    """Fraction of the image height the bounding sphere spans at the closest range."""
    supersample: int = 3
    """Antialiasing: render at this multiple of the resolution and box-filter down."""
    sun: float = 1.0
    """Sun intensity."""
    sun_phase: float = 45.0
    """Sun-object-observer (phase) angle in degrees, at mid-tumble, the first orbit view, the flyby's closest approach."""
    light_frame: Literal["inertial", "object", "camera"] = "inertial"
    """Sun fixed in the inertial frame (physical), on the object (static lighting, as NDS assumes) or to the camera."""
    specular: float = 0.25
    """Specular (Blinn-Phong) strength; 0 for purely diffuse."""
    shininess: Optional[float] = None
    """Blinn-Phong exponent for every part; None derives it from each material's roughness."""
    ambient: float = 0.03
    """Ambient light (earth-shine), as a fraction of the albedo."""
    tumble_turns: float = 1.0
    """tumble: turns the object makes over the whole sequence."""
    observer_arc: float = 20.0
    """tumble: degrees the observer moves around the object over the sequence."""
    flyby_half_angle: float = 50.0
    """flyby: the line of sight sweeps this many degrees either side of closest approach."""
    batch: int = 4
    """Views rasterized together (memory vs speed)."""


# ----------------------------------------------------------------------------- mesh input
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


# ------------------------------------------------------------------------------ rendering
@dataclasses.dataclass(frozen=True)
class Shading:
    """Light and material settings of ``render``."""

    sun: float = 1.0
    specular: float = 0.25
    ambient: float = 0.03


def render(
    mesh: RenderMesh,
    cameras: Cameras,
    light_dirs: Tensor,  # [N, 3] unit vectors towards the sun, world (mesh) frame
    shading: Shading = Shading(),
    supersample: int = 3,
    batch: int = 4,
) -> tuple[Tensor, Tensor]:
    """Render truth images.

    Returns:
        rgb: [N, H, W, 3] in [0, 1], antialiased over a black background.
        coverage: [N, H, W] fraction of each pixel's ``supersample^2`` samples that hit the mesh.
    """
    N = len(cameras)
    assert light_dirs.shape == (N, 3), light_dirs.shape
    W, H, s = cameras.width, cameras.height, int(supersample)
    big = cameras.scaled(W * s, H * s)
    V, Fc = mesh.vertices, mesh.faces
    near, far = big.near_far(mesh.bounds, margin=0.05)
    # geometric face normals decide which side of an open surface the camera sees
    fn = torch.cross(V[Fc[:, 1]] - V[Fc[:, 0]], V[Fc[:, 2]] - V[Fc[:, 0]], dim=-1)
    fn = torch.nn.functional.normalize(fn, dim=-1)
    attr = torch.cat([V, mesh.normals, mesh.uv, mesh.vertex_colors], -1)  # [V, 11]
    rgbs, covs = [], []
    with torch.no_grad():
        for i0 in range(0, N, batch):
            cam = big[list(range(i0, min(N, i0 + batch)))]
            B = len(cam)
            frags = rasterize(cam.project_clip(V, near[i0 : i0 + B], far[i0 : i0 + B]), Fc, (H * s, W * s))
            a = interpolate_packed(attr, frags, Fc)
            pos, nrm, uv, vcol = a[:, :3], a[:, 3:6], a[:, 6:8], a[:, 8:11]
            b = frags.pix_batch
            part = mesh.face_part[frags.pix_face]
            albedo = mesh.part_color[part] * vcol
            for k, tex in mesh.textures.items():
                sel = (part == k).nonzero()[:, 0]
                if len(sel):
                    albedo[sel] = albedo[sel] * sample_texture(tex, uv[sel])
            view = torch.nn.functional.normalize(cam.centers[b] - pos, dim=-1)
            n_geo = fn[frags.pix_face]
            n = torch.nn.functional.normalize(nrm, dim=-1)
            n = torch.where(n.norm(dim=-1, keepdim=True) > 0.5, n, n_geo)  # degenerate normals
            flip = torch.where((n_geo * view).sum(-1, keepdim=True) < 0, -1.0, 1.0)
            n = n * flip  # double-sided: the side facing the camera
            l = light_dirs[i0 : i0 + B].to(V.dtype)[b]
            ndl = (n * l).sum(-1, keepdim=True)
            diffuse = ndl.clamp(min=0)
            half = torch.nn.functional.normalize(l + view, dim=-1)
            ndh = (n * half).sum(-1, keepdim=True).clamp(min=0)
            spec = ndh ** mesh.part_shininess[part][:, None] * (ndl > 0)
            metal = mesh.part_metallic[part][:, None]
            spec_color = (1 - metal) + metal * albedo
            col = albedo * (shading.ambient + shading.sun * diffuse) + shading.sun * shading.specular * spec_color * spec
            img = frags.scatter(col.clamp(0, 1))  # [B, Hs, Ws, 3]
            cov = frags.mask.to(V.dtype)[..., None]
            both = torch.cat([img, cov], -1).permute(0, 3, 1, 2)
            small = torch.nn.functional.avg_pool2d(both, s).permute(0, 2, 3, 1)
            rgbs.append(small[..., :3])
            covs.append(small[..., 3])
    return torch.cat(rgbs), torch.cat(covs)


# ---------------------------------------------------------------------------- trajectories
def axis_angle(axis, angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _look_at(eye: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[N, 3, 3] R_camera_inertial for cameras at ``eye`` [N, 3] looking at the origin, ``up``
    [3] pointing to the top of the image (OpenCV axes: x right, y down, z forward)."""
    z = -eye / np.linalg.norm(eye, axis=-1, keepdims=True)
    x = np.cross(z, np.broadcast_to(up, z.shape))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def _random_frame(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (columns e1, e2, e3), via QR of a Gaussian matrix."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] = -q[:, 2]
    return q


@dataclasses.dataclass
class Motion:
    """Camera poses of a sequence and what produced them.

    The inertial frame is centred on the object's centre ``c``; the object's attitude
    ``R_inertial_object`` maps object (mesh) directions to inertial ones, so a mesh point X is
    at ``R_inertial_object (X - c)``. The cameras are in mesh coordinates.

    Attributes:
        R: [N, 3, 3] R_camera_world (world = mesh coordinates).
        t: [N, 3].
        times: [N] seconds (one frame per second).
        R_inertial_object: [N, 3, 3] object attitude.
        observer: [N, 3] observer position in the inertial frame.
        sun_inertial: [3] unit vector towards the sun, inertial frame.
        light_dirs: [N, 3] unit vectors towards the sun in mesh coordinates (per ``light_frame``).
        params: the trajectory parameters, JSON-ready.
    """

    R: np.ndarray
    t: np.ndarray
    times: np.ndarray
    R_inertial_object: np.ndarray
    observer: np.ndarray
    sun_inertial: np.ndarray
    light_dirs: np.ndarray
    params: dict


def trajectory(
    kind: Trajectory,
    n: int,
    center: np.ndarray,
    distance: float,
    seed: int = 0,
    sun_phase_deg: float = 45.0,
    light_frame: str = "inertial",
    tumble_turns: float = 1.0,
    observer_arc_deg: float = 20.0,
    flyby_half_angle_deg: float = 50.0,
) -> Motion:
    """Poses of an observer relative to an object, all motions at constant rates.

    - ``tumble``: the object spins about a fixed inertial axis at a constant rate (``tumble_turns``
      over the sequence) from a random attitude; the observer moves slowly on a great circle
      (``observer_arc_deg`` in all). The spin axis makes a random 45-90 deg angle with the mean
      line of sight, so the spin shows many sides.
    - ``orbit``: the object is still; the observer circles it once on a random great circle.
    - ``flyby``: the object is still; the observer moves on a straight line at constant
      velocity, ``distance`` away at closest approach (the middle frame), the line of sight
      sweeping +-``flyby_half_angle_deg``.

    The observer always looks at the object's centre, with image-up along the normal of its
    plane of motion (no roll). The camera in mesh coordinates is the observer's inertial camera
    composed with the object's attitude: ``R = R_camera_inertial R_inertial_object`` and
    ``t = t_inertial - R c``.
    """
    rng = np.random.default_rng(seed)
    E = _random_frame(rng)
    e1, e2, e3 = E[:, 0], E[:, 1], E[:, 2]
    i = np.arange(n, dtype=np.float64)
    times = i.copy()
    R_obj = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    params: dict = {"kind": kind, "seed": seed, "frames": n, "frame_interval_s": 1.0, "distance": distance}
    up = e3
    if kind == "tumble":
        arc = math.radians(observer_arc_deg)
        phi = (i / max(n - 1, 1) - 0.5) * arc
        observer = distance * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        beta, gamma = math.radians(rng.uniform(45, 90)), rng.uniform(0, 2 * math.pi)
        axis = math.cos(beta) * e1 + math.sin(beta) * (math.cos(gamma) * e2 + math.sin(gamma) * e3)
        omega = 2 * math.pi * tumble_turns / n  # rad per frame: frame n would repeat frame 0
        R0 = _random_frame(rng)
        R_obj = np.stack([axis_angle(axis, omega * k) @ R0 for k in i])
        mean_dir = e1
        params.update(
            spin_axis_inertial=axis.tolist(), spin_rate_deg_per_s=math.degrees(omega),
            spin_axis_to_line_of_sight_deg=math.degrees(beta), initial_attitude=R0.tolist(),
            observer_rate_deg_per_s=math.degrees(arc / max(n - 1, 1)), observer_plane_normal=e3.tolist(),
        )
    elif kind == "orbit":
        omega = 2 * math.pi / n
        phi = omega * i
        observer = distance * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        mean_dir = e1
        params.update(observer_rate_deg_per_s=math.degrees(omega), observer_plane_normal=e3.tolist())
    elif kind == "flyby":
        half = distance * math.tan(math.radians(flyby_half_angle_deg))
        s = (i / max(n - 1, 1) * 2 - 1) * half
        observer = distance * e1 + s[:, None] * e2
        mean_dir = e1
        params.update(
            closest_approach=(distance * e1).tolist(), velocity=(e2 * (2 * half / max(n - 1, 1))).tolist(),
            closest_approach_time_s=float((n - 1) / 2), observer_plane_normal=e3.tolist(),
        )
    else:
        raise ValueError(f"unknown trajectory {kind!r}; choose tumble, orbit or flyby")

    R_ci = _look_at(observer, up)  # [N, 3, 3] camera <- inertial
    t_ci = -np.einsum("nij,nj->ni", R_ci, observer)
    R = R_ci @ R_obj
    t = t_ci - np.einsum("nij,j->ni", R, center)

    # Sun: sun_phase from the mean observer direction, at a random azimuth about it.
    az = rng.uniform(0, 2 * math.pi)
    ph = math.radians(sun_phase_deg)
    sun = math.cos(ph) * mean_dir + math.sin(ph) * (math.cos(az) * np.cross(e3, mean_dir) + math.sin(az) * e3)
    sun /= np.linalg.norm(sun)
    if light_frame == "inertial":
        light = np.einsum("nji,j->ni", R_obj, sun)  # R_obj^T sun
    elif light_frame == "object":
        light = np.broadcast_to(R_obj[0].T @ sun, (n, 3)).copy()
    elif light_frame == "camera":
        sun_cam = R_ci[0] @ sun  # the first view's phase geometry, kept in every view
        light = np.einsum("nji,j->ni", R, sun_cam)
    else:
        raise ValueError(f"unknown light_frame {light_frame!r}")
    params.update(center=np.asarray(center).tolist())
    return Motion(R, t, times, R_obj, observer, sun, light, params)


def camera_distance(radius: float, fov_deg: float, fill: float) -> float:
    """Distance at which a sphere of ``radius`` spans ``fill`` of the image height."""
    half = math.atan(fill * math.tan(math.radians(fov_deg) / 2))
    return radius / math.sin(half)


# --------------------------------------------------------------------------------- output
_MAX_EDGE_PX = 8  # see subdivide_long_edges
_VIEW_FILE = re.compile(r"^\d+(\.png|_k\.txt|_r\.txt|_t\.txt)$")


def _validate(cfg: SynthConfig) -> None:
    if (cfg.mesh is None) == (cfg.procedural is None):
        raise SynthError("give exactly one of a mesh file or --procedural NAME (e.g. --procedural satellite)")
    checks = [
        (cfg.views >= 1, f"views must be >= 1, got {cfg.views}"),
        (cfg.resolution >= 8, f"resolution must be >= 8, got {cfg.resolution}"),
        (cfg.supersample >= 1, f"supersample must be >= 1, got {cfg.supersample}"),
        (0 < cfg.fov < 170, f"fov must be in (0, 170) degrees, got {cfg.fov}"),
        (0 < cfg.fill <= 1, f"fill must be in (0, 1], got {cfg.fill}"),
        (cfg.batch >= 1, f"batch must be >= 1, got {cfg.batch}"),
        (cfg.trajectory in ("tumble", "orbit", "flyby"), f"unknown trajectory {cfg.trajectory!r}"),
        (0 <= cfg.flyby_half_angle < 89, f"flyby_half_angle must be in [0, 89), got {cfg.flyby_half_angle}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise SynthError(msg)


def synthesize(cfg: SynthConfig) -> Path:
    """Render the dataset described by ``cfg`` into ``cfg.out`` and return that folder.

    Deterministic: the same config gives byte-identical files. Stale view files of an earlier
    run in ``out/views`` are removed.

    Raises:
        SynthError: invalid settings or an unreadable mesh (one line, naming the file).
    """
    _validate(cfg)
    if cfg.procedural is not None:
        from studio.data.procedural import procedural_scene

        try:
            scene = procedural_scene(cfg.procedural, cfg.seed)
        except ValueError as e:
            raise SynthError(str(e)) from e
        parts, source = load_parts(scene), f"procedural:{cfg.procedural}"
    else:
        parts, source = load_parts(cfg.mesh), str(cfg.mesh)
    V64 = np.concatenate([p.vertices for p in parts])
    lo, hi = V64.min(0), V64.max(0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(V64 - center, axis=1).max())
    if not np.isfinite(radius) or radius <= 0:
        raise SynthError(f"{source}: the mesh is degenerate (zero or non-finite extent)")
    dist = camera_distance(radius, cfg.fov, cfg.fill)
    res = cfg.resolution
    K = intrinsics_from_fov(cfg.fov, res, res).double().numpy()
    # no edge longer than _MAX_EDGE_PX supersampled pixels at the closest range
    mesh = merge_parts(parts, cfg.shininess, max_edge=_MAX_EDGE_PX * (dist - radius) / (K[1, 1] * cfg.supersample))
    motion = trajectory(
        cfg.trajectory, cfg.views, center, dist, cfg.seed, cfg.sun_phase, cfg.light_frame,
        cfg.tumble_turns, cfg.observer_arc, cfg.flyby_half_angle,
    )
    cams = Cameras(np.broadcast_to(K, (cfg.views, 3, 3)).copy(), motion.R, motion.t, res, res)
    rgb, cov = render(
        mesh, cams, torch.from_numpy(motion.light_dirs.astype(np.float32)),
        Shading(cfg.sun, cfg.specular, cfg.ambient), cfg.supersample, cfg.batch,
    )

    out = Path(cfg.out)
    vdir = out / "views"
    vdir.mkdir(parents=True, exist_ok=True)
    for f in vdir.iterdir():
        if f.is_file() and _VIEW_FILE.match(f.name):
            f.unlink()
    digits = max(3, len(str(cfg.views - 1)))
    rgb8 = (rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    alpha = np.where(cov.numpy() >= 0.5, 255, 0).astype(np.uint8)
    cam_list = []
    for k in range(cfg.views):
        name = f"{k:0{digits}d}"
        iio.imwrite(vdir / f"{name}.png", np.concatenate([rgb8[k], alpha[k][..., None]], -1))
        np.savetxt(vdir / f"{name}_k.txt", K)
        np.savetxt(vdir / f"{name}_r.txt", motion.R[k])
        np.savetxt(vdir / f"{name}_t.txt", motion.t[k])
        cam_list.append(dict(
            name=name, time=float(motion.times[k]), K=K.tolist(), R=motion.R[k].tolist(), t=motion.t[k].tolist(),
            R_inertial_object=motion.R_inertial_object[k].tolist(), observer_inertial=motion.observer[k].tolist(),
            light_dir=motion.light_dirs[k].tolist(),
        ))
    pad = 0.05 * float((hi - lo).max())
    np.savetxt(out / "bbox.txt", np.stack([lo - pad, hi + pad]))
    gt = trimesh.Trimesh(V64, np.concatenate(_offset_faces(parts)), process=False)
    gt.merge_vertices(merge_tex=True, merge_norm=True)
    gt.export(out / "gt_mesh.ply")
    poses = dict(
        convention="OpenCV: pixel ~ K (R X + t), R = R_camera_world, world = mesh coordinates; "
        "pixel (0, 0) = centre of the top-left pixel",
        width=res, height=res, trajectory=motion.params,
        sun=dict(direction_inertial=motion.sun_inertial.tolist(), frame=cfg.light_frame,
                 phase_deg=cfg.sun_phase, intensity=cfg.sun),
        cameras=cam_list,
    )
    (out / "poses.json").write_text(json.dumps(poses, indent=1) + "\n")
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items() if k != "out"}
    scene_info = dict(
        source=source, settings=settings,
        mesh=dict(parts=len(parts), faces=int(len(mesh.faces)), vertices=int(len(mesh.vertices)),
                  textured_parts=[mesh.names[i] for i in sorted(mesh.textures)],
                  bounds=[lo.tolist(), hi.tolist()], center=center.tolist(), radius=radius),
        camera=dict(distance=dist, fov_y_deg=cfg.fov, fill=cfg.fill),
        shading="rgb = albedo * (ambient + sun * max(n.l, 0)) + sun * specular * c_s * max(n.h, 0)^s; "
        "double-sided, no gamma, black background",
        antialiasing=f"{cfg.supersample}x{cfg.supersample} supersampling, box filter",
        mask="alpha = 255 where the box-filtered coverage >= 0.5, else 0",
        parts=[dict(name=p.name, faces=int(len(p.faces)), textured=p.texture is not None,
                    color=np.round(p.color, 6).tolist(), metallic=p.metallic, roughness=p.roughness,
                    shininess=float(mesh.part_shininess[i])) for i, p in enumerate(parts)],
    )
    (out / "scene.json").write_text(json.dumps(scene_info, indent=1) + "\n")
    return out


def _offset_faces(parts: list[Part]) -> list[np.ndarray]:
    out, n = [], 0
    for p in parts:
        out.append(p.faces + n)
        n += len(p.vertices)
    return out


def run_synth(cfg: SynthConfig) -> int:
    """CLI entry: render, print one summary line, return the exit code (1 on a clear error)."""
    t0 = time.perf_counter()
    try:
        out = synthesize(cfg)
    except SynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    what = cfg.mesh if cfg.procedural is None else f"procedural {cfg.procedural}"
    print(f"wrote {cfg.views} views ({cfg.resolution}x{cfg.resolution}, {cfg.trajectory}) of {what} "
          f"to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_synth(tyro.cli(SynthConfig)))
