"""Reconstruction settings: the dataclass configs (parsed by tyro), the named presets, the
``--set section.field=value`` overrides and the ``config.json`` round trip.

Nothing here imports the training loop: run folders, the studio and the benchmarks read and
write configs without it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

from studio.nds.losses import LossWeights
from studio.nds.polish import PolishConfig
from studio.nds.shader import ShaderConfig
from studio.overrides import with_settings
from studio.texture.stage import TextureConfig


@dataclass(frozen=True)
class InitConfig:
    """Initial mesh."""

    kind: Literal["hull", "sphere", "mesh"] = "hull"
    """Visual hull of the masks (NDS), an icosphere inscribed in the bounding box, or a mesh file."""
    hull_resolution: int = 32
    """Grid points per axis of the visual hull (NDS: 32; 16 and 64 as options)."""
    sphere_subdivisions: int = 3
    """Icosphere subdivisions for ``kind=sphere`` (3: 1280 faces)."""
    mesh: Path | None = None
    """Mesh file (any trimesh-readable format, world units) for ``kind=mesh``."""


@dataclass(frozen=True)
class OptimConfig:
    """Gradient descent (NDS Sec. 4 of the supplementary: Adam, 1e-3 for both)."""

    iterations: int = 2000
    """Total iterations."""
    lr_vertices: float = 1e-3
    """Adam step size of the vertex offsets (normalized units)."""
    lr_shader: float = 1e-3
    """Adam step size of the neural shader."""
    views_per_iter: int = 1
    """Random views rendered per iteration (NDS: 1)."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Shader arithmetic. "auto": bfloat16 autocast where the hardware computes it natively (AMX
    or AVX512-BF16 CPUs, GPUs from sm_80) or a short timed probe finds it faster, float32
    otherwise (``studio/precision.py``: emulated bfloat16 on an AVX2 CPU is 7-275x slower);
    "bf16" / "fp32" force one."""
    cull_backfaces: bool = True
    """Skip back faces when rasterizing (exact for the closed meshes NDS optimizes)."""
    lr_cameras: float = 0.0
    """Adam step size of per-view camera corrections optimized with the mesh (rotation in
    radians, translation in normalized units; ``studio/nds/camera_refine.py``), for cameras a few
    pixels off. 0: the cameras stay as given (NDS), unless they were recovered from the images
    (``lr_cameras_recovered``). A refined run's held-out cameras no longer match its training
    ones to the pixel, so ``evaluate`` scores it after test-time alignment too (``*_aligned``)."""
    lr_cameras_recovered: float = 1e-4
    """``lr_cameras`` for cameras recovered from the images (``studio poses`` wrote
    ``pose_report.json`` beside the views) where ``lr_cameras`` is 0; 0 keeps them as given too.
    Measured from COLMAP's cameras (every 8th view held out, held-out cameras aligned), refined
    against not, the same cameras and box: DTU 65 25.01 / 22.26, 22.54 / 21.52, 25.06 / 25.28 dB
    (calibrated 25.43), DTU 24 19.65 / 19.14, 19.30 / 19.12 (calibrated 19.95); unaligned it costs 0.5-4 dB
    (docs/performance.md, "Pose recovery")."""


@dataclass(frozen=True)
class RemeshConfig:
    """Coarse-to-fine remeshing (NDS: at 500/1000/1500, half the mean edge length)."""

    iterations: tuple[int, ...] = (500, 1000, 1500)
    """Iterations at which to remesh."""
    edge_length_factor: float = 0.5
    """Target edge length as a fraction of the current mean edge length."""
    laplacian_factor: float = 4.0
    """Laplacian weight multiplier after each remesh."""
    normal_factor: float = 4.0
    """Normal-consistency weight multiplier after each remesh."""
    lr_vertices_factor: float = 0.75
    """Vertex step size multiplier after each remesh."""
    max_faces: int = 150_000
    """Never remesh to more faces than this: NDS ends near 100k triangles; a looser bounding box
    (a larger visual hull) would otherwise give 200k+ and halve the speed for no detail at
    these image resolutions."""
    min_edge_pixels: float = 0.0
    """Never remesh to edges shorter than this many pixels, measured in the median training
    view at the bounding box's centre (0: no limit, as in NDS). Triangles smaller than a
    pixel cost rasterization, antialiasing and regularizer time in every iteration and add
    nothing an image can resolve: on the 256x256 satellite NDS's third remesh asks for edges
    of 0.63 px (34k -> 130k faces)."""


@dataclass(frozen=True)
class ReconConfig:
    """Everything a reconstruction needs; saved as ``config.json`` with each run."""

    preset: str = "default"
    """Name of the preset these values came from."""
    init: InitConfig = field(default_factory=InitConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    remesh: RemeshConfig = field(default_factory=RemeshConfig)
    weights: LossWeights = field(default_factory=LossWeights)
    shader: ShaderConfig = field(default_factory=ShaderConfig)
    polish: PolishConfig = field(default_factory=PolishConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    """The texture stage after the polish (studio.texture): mesh.glb / mesh.obj with a texture."""
    lighting: Literal["auto", "object"] = "auto"
    """"auto": when the dataset records each view's light direction (a sunlit satellite from
    ``studio synth``, or a ``light_dirs.txt``), the shader takes it as an input
    (``shader.light_input``), so that a light moving relative to the object is not mistaken
    for geometry; otherwise, and always with "object", NDS's lighting fixed to the object."""
    seed: int = 0
    """Seed of the view sampling, the pixel subsets and the shader initialization."""


