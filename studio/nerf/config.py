"""Settings of the volumetric (NeRF) baseline: dataclasses with docstrings (parsed by tyro),
the named presets and the ``config.json`` round trip.

Lengths are in the normalized space of :class:`studio.nds.snapshot.Normalization` (the dataset's
bounding box centred at 0, its longest half side 1), as everywhere in the training code.
Nothing here imports the training loop.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Callable, Literal

from studio.overrides import with_settings


@dataclass(frozen=True)
class HashGridConfig:
    """Multi-resolution hash encoding (Instant-NGP, Mueller et al. 2022, Table 1)."""

    levels: int = 16
    """Resolution levels L (Instant-NGP: 16)."""
    features: int = 2
    """Features per level F (Instant-NGP: 2)."""
    log2_table_size: int = 18
    """log2 of the entries per level T (Instant-NGP: 14-24; 2^18 keeps one level's feature
    plane at 1 MB, inside the cache, where scatter-adds are fast)."""
    base_resolution: int = 16
    """Cells per axis of the coarsest level over the cube [-1, 1]^3."""
    finest_resolution: int = 512
    """Cells per axis of the finest level: 2/512 = 0.004, about half the satellite's pixel
    footprint at 256 px; finer levels cannot be resolved by the images."""


@dataclass(frozen=True)
class FieldConfig:
    """The density and colour MLPs (Instant-NGP's small networks) and their inputs."""

    density_hidden: int = 64
    """Width of the density MLP's hidden layer."""
    density_layers: int = 1
    """Hidden layers of the density MLP (Instant-NGP: 1)."""
    geo_features: int = 15
    """Features the density MLP hands to the colour MLP besides the density."""
    color_hidden: int = 64
    """Width of the colour MLP."""
    color_layers: int = 2
    """Hidden layers of the colour MLP (Instant-NGP: 2)."""
    view_sh_degree: int = 4
    """Spherical-harmonics degree of the view-direction encoding (degree^2 features)."""
    light_input: bool = False
    """Condition the colour on each view's sun direction (SH-encoded like the view direction).
    Set by the session when ``lighting`` is "auto" and the dataset records lights."""
    normal_input: bool | None = None
    """Also give the colour MLP the unit normal from the density gradient and its cosine with the
    sun (detached: the colour loss does not move geometry through them). None: set by the
    session, on exactly when the sun is an input (the mesh method's shader sees the normal too).
    LEO split (`benchmarks/leo.py --methods nerf`, AMX machine, 2026-12-19), off -> on: Hubble
    SSIM in the mask 0.740 -> 0.751 (the mesh method's 0.750), PSNR 20.56 -> 20.98, Chamfer
    1.02 -> 0.90 %, fit 359 -> 429-467 s; satellite 0.937 -> 0.941, 28.30 -> 28.59 dB, fit
    296 -> 384 s."""
    density_bias: float | None = None
    """Added to the raw density before ``exp`` (nerfacc's NGP: -1). None: set by the session so
    that the young field absorbs ``march.initial_alpha`` per step, whatever the scene's scale."""


@dataclass(frozen=True)
class MarchConfig:
    """Ray marching inside the bounding box."""

    initial_alpha: float = 0.09
    """Opacity of one step of the untrained field (sets ``field.density_bias``). At the
    satellite's half-pixel step nerfacc's bias (-1, 0.2% a step) left the young field so
    transparent that every ray crossed the whole hull; 9% a step (bias 3 there) met the masks
    sooner (128 px, 200 iterations: 21.3 dB against 16.8 dB on the batches)."""

    step_pixels: float = 0.5
    """Step along the ray in pixel footprints at the box centre (median over training views)."""
    early_stop: float = 1e-4
    """Stop a ray once its transmittance falls below this (nerfacc's ``early_stop_eps``)."""
    alpha_min: float = 1e-4
    """Drop samples whose opacity is below this before the gradient pass."""
    normal_min_weight: float = 0.0
    """With ``field.normal_input``: samples whose compositing weight is below this get a zero
    normal instead of the density normal (a pass through the hash grid's Jacobian each, ~26 %
    of an iteration). 0.01 (about half the samples skipped) lost what the normal gained: Hubble
    SSIM in the mask 0.746, satellite 0.935, for 30 s less to fit."""
    coarse_factor: int = 8
    """The coarse occupancy grid (first skipping pass) has cells this many times larger."""


@dataclass(frozen=True)
class OccupancyConfig:
    """The occupancy grid that decides where samples go (Instant-NGP Sec. 5.3)."""

    resolution: int = 256
    """Cells along the bounding box's longest side (cubic cells)."""
    hull_mask_dilation: int = 1
    """Pixels by which each mask is grown, beyond a cell's projected radius, before carving the
    initial grid: parts thinner than a pixel (a boom, a solar array edge-on) are missing from
    some mask pixels and must survive the carving."""
    update_every: int = 16
    """Iterations between density updates of the grid."""
    warmup: int = 64
    """Iterations before the first update (the grid stays the visual hull until then)."""
    decay: float = 0.95
    """Cached density decays by this factor per update (Instant-NGP: 0.95)."""
    update_fraction: float = 0.5
    """Share of the candidate cells whose density is sampled at each update (the rest only decay)."""
    horizon: int = 64
    """Cells whose cached density stays above the threshold through this many more updates of
    decay alone (above ``threshold / decay**horizon``, 27x the threshold at the defaults) are
    not sampled: they cannot change state in that time, and the maximum could only raise them
    (0: every hull cell is a candidate, Instant-NGP's rule). The cost: a cell sinks into the band
    below that level unsampled and must be hit there before it falls under the threshold; a
    thin part that a random point inside its cell meets with chance ``p`` is lost with chance
    ``(1 - update_fraction * p)**horizon`` (p = 0.2: 0.1 % at 64, 18 % at 16)."""
    alpha_threshold: float = 0.01
    """A cell is occupied while one step through it would absorb at least this much light."""
    dilation: int = 0
    """Cells by which the occupied set is grown after each update (Instant-NGP: none). A cell
    of the grown shell in front of a surface costs density evaluations on every ray through it."""


@dataclass(frozen=True)
class NerfOptimConfig:
    """Adam on the hash table and the MLPs."""

    iterations: int = 2000
    """Total iterations."""
    rays: int = 8192
    """Rays per iteration, drawn from the training pixels whose rays meet the visual hull; with
    ``samples`` > 0 the most rays an iteration may take."""
    samples: int = 24576
    """Density evaluations per iteration to aim at (0: always ``rays`` rays). The rays of the
    next batch are this over the recent mean evaluations per ray (Instant-NGP keeps its batch
    at 2^18 samples the same way), at least ``min_rays``: the cost per iteration stays level
    while the early, diffuse field needs many samples per ray and the sharp one few. Satellite,
    LEO split, 2000 iterations (``benchmarks/leo.py --methods nerf``, 2 cores AVX2): 65536 took
    ~770 s to fit (SSIM in mask 0.932, PSNR 28.06), 32768 611 s (0.936, 28.63), 24576 509 s
    (0.934, 28.42; the goal: the whole command in <= 600 s)."""
    min_rays: int = 1024
    """Fewest rays per iteration with ``samples``."""
    lr: float = 1e-2
    """Peak Adam step size (Instant-NGP: 1e-2)."""
    lr_final: float = 5e-4
    """Step size at the last iteration (exponential decay after the warm-up)."""
    lr_warmup: int = 100
    """Iterations of linear warm-up."""
    weight_decay: float = 1e-6
    """L2 on the MLP weights (Instant-NGP: 1e-6; none on the hash table)."""


@dataclass(frozen=True)
class NerfLossConfig:
    """The objective."""

    color: Literal["l2", "huber"] = "l2"
    """Colour loss of each ray against its pixel, background black (LEO: Huber)."""
    opacity: float = 1.0
    """Weight of the squared error between accumulated opacity and the mask."""
    distortion: float = 0.3
    """Weight of mip-NeRF 360's distortion loss (normalized units): concentrates each ray's
    weights, so that surfaces sharpen and rays terminate after fewer samples (satellite at
    128 px, 200 iterations: 18 -> 9 samples a ray at 0.5 with 0.3 dB less; 6 at 2.0 with 4 dB
    less)."""


@dataclass(frozen=True)
class NerfMeshConfig:
    """Marching cubes of the trained density (``mesh.ply``)."""

    voxel_pixels: float = 0.5
    """Voxel edge in pixel footprints at the box centre: the satellite's 4 cm solar arrays are
    ~1.2 px thick, so 0.5 px puts two voxels across them."""
    max_lattice: int = 512
    """At most this many lattice points along the box's longest side: coarser voxels than
    ``voxel_pixels`` beyond it. Half a pixel of dtu_scan37_400 (400x300) is 1022 points a side,
    a 4 GB volume and 9.1M marching-cubes faces taking 618 s to extract; the satellite and
    Hubble at 256 px stay under 512 (445 points), keeping their half-pixel voxels."""
    threshold: float = 0.0
    """Density level of the surface; 0: chosen against the training masks (the level whose
    silhouettes best match them, see ``studio.nerf.mesh``)."""
    threshold_views: int = 16
    """Training views used to choose the level."""
    min_component_pixels: int = 4
    """Drop connected components that are the front surface of fewer training-mask pixels."""
    max_faces: int = 500_000
    """Decimate larger meshes to about this many faces (quadric edge collapse; 0: keep every
    face). Half-pixel voxels give millions of faces (5.2M on dtu_scan65_400, 14.9M on scan 24):
    hundreds of MB as a PLY, slow in the browser and in the scoring, while the mesh method ends
    near 150k faces at the same images."""


@dataclass(frozen=True)
class NerfConfig:
    """Everything a NeRF run needs; saved as ``config.json``'s ``recon`` with each run."""

    preset: str = "default"
    """Name of the preset these values came from."""
    grid: HashGridConfig = dataclasses.field(default_factory=HashGridConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    march: MarchConfig = dataclasses.field(default_factory=MarchConfig)
    occupancy: OccupancyConfig = dataclasses.field(default_factory=OccupancyConfig)
    optim: NerfOptimConfig = dataclasses.field(default_factory=NerfOptimConfig)
    loss: NerfLossConfig = dataclasses.field(default_factory=NerfLossConfig)
    mesh: NerfMeshConfig = dataclasses.field(default_factory=NerfMeshConfig)
    lighting: Literal["auto", "object"] = "auto"
    """"auto": the colour MLP sees each view's sun direction where the dataset records one (as
    the mesh shader does); "object": lighting fixed to the object."""
    seed: int = 0
    """Seed of the initialization, the ray batches and the jitter."""
    method: str = "nerf"
    """Always "nerf" (tells run folders apart from mesh runs)."""


def _preset_default() -> NerfConfig:
    return NerfConfig(preset="default")


def _preset_fast() -> NerfConfig:
    # A quarter of the iterations and a smaller hash table: a quick look, not a benchmark.
    return with_settings(NerfConfig(preset="fast"), {"optim.iterations": 500, "grid.log2_table_size": 16})


NERF_PRESETS: dict[str, Callable[[], NerfConfig]] = {"default": _preset_default, "fast": _preset_fast}
"""Named NeRF configurations."""


def nerf_preset(name: str = "default") -> NerfConfig:
    if name not in NERF_PRESETS:
        raise ValueError(f"unknown NeRF preset {name!r}; choose from {', '.join(NERF_PRESETS)}")
    return NERF_PRESETS[name]()


_SECTIONS = {
    "grid": HashGridConfig, "field": FieldConfig, "march": MarchConfig, "occupancy": OccupancyConfig,
    "optim": NerfOptimConfig, "loss": NerfLossConfig, "mesh": NerfMeshConfig,
}


def nerf_config_to_dict(cfg: NerfConfig) -> dict:
    """Plain JSON-able dict (``config.json``'s ``recon``)."""
    return copy.deepcopy(dataclasses.asdict(cfg))


def nerf_config_from_dict(d: dict) -> NerfConfig:
    """The inverse of :func:`nerf_config_to_dict`; unknown keys are ignored, missing ones default."""
    sections = {}
    for name, cls in _SECTIONS.items():
        vals = dict(d.get(name) or {})
        known = {f.name for f in dataclasses.fields(cls)}
        sections[name] = cls(**{k: v for k, v in vals.items() if k in known})
    top = {k: type(getattr(NerfConfig, k))(d[k]) for k in ("preset", "lighting", "seed") if k in d}
    return NerfConfig(**sections, **top)
