"""Settings of every stage of the camera recovery, and the named presets.

:class:`SearchConfig` (coarse search), :class:`SmoothConfig` (trajectory prior, smooth
selection), :class:`RefineConfig` (joint refinement) and :class:`ModelConfig` (the object model
and its refits), gathered in :class:`PoseFitConfig`; :func:`fit_preset` names the presets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

__all__ = ["ModelConfig", "PoseFitConfig", "RefineConfig", "SearchConfig", "SmoothConfig", "fit_preset"]


@dataclass
class SearchConfig:
    """Coarse multi-start search per view (LEO fitted one start per view; symmetric shapes need more)."""

    starts: int = 48
    """Initial rotations per view, spread uniformly over SO(3) (super-Fibonacci)."""
    resolution: int = 32
    """Image height of the search renders (pixels)."""
    steps: int = 40
    """Adam steps from each start (16 leave most starts short of their basin's floor)."""
    lr_px: float = 1.5
    """Step size, in pixels of silhouette motion at the search resolution (decays to a tenth)."""
    keep: int = 6
    """Distinct candidates kept per view for the smooth selection."""
    min_separation_deg: float = 20.0
    """Candidates closer than this to a better one are duplicates."""
    max_excess: float = 0.5
    """Candidates whose Dice loss exceeds the view's best by more than this fraction of it (and
    by more than 0.02) are dropped: starts that never found a basin."""
    views_per_batch: int = 2
    """Views searched together (batch = starts x views)."""


@dataclass
class SmoothConfig:
    """Trajectory prior: the object undergoes little or no acceleration (LEO Sec. 3.2)."""

    enabled: bool = True
    """Treat the views as a time sequence (off: unordered views, no smoothness)."""
    sigma_dice: float = 0.02
    """Selection: Dice difference worth one unit of cost."""
    sigma_acceleration_deg: float = 5.0
    """Selection: change of the frame-to-frame rotation increment worth one unit."""
    sigma_velocity_deg: float = 60.0
    """Selection: frame-to-frame rotation worth one unit (a weak preference for slow motion)."""
    acceleration_cap: float = 9.0
    """Selection: the most one acceleration may cost (in units), so one bad view cannot bend the rest."""
    outlier_deg: float = 25.0
    """A candidate within this of the constant-rate prediction matches it; a view further than
    this from its neighbours' interpolation (Viterbi selection) is replaced by it."""
    max_rate_deg: float = 90.0
    """Fastest plausible rotation per frame: faster proposals are a symmetric model's twins
    alternating (180-degree "rates"), not motion that the frame rate could follow."""
    min_inliers: float = 0.3
    """A constant-rate fit becomes a hypothesis when this fraction of the views match it."""
    hypotheses: int = 3
    """Distinct constant-rate trajectories refined before the best is kept (the depth-reversed
    twin of a nearly symmetric object is nearly as good at the search resolution)."""
    rotation_weight: float = 10.0
    """Refinement: weight of the mean squared second difference of the rotation increments (rad^2)."""
    translation_weight: float = 10.0
    """Refinement: weight of the mean squared second difference of the translations (/ depth^2)."""


@dataclass
class RefineConfig:
    """Joint refinement of all cameras (coarse to fine)."""

    resolutions: tuple[int, ...] = (64, 128, 256)
    """Image heights of the refinement stages (capped at the images' own)."""
    steps: int = 150
    """Adam steps per stage (120 left the satellite's cameras 2x further from the truth)."""
    lr_px: float = 0.5
    """Step size in pixels of silhouette motion at the stage resolution (cosine decay to a tenth)."""
    lr_shape: float = 0.02
    """Step size of the box model's log side lengths (box models only)."""
    batch_views: int = 0
    """Views rendered per step (0: all); the prior always covers all."""
    fp_weight: float = 0.5
    """Tversky weight of false positives on the refitted model (0.5: the Dice loss)."""
    deform_laplacian: float = 1.0
    """Weight of the Laplacian of the vertex offsets (in mean edge lengths) when the model deforms."""


@dataclass
class ModelConfig:
    """The object model and its refits."""

    init_shape: Literal["auto", "parts", "box", "ellipsoid"] = "auto"
    """Model measured from the silhouettes when no mesh is given: ``parts``, a bus box plus one
    thin slab for the wings (:func:`parts_from_silhouettes`, LEO's hand-built model made
    automatically); ``box`` or ``ellipsoid`` from the silhouettes' second moments; ``auto``:
    parts when the silhouettes show wings, else a box."""
    rounds: int = 3
    """Alternations: refit the model (tolerant visual hull) to the cameras, refine the cameras."""
    hull_resolution: int = 96
    """Grid points per axis of the visual hull refit."""
    hull_dilation_px: tuple[float, ...] = (3.0, 2.0, 1.5)
    """Carving tolerance around the masks per round (full-resolution pixels, at least half a grid
    cell; the last value repeats): loose while the cameras are rough, so that pose errors do not
    carve parts away, tighter as they improve."""
    hull_outlier_views: tuple[float, ...] = (0.2, 0.1, 0.05)
    """Fraction of views allowed to carve a point away without removing it, per round."""
    max_faces: int = 6000
    """Decimate refitted models to this many faces (speed of the refinement)."""
    deform: bool = True
    """Refine the refitted hull's vertices with the cameras (offsets with a Laplacian penalty):
    thins what the hull's grid and tolerance fattened, regrows what pose errors carved away."""
    hull_hypotheses: int = 2
    """Trajectory hypotheses that enter the first round (each refitted as a hull and refined)."""
    necker_check: bool = True
    """In the first round, also refine each entrant's depth-reversed (mirrored) twin."""


@dataclass
class PoseFitConfig:
    """Every setting of the camera recovery; see :func:`fit_preset` for the named presets."""

    search: SearchConfig = field(default_factory=SearchConfig)
    smooth: SmoothConfig = field(default_factory=SmoothConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    seed: int = 0
    """Seed of the view mini-batches."""


def fit_preset(name: str) -> PoseFitConfig:
    """``default``: the benchmark settings; ``fast``: a few times cheaper (small images, tests)."""
    cfg = PoseFitConfig()
    if name == "default":
        return cfg
    if name == "fast":
        cfg.search.starts, cfg.search.steps = 32, 32
        cfg.refine.steps = 60
        cfg.model.rounds, cfg.model.hull_resolution, cfg.model.max_faces = 1, 64, 3000
        return cfg
    raise ValueError(f"unknown preset {name!r}; choose default or fast")
