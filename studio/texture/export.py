"""A textured mesh to take away: glTF binary, OBJ + MTL + PNG, and the view-dependent part.

``mesh.glb``: glTF 2.0, one mesh with positions, normals and texture coordinates, and a
metallic-roughness material (metallic 0, roughness 1) whose base-colour texture is the
appearance's ``base`` (the albedo plus the view term averaged over the training views that saw
each texel; the albedo when there is none) as an embedded 8-bit PNG (written by trimesh). ``mesh.obj`` + ``mesh.mtl`` + ``mesh.png``: the
same geometry and texture (``map_Kd``), written here so the three names are fixed. Both in the
mesh's units (the dataset's world units). The PNG holds the base colour in photo values (sRGB
as the camera wrote them), which is what glTF's ``baseColorTexture`` expects; a viewer lights
it with its own lights.

``appearance.pt``: what the files above cannot hold, in a self-describing dict that needs no
training code: ``kind`` ("studio.texture.appearance"), ``version``, the albedo at full
precision, the spherical-harmonics texture and its layout, the lighting scalars and the
conventions needed to evaluate them (see :data:`_LAYOUT`).

UVs: trimesh (like OBJ) puts the origin at the bottom-left of the image, ours (like glTF) at
the top-left (``studio.texture.sample``), so ``v`` is flipped on the way out and back in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from studio.geometry import vertex_normals
from studio.render import face_neighbors
from studio.texture.fit import Appearance, TexturedMesh

__all__ = ["load_appearance", "load_textured_mesh", "save_appearance", "write_textured_mesh"]

KIND = "studio.texture.appearance"
VERSION = 1
_LAYOUT = {
    "uv": "v down: texel (row i, col j) has its centre at ((j + 0.5) / W, (i + 0.5) / H), row 0 on top",
    "albedo": "[S, S, 3] base colour in [0, 1] (albedo under the lighting when lit)",
    "sh": "[S', S', 3K] real SH bands 1..sh_degree of the unit direction surface -> camera (world axes); "
          "channel 3k + c = basis k, colour c; basis order (0.488603 y, 0.488603 z, 0.488603 x, "
          "1.092548 xy, 1.092548 yz, 0.315392 (3z^2 - 1), 1.092548 xz, 0.546274 (x^2 - y^2))",
    "colour": "albedo * (ambient + diffuse * max(0, n . l)) + sum_k sh_k(d) * basis_k(d); "
              "unlit: albedo + sum_k ...; clamped to [0, 1]",
    "base": "[S, S, 3] or None: mesh.png's base colour, the albedo plus the view term averaged over the "
            "training views that saw each texel (what a viewer without the view term should show)",
    "lookup": "trilinear mip-mapped lookups (2x2 box pyramid), level of detail log2(max(s_max / A, s_min)) "
              "of the pixel footprint's singular values in texels, A = max_anisotropy; the SH texture "
              "shares the UVs",
}


def _png(albedo: Tensor):
    from PIL import Image

    a = (albedo.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    return Image.fromarray(a, mode="RGB")


TEXTURE_PNG = "mesh.png"
"""The texture's file name beside mesh.obj (mesh.mtl's ``map_Kd``)."""


def textured_files(mesh: TexturedMesh, app: Appearance) -> dict[str, bytes]:
    """The files of a textured mesh, by name: ``mesh.glb``, ``mesh.obj``, ``mesh.mtl``,
    ``mesh.png`` and ``appearance.pt`` (see the module doc). Run folders write them through
    ``studio.runfolder.RunFolder.write_textured``."""
    import io

    import trimesh
    from trimesh.visual.material import PBRMaterial

    V = mesh.vertices.detach().double().cpu().numpy()
    Fc = mesh.faces.detach().cpu().numpy()
    uv = mesh.uv.detach().double().cpu().numpy()
    N = mesh.normals.detach().double().cpu().numpy()
    uv_gl = np.stack([uv[:, 0], 1.0 - uv[:, 1]], -1)  # trimesh's (and OBJ's) origin: bottom-left
    img = _png(app.albedo if app.base is None else app.base)  # what a viewer without the view term shows
    material = PBRMaterial(name="texture", baseColorTexture=img, metallicFactor=0.0, roughnessFactor=1.0)
    tm = trimesh.Trimesh(V, Fc, vertex_normals=N, visual=trimesh.visual.TextureVisuals(uv=uv_gl, material=material),
                         process=False)
    png = io.BytesIO()
    img.save(png, format="PNG")
    lines = ["# studio.texture: textured mesh, world units", "mtllib mesh.mtl"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in V]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in uv_gl]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in N]
    lines.append("usemtl texture")
    lines += [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in Fc + 1]
    buf = io.BytesIO()
    torch.save(appearance_payload(app), buf)
    return {
        "mesh.glb": bytes(tm.export(file_type="glb")),
        "mesh.obj": ("\n".join(lines) + "\n").encode(),
        "mesh.mtl": f"newmtl texture\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {TEXTURE_PNG}\n".encode(),
        TEXTURE_PNG: png.getvalue(),
        "appearance.pt": buf.getvalue(),
    }


def write_textured_mesh(folder: str | Path, mesh: TexturedMesh, app: Appearance) -> dict[str, Path]:
    """Write :func:`textured_files` into ``folder`` (atomically, through ``RunFolder``).

    Returns:
        The paths written, by name ("glb", "obj", "mtl", "png", "appearance").
    """
    from studio.runfolder import RunFolder

    written = RunFolder(folder).write_textured(textured_files(mesh, app))
    keys = {"mesh.glb": "glb", "mesh.obj": "obj", "mesh.mtl": "mtl", TEXTURE_PNG: "png", "appearance.pt": "appearance"}
    return {keys[p.name]: p for p in written}


def appearance_payload(app: Appearance) -> dict:
    """``appearance.pt``'s self-describing dict (see the module doc); float16 textures."""
    f16 = lambda t: None if t is None else t.detach().to("cpu", torch.float16).contiguous()  # noqa: E731
    shading = app.shading
    return {
        "kind": KIND,
        "version": VERSION,
        "layout": _LAYOUT,
        "albedo_shape": list(app.albedo.shape),
        "albedo": f16(app.albedo),
        "sh_degree": int(app.sh_degree),
        "sh_shape": None if app.sh is None else list(app.sh.shape),
        "sh": f16(app.sh),
        "lighting": None if shading is None else {"ambient": shading[0], "diffuse": shading[1],
                                                  "logit": float(app.lighting.detach()[0])},
        "max_anisotropy": float(app.max_anisotropy),
        "base": f16(app.base),
    }


