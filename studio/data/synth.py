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

Motion (see :func:`studio.data.motion.trajectory`; at constant rates except ``torque-free``, a free
rigid body's tumble): the object's centre (the centre of its bounding box; for ``torque-free``
its centre of mass) stays fixed in an inertial frame; the cameras
written are the observer's camera expressed in the object's own (mesh) coordinates, in the mesh's
own units.

The stages: :mod:`studio.data.scene_parts` reads the mesh into material parts and merges them,
:mod:`studio.data.motion` computes the trajectory and the sun, :mod:`studio.data.truth_render`
rasterizes and shades; this module validates the settings and writes the files.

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
import re
import time
from pathlib import Path
from typing import Literal, Optional

import imageio.v3 as iio
import numpy as np
import torch
import trimesh
import tyro

from studio.cameras import Cameras, intrinsics_from_fov
from studio.data.motion import (
    Motion,
    Trajectory,
    camera_distance,
    mesh_inertia,
    trajectory,
)
from studio.data.procedural import procedural_scene
from studio.data.scene_parts import (
    Part,
    RenderMesh,
    SynthError,
    load_parts,
    merge_parts,
)
from studio.data.truth_render import Shading, render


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
    """tumble: the object spins about a fixed axis, the observer drifts; torque-free: it tumbles freely (Euler's equations, the mesh's inertia, precessing), the observer drifts; orbit: the observer circles; flyby: it passes on a line."""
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
    """tumble, torque-free: turns the object makes over the whole sequence (torque-free: its initial rate)."""
    observer_arc: float = 20.0
    """tumble: degrees the observer moves around the object over the sequence."""
    flyby_half_angle: float = 50.0
    """flyby: the line of sight sweeps this many degrees either side of closest approach."""
    batch: int = 4
    """Views rasterized together (memory vs speed)."""

    def run(self) -> int:
        return run_synth(self)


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
        (cfg.trajectory in ("tumble", "torque-free", "orbit", "flyby"), f"unknown trajectory {cfg.trajectory!r}"),
        (0 <= cfg.flyby_half_angle < 89, f"flyby_half_angle must be in [0, 89), got {cfg.flyby_half_angle}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise SynthError(msg)


def _scene_parts(cfg: SynthConfig) -> tuple[list[Part], str]:
    """The material parts of the mesh file or the procedural object, and a name for the source."""
    if cfg.procedural is not None:
        try:
            scene = procedural_scene(cfg.procedural, cfg.seed)
        except ValueError as e:
            raise SynthError(str(e)) from e
        return load_parts(scene), f"procedural:{cfg.procedural}"
    return load_parts(cfg.mesh), str(cfg.mesh)


def _object_frame(
    parts: list[Part], cfg: SynthConfig, source: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, float]:
    """Vertices [V, 3] of all parts, their bounds lo, hi [3], the centre the object turns about [3]
    (the bounding box's; for ``torque-free`` the centre of mass), its inertia [3, 3] (``torque-free``
    only, else None) and the bounding radius about that centre."""
    V64 = np.concatenate([p.vertices for p in parts])
    lo, hi = V64.min(0), V64.max(0)
    center = (lo + hi) / 2
    inertia = None
    if cfg.trajectory == "torque-free":  # a free body turns about its centre of mass
        center, inertia, _ = mesh_inertia(V64, np.concatenate(_offset_faces(parts)))
    radius = float(np.linalg.norm(V64 - center, axis=1).max())
    if not np.isfinite(radius) or radius <= 0:
        raise SynthError(f"{source}: the mesh is degenerate (zero or non-finite extent)")
    return V64, lo, hi, center, inertia, radius


def _write_views(vdir: Path, rgb: torch.Tensor, cov: torch.Tensor, K: np.ndarray, motion: Motion) -> list[dict]:
    """views/NNN.png (RGBA, alpha = coverage >= 0.5) with _k, _r, _t.txt, stale view files removed;
    the cameras' entries of poses.json. ``rgb`` [N, H, W, 3], ``cov`` [N, H, W]."""
    vdir.mkdir(parents=True, exist_ok=True)
    for f in vdir.iterdir():
        if f.is_file() and _VIEW_FILE.match(f.name):
            f.unlink()
    n = len(motion.R)
    digits = max(3, len(str(n - 1)))
    rgb8 = (rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    alpha = np.where(cov.numpy() >= 0.5, 255, 0).astype(np.uint8)
    cam_list = []
    for k in range(n):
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
    return cam_list


def _scene_info(
    cfg: SynthConfig, source: str, parts: list[Part], mesh: RenderMesh, lo: np.ndarray, hi: np.ndarray,
    center: np.ndarray, radius: float, dist: float,
) -> dict:
    """scene.json: the render settings, the source and its parts (bounds lo, hi [3], centre [3]), the camera distance."""
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items() if k != "out"}
    return dict(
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


def synthesize(cfg: SynthConfig) -> Path:
    """Render the dataset described by ``cfg`` into ``cfg.out`` and return that folder.

    Deterministic: the same config gives byte-identical files. Stale view files of an earlier
    run in ``out/views`` are removed.

    Raises:
        SynthError: invalid settings or an unreadable mesh (one line, naming the file).
    """
    _validate(cfg)
    parts, source = _scene_parts(cfg)
    V64, lo, hi, center, inertia, radius = _object_frame(parts, cfg, source)
    dist = camera_distance(radius, cfg.fov, cfg.fill)
    res = cfg.resolution
    K = intrinsics_from_fov(cfg.fov, res, res).double().numpy()
    # no edge longer than _MAX_EDGE_PX supersampled pixels at the closest range
    mesh = merge_parts(parts, cfg.shininess, max_edge=_MAX_EDGE_PX * (dist - radius) / (K[1, 1] * cfg.supersample))
    motion = trajectory(
        cfg.trajectory, cfg.views, center, dist, cfg.seed, cfg.sun_phase, cfg.light_frame,
        cfg.tumble_turns, cfg.observer_arc, cfg.flyby_half_angle, inertia,
    )
    cams = Cameras(np.broadcast_to(K, (cfg.views, 3, 3)).copy(), motion.R, motion.t, res, res)
    rgb, cov = render(
        mesh, cams, torch.from_numpy(motion.light_dirs.astype(np.float32)),
        Shading(cfg.sun, cfg.specular, cfg.ambient), cfg.supersample, cfg.batch,
    )

    out = Path(cfg.out)
    cam_list = _write_views(out / "views", rgb, cov, K, motion)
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
    scene_info = _scene_info(cfg, source, parts, mesh, lo, hi, center, radius, dist)
    (out / "scene.json").write_text(json.dumps(scene_info, indent=1) + "\n")
    return out


def _offset_faces(parts: list[Part]) -> list[np.ndarray]:
    out, n = [], 0
    for p in parts:
        out.append(p.faces + n)
        n += len(p.vertices)
    return out


def run_synth(cfg: SynthConfig) -> int:
    """CLI entry: render, print one summary line and return the exit code (0).

    Raises:
        SynthError: bad input (a ``ValueError``: ``studio.cli.run_command`` prints it as one
            ``error: ...`` line on stderr and exits with 2, as for every command's bad input).
    """
    t0 = time.perf_counter()
    out = synthesize(cfg)
    what = cfg.mesh if cfg.procedural is None else f"procedural {cfg.procedural}"
    print(f"wrote {cfg.views} views ({cfg.resolution}x{cfg.resolution}, {cfg.trajectory}) of {what} "
          f"to {out} in {time.perf_counter() - t0:.1f} s")
    return 0