def _preset_nds() -> ReconConfig:
    # Neural Deferred Shading as published: the dataclass defaults (NDS's shader, 75 % of the
    # covered pixels shaded every iteration), without this project's shader polish, and no
    # texture: NDS's appearance is the shader alone.
    return with_settings(ReconConfig(preset="nds"), {"polish.steps": 0, "texture.enabled": False})


def _preset_default() -> ReconConfig:
    # NDS's schedule and losses with five changes, each measured for time and held-out quality
    # (docs/performance.md, the lever table): a 128-wide shader (NDS: 256; 3.1x fewer FLOPs a
    # point) without NDS's linear output layer in its positional part (the same functions, 16 %
    # fewer FLOPs), at most 8192 shaded pixels an iteration (NDS's 75 % is ~30k at 400x300), no
    # remesh to edges under a pixel, and the shader polish (not in NDS), 10 passes over the
    # samples at twice NDS's step size.
    return with_settings(ReconConfig(preset="default"), {
        "shader.hidden_features": 128, "shader.linear_output": False, "weights.shading_pixels": 8192,
        "remesh.min_edge_pixels": 1.0, "polish.batch": 16384, "polish.epochs": 10.0, "polish.lr": 2e-3})


def _preset_fast() -> ReconConfig:
    # The default's settings over a third of the iterations with the same schedule shape, and a
    # 60k-face cap: with the earlier default (256-wide shader, every NDS pixel) the last quarter
    # at ~150k faces cost as much as the first three quarters together (dtu_scan65_400, 700
    # iterations: 138 s = 0.38x of default's time uncapped, 119 s = 0.33x capped).
    c = _preset_default()
    return with_settings(c, {"preset": "fast", "optim.iterations": 640, "remesh.iterations": (160, 320, 480),
                             # the same share of the schedule as default's over 2000 iterations
                             "polish.epochs": c.polish.epochs * 640 / 2000,
                             "remesh.max_faces": 60_000, "texture.steps": 100})


def _preset_silhouette_only() -> ReconConfig:
    # LEO's baseline: one sphere (no remeshing) deformed by a silhouette loss with smoothness and
    # edge-length regularizers only (LEO Sec. 3.3; PyTorch3D's mesh-fitting recipe, edge weight 1).
    # Kept from NDS: Adam and 2000 iterations (LEO: SGD lr 1.2, 15,000 iterations). No texture:
    # a silhouette fit has no appearance to bake.
    return with_settings(ReconConfig(preset="silhouette-only"), {
        "init.kind": "sphere", "init.sphere_subdivisions": 4, "weights.shading": 0.0, "weights.edge": 1.0,
        "remesh.iterations": (), "texture.enabled": False})


PRESETS: dict[str, Callable[[], ReconConfig]] = {
    "default": _preset_default,
    "fast": _preset_fast,
    "nds": _preset_nds,
    "silhouette-only": _preset_silhouette_only,
}
"""Named configurations: ``default`` (NDS made fast, plus the shader polish), ``fast`` (a third
of the schedule), ``nds`` (NDS exactly as published) and ``silhouette-only`` (LEO's baseline)."""


def preset(name: str) -> ReconConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[name]()


def scale_iterations(cfg: ReconConfig, iterations: int) -> ReconConfig:
    """``cfg`` with ``iterations`` iterations, the remesh schedule scaled with them (same mix of
    mesh sizes) and the shader polish's steps too: a new config."""
    s = iterations / cfg.optim.iterations
    return with_settings(cfg, {
        "remesh.iterations": tuple(int(round(i * s)) for i in cfg.remesh.iterations),
        "polish.steps": max(1, int(round(cfg.polish.steps * s))) if cfg.polish.steps else 0,
        "polish.epochs": cfg.polish.epochs * s,
        "optim.iterations": iterations})


def config_from_dict(d: dict) -> ReconConfig:
    """The inverse of ``config_to_dict``: unknown keys are ignored, missing ones default."""
    sections = {}
    for section, cls in (("init", InitConfig), ("optim", OptimConfig), ("remesh", RemeshConfig), ("weights", LossWeights), ("shader", ShaderConfig),
                         ("polish", PolishConfig), ("texture", TextureConfig)):
        vals = dict(d.get(section, {}))
        known = {f.name for f in dataclasses.fields(cls)}
        vals = {k: v for k, v in vals.items() if k in known}
        if section == "remesh" and "iterations" in vals:
            vals["iterations"] = tuple(vals["iterations"])
        if section == "init" and vals.get("mesh"):
            vals["mesh"] = Path(vals["mesh"])
        sections[section] = cls(**vals)
    return ReconConfig(preset=d.get("preset", "default"), seed=int(d.get("seed", 0)), lighting=d.get("lighting", "auto"),
                       **sections)