def save_appearance(path: str | Path, app: Appearance) -> None:
    """``appearance.pt`` (:func:`appearance_payload`) at ``path``, atomically."""
    from studio.checkpoint import atomic_torch_save

    atomic_torch_save(appearance_payload(app), Path(path))


def load_appearance(path: str | Path, device: str | torch.device = "cpu") -> Appearance:
    """Read ``appearance.pt`` (float32 textures on ``device``)."""
    d = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(d, dict) or d.get("kind") != KIND:
        raise ValueError(f"{path}: not a studio.texture appearance (kind {d.get('kind') if isinstance(d, dict) else None!r})")
    if int(d.get("version", 0)) > VERSION:
        raise ValueError(f"{path}: appearance version {d['version']} is newer than this code ({VERSION})")
    f32 = lambda t: None if t is None else t.to(device, torch.float32)
    light = d.get("lighting")
    return Appearance(
        albedo=f32(d["albedo"]),
        sh=f32(d.get("sh")),
        sh_degree=int(d.get("sh_degree", 0)),
        lighting=None if light is None else torch.tensor([float(light["logit"])], device=device),
        max_anisotropy=float(d.get("max_anisotropy", 1.0)),
        base=f32(d.get("base")),
    )


def load_textured_mesh(path: str | Path, device: str | torch.device = "cpu") -> tuple[TexturedMesh, Appearance]:
    """Read ``mesh.glb`` or ``mesh.obj`` (with its material) written by :func:`write_textured_mesh`
    (or any single-mesh file with a base-colour texture).

    Returns:
        The mesh (normals and adjacency from the vertices welded by position, so seams do not
        show) and an appearance holding the texture's base colour (8-bit) only; take
        :func:`load_appearance` for the rest.
    """
    import trimesh

    path = Path(path)
    tm = trimesh.load(str(path), force="mesh", process=False)
    if not isinstance(tm, trimesh.Trimesh) or not isinstance(tm.visual, trimesh.visual.TextureVisuals):
        raise ValueError(f"{path}: no textured triangle mesh")
    mat = tm.visual.material
    img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
    if img is None or tm.visual.uv is None:
        raise ValueError(f"{path}: the mesh has no base-colour texture or no texture coordinates")
    V = torch.as_tensor(np.asarray(tm.vertices), dtype=torch.float32, device=device)
    Fc = torch.as_tensor(np.asarray(tm.faces, dtype=np.int64), device=device)
    uv = np.asarray(tm.visual.uv, dtype=np.float64)
    uv = torch.as_tensor(np.stack([uv[:, 0], 1.0 - uv[:, 1]], -1), dtype=torch.float32, device=device)
    albedo = torch.as_tensor(np.array(img.convert("RGB")), device=device).float() / 255
    _, weld = torch.unique(V, dim=0, return_inverse=True)  # seam copies share their position exactly
    Fw = weld[Fc]
    Vw = torch.zeros(int(weld.max()) + 1, 3, device=device).index_copy(0, weld, V)
    normals = vertex_normals(Vw, Fw).index_select(0, weld)
    return TexturedMesh(V, Fc, uv, normals, face_neighbors(Fw)), Appearance(albedo)
