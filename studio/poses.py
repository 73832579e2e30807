"""Camera recovery from silhouettes: images of an object with no (or noisy) cameras -> NDS dataset.

The LEO study (REFERENCE.md, "LEO: what the satellite study did"; ``leo_3d_structure.txt`` Sec.
3.2) had no calibration for its satellite images: it started from a simple hand-built model,
fitted each view's camera by gradient descent on a Dice loss between the rendered and the true
silhouette, then smoothed the fitted trajectory because the object "is undergoing little to no
acceleration". This module does the same, automatically and more robustly:

1. **Model.** A mesh from the user, or a box (or ellipsoid) fitted to the silhouettes: the
   eigenvalues of the silhouettes' second moments interlace those of the object's
   (:func:`box_from_silhouettes`). The object stays fixed at the origin, scaled to a bounding
   radius of 1; only the relative pose object <-> camera is observable, so each camera's
   ``R`` (axis-angle increments) and ``t`` are the unknowns.
2. **Coarse search** (:func:`coarse_search`). Per view, ``starts`` rotations spread uniformly
   over SO(3) (super-Fibonacci), each with a translation that puts the model's silhouette on
   the true one's centroid and area, then a few Adam steps on the Dice loss at low resolution.
   The best few distinct minima per view are kept: a symmetric model (a box has 4 rotational
   symmetries, and every mirror-symmetric shape has a depth-reversal twin under weak
   perspective, the Necker ambiguity) has several.
3. **Smooth selection** (:func:`fit_constant_rate`). Pairs of candidates of nearby views
   propose constant angular velocities (RANSAC); the proposals that the most views' candidates
   agree with become trajectory hypotheses (views without an agreeing candidate take the
   prediction), which picks one consistent branch among a symmetric model's twins. A
   second-order Viterbi pass over the candidates (:func:`select_sequence`: no angular
   acceleration, no constant rate needed) and :func:`repair_outliers` give one more.
4. **Joint refinement** (:func:`refine_poses`). All cameras together, coarse to fine, on the
   Dice loss plus penalties on the second differences of the rotation increments (log-map) and
   of the translations (a constant angular velocity prior); a box's three side lengths are
   refined with them. Hypotheses more than 20 % worse than the best are dropped.
5. **Alternation.** The model is refitted to the cameras as a tolerant visual hull
   (:func:`soft_visual_hull`: a point survives when it projects near the mask in all but a few
   views; the tolerance shrinks round by round), then cameras and hull vertices are refined
   together (vertex offsets under a Laplacian penalty: the hull is fat where no view saw a thin
   plate edge-on, and such excess biases the cameras by degrees). The first round is a
   tournament: the best hypotheses, each also as its depth-reversed twin (mirrored hull,
   ``M R M`` cameras: identical weak-perspective images, only perspective tells them apart),
   are refitted and refined, and the lowest loss goes on.

Failure mode (measured, benchmarks/poses.py): an object spinning about its own long axis, with
that axis across the line of sight, keeps its long axis fixed in the image; a box has no roll
signature about that axis, every hypothesis is wrong and the final Dice loss stays high (the
CLI warns). A rough model of the main parts (``--init-mesh``: a box per part, as LEO built by
hand) resolves it.

``python -m studio poses DATA --out DIR`` writes an NDS dataset with the recovered cameras
(``studio.data.load_dataset`` reads it), the fitted model (``model.ply``) and
``pose_report.json``; when the truth is known (``poses.json`` from ``studio synth``) the report
gives the errors after a similarity alignment (the gauge).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal, Optional, Sequence

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn.functional as Fnn
import tyro
from torch import Tensor

from studio.cameras import Cameras, intrinsics_from_fov
from studio.data.dataset import DatasetError
from studio.data.loaders import camera_lights
from studio.poses_math import (
    Similarity,
    align_trajectory,
    dice_loss,
    geodesic_deg,
    tversky_loss,
    pose_errors,
    so3_exp,
    so3_log,
    super_fibonacci,
)
from studio.render import antialias, face_neighbors, rasterize

__all__ = [
    "Candidates",
    "ConstantRate",
    "ImageSequence",
    "ModelConfig",
    "PoseFitConfig",
    "PoseResult",
    "PosesConfig",
    "RefineConfig",
    "SearchConfig",
    "SilhouetteRenderer",
    "SmoothConfig",
    "Truth",
    "box_from_silhouettes",
    "coarse_search",
    "evaluate_poses",
    "fit_constant_rate",
    "fit_preset",
    "initial_model",
    "load_views",
    "recover_poses",
    "refine_poses",
    "repair_outliers",
    "select_sequence",
    "soft_visual_hull",
    "trajectory_stats",
    "write_dataset",
]

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
POOR_FIT_DICE = 0.1  # measured: 0.03-0.05 when right (thin satellites, 128 px), 0.11-0.21 when lost
GAUGE_NOTE = (
    "Poses from images alone are defined up to a similarity of the world (the gauge: rotating, "
    "moving or scaling the object together with every camera changes no image), so errors are "
    "measured after aligning the recovered trajectory to the truth: rotation by chordal averaging "
    "of R_true_i^T R_i over the views, scale and offset by least squares on the camera centres "
    "(Umeyama with that rotation). The alignment is in 'alignment' (X_true = scale * rotation @ "
    "X_recovered + translation)."
)


# ===================================================================================== configs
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


# ========================================================================================= I/O
@dataclass
class Truth:
    """Known cameras (from ``poses.json`` or calibration files), for evaluation only.

    Attributes:
        K, R, t: [N, 3, 3], [N, 3, 3], [N, 3], in the order of the sequence's views.
        source: the file they came from.
        object_center: [3] the object's centre in the truth's world frame, when known.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    source: str
    object_center: np.ndarray | None = None


@dataclass
class ImageSequence:
    """Silhouettes of one object, in time order.

    Attributes:
        masks: [N, H, W] float32 in {0, 1}.
        names: view names (image stems).
        image_files: the image of each view.
        mask_files: the mask file of each view, or None when the mask is the image's alpha.
        root: the folder read.
        layout: "views" (RGBA PNGs) or "images+masks".
        K: [N, 3, 3] intrinsics found next to the images (``views/<stem>_k.txt``), else None.
        R, t: [N, 3, 3], [N, 3] cameras found there (``_r.txt``, ``_t.txt``), else None.
        truth: the true cameras (``poses.json``), else None.
    """

    masks: Tensor
    names: list[str]
    image_files: list[Path]
    mask_files: list[Path] | None
    root: Path
    layout: str
    K: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    truth: Truth | None = None

    def __len__(self) -> int:
        return self.masks.shape[0]

    @property
    def height(self) -> int:
        return int(self.masks.shape[1])

    @property
    def width(self) -> int:
        return int(self.masks.shape[2])


def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def _images_in(folder: Path, suffixes: Sequence[str] = _IMAGE_SUFFIXES) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes), key=_natural_key)


def _read_image(path: Path) -> np.ndarray:
    try:
        a = np.asarray(iio.imread(path))
    except Exception as e:  # noqa: BLE001 - imageio raises many kinds
        raise DatasetError(f"{path}: unreadable image ({' '.join(str(e).split()) or type(e).__name__})") from e
    if a.ndim not in (2, 3) or a.size == 0:
        raise DatasetError(f"{path}: not a 2-D image (shape {a.shape})")
    return a


def _foreground(a: np.ndarray) -> np.ndarray:
    """Binary foreground of a mask channel: above half the type's range (floats: above 0.5)."""
    if np.issubdtype(a.dtype, np.integer):
        return a > np.iinfo(a.dtype).max / 2
    return a > 0.5


def _mask_from(path: Path, alpha: bool, size: tuple[int, int] | None) -> np.ndarray:
    a = _read_image(path)
    if alpha:
        if a.ndim != 3 or a.shape[2] not in (2, 4):
            raise DatasetError(f"{path}: no alpha channel (views/ holds RGBA PNGs with the mask in alpha; or use images/ + masks/)")
        m = _foreground(a[..., -1])
    else:
        m = _foreground(a if a.ndim == 2 else a[..., 0])
    if size is not None and m.shape != size:
        raise DatasetError(f"{path}: size {m.shape[1]}x{m.shape[0]} differs from the first view's {size[1]}x{size[0]}")
    if not m.any():
        raise DatasetError(f"{path}: empty mask (no foreground pixel); a pose cannot be fitted to it")
    return m


def _loadtxt(path: Path, n: int) -> np.ndarray:
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: unreadable ({e})") from e
    if a.size != n or not np.isfinite(a).all():
        raise DatasetError(f"{path}: expected {n} finite values, got {a.size}")
    return a


def _read_truth(path: Path, names: list[str]) -> Truth:
    """``poses.json``: ``{"cameras": [{name, K, R, t}, ...]}`` (``studio synth``) or a bare list."""
    try:
        d = json.loads(path.read_text())
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: unreadable JSON ({e})") from e
    cams = d.get("cameras") if isinstance(d, dict) else d
    if not isinstance(cams, list) or not cams:
        raise DatasetError(f"{path}: no camera list (expected {{'cameras': [{{name, K, R, t}}, ...]}})")
    by_name = {}
    for i, c in enumerate(cams):
        if not isinstance(c, dict) or not {"K", "R", "t"} <= set(c):
            raise DatasetError(f"{path}: camera {i} lacks K, R or t")
        by_name[str(c.get("name", i))] = c
    if all(n in by_name for n in names):
        chosen = [by_name[n] for n in names]
    elif len(cams) == len(names):
        chosen = cams
    else:
        raise DatasetError(f"{path}: {len(cams)} cameras whose names do not match the {len(names)} views")
    try:
        K = np.array([c["K"] for c in chosen], dtype=np.float64).reshape(-1, 3, 3)
        R = np.array([c["R"] for c in chosen], dtype=np.float64).reshape(-1, 3, 3)
        t = np.array([c["t"] for c in chosen], dtype=np.float64).reshape(-1, 3)
    except (ValueError, TypeError) as e:
        raise DatasetError(f"{path}: K, R, t must be 3x3, 3x3 and 3 numbers ({e})") from e
    center = None
    if isinstance(d, dict):
        c = (d.get("trajectory") or {}).get("center")
        if c is not None and len(c) == 3:
            center = np.asarray(c, dtype=np.float64)
    return Truth(K, R, t, str(path), center)


def load_views(root: str | Path, truth: str | Path | None = None) -> ImageSequence:
    """Read silhouettes without cameras.

    Layouts: ``root/views/*.png`` (RGBA, alpha = mask; calibration files next to them are read
    but not required) or ``root/images/*`` with ``root/masks/*`` (paired by stem, else by sorted
    order; foreground above half range). Views are in natural sort order (``2`` before ``10``),
    which is taken as time order. ``root/poses.json`` (or ``truth``) gives the true cameras.

    Raises:
        DatasetError: one line naming the file: no images, an image without alpha, mismatched
            mask count, an empty mask, differing sizes, unreadable files.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a folder")
    vdir, idir, mdir = root / "views", root / "images", root / "masks"
    if vdir.is_dir():
        files = _images_in(vdir, (".png",))
        if not files:
            raise DatasetError(f"{vdir}: no .png images")
        masks, size = [], None
        for p in files:
            masks.append(_mask_from(p, True, size))
            size = masks[0].shape
        mask_files, layout = None, "views"
    elif idir.is_dir():
        files = _images_in(idir)
        if not files:
            raise DatasetError(f"{idir}: no images (.png, .jpg)")
        if not mdir.is_dir():
            raise DatasetError(f"{mdir}: missing mask folder (images/ needs masks/ beside it)")
        mfiles = _images_in(mdir)
        by_stem = {p.stem: p for p in mfiles}
        if all(p.stem in by_stem for p in files):
            mask_files = [by_stem[p.stem] for p in files]
        elif len(mfiles) == len(files):
            mask_files = mfiles
        else:
            raise DatasetError(f"{mdir}: {len(mfiles)} masks for {len(files)} images in {idir}")
        masks, size = [], None
        for img, mp in zip(files, mask_files):
            m = _mask_from(mp, False, size)
            size = m.shape
            masks.append(m)
            h, w = _read_image(img).shape[:2]
            if (h, w) != size:
                raise DatasetError(f"{img}: size {w}x{h} differs from its mask's {size[1]}x{size[0]} ({mp.name})")
        layout = "images+masks"
    else:
        raise DatasetError(f"{root}: no views/ folder (RGBA PNGs, alpha = mask) and no images/ + masks/ folders")

    names = [p.stem for p in files]
    seq = ImageSequence(torch.from_numpy(np.stack(masks).astype(np.float32)), names, files, mask_files, root, layout)
    if layout == "views":
        kf = [vdir / f"{s}_k.txt" for s in names]
        if all(p.is_file() for p in kf):
            K = np.stack([_loadtxt(p, 9).reshape(3, 3) for p in kf])
            seq.K = K / K[:, 2:3, 2:3]
        rf, tf = [vdir / f"{s}_r.txt" for s in names], [vdir / f"{s}_t.txt" for s in names]
        if all(p.is_file() for p in rf + tf):
            seq.R = np.stack([_loadtxt(p, 9).reshape(3, 3) for p in rf])
            seq.t = np.stack([_loadtxt(p, 3) for p in tf])
    tp = Path(truth) if truth is not None else root / "poses.json"
    if truth is not None and not tp.is_file():
        raise DatasetError(f"{tp}: truth file not found")
    if tp.is_file():
        seq.truth = _read_truth(tp, names)
    return seq


# ==================================================================================== rendering
class SilhouetteRenderer:
    """Antialiased silhouettes of one mesh, differentiable w.r.t. the cameras (and the vertices).

    The face adjacency is built once. Back faces are culled only for closed meshes (exact
    there; an open mesh, such as a single-sided solar panel, needs both sides).

    Args:
        V: [V, 3] vertices in the model frame.
        F: [F, 3] faces.
    """

    def __init__(self, V: Tensor, F: Tensor) -> None:
        self.V = V.detach().float()
        self.F = F.long()
        self.neighbors = face_neighbors(self.F)
        self.closed = bool((self.neighbors >= 0).all())
        self.radius = float(self.V.norm(dim=-1).max())

    def __call__(self, R: Tensor, t: Tensor, K: Tensor, size: tuple[int, int], V: Tensor | None = None) -> Tensor:
        """Silhouettes [B, h, w] for cameras R [B, 3, 3], t [B, 3], K [B, 3, 3] (pixels at ``size``)."""
        V = self.V if V is None else V
        h, w = size
        z = t.detach()[:, 2]
        r = float(V.detach().norm(dim=-1).max()) * 1.2
        near = torch.maximum(z - r, 1e-3 * z.abs() + 1e-6)
        far = z + r
        cams = Cameras(K, R, t, w, h)
        pos = cams.project_clip(V, near, far)
        frags = rasterize(pos, self.F, (h, w), cull_backfaces=self.closed)
        return antialias(frags.mask.to(V.dtype)[..., None], frags, pos, self.F, self.neighbors)[..., 0]


def _resize(masks: Tensor, K: Tensor, height: int) -> tuple[Tensor, Tensor, tuple[int, int]]:
    """Area-downsampled masks [N, h, w] (soft) and the matching intrinsics [N, 3, 3]."""
    N, H, W = masks.shape
    if height >= H:
        return masks, K, (H, W)
    h, w = height, max(1, int(round(W * height / H)))
    m = Fnn.interpolate(masks[:, None], size=(h, w), mode="area")[:, 0]
    Ks = Cameras(K, torch.eye(3).expand(N, 3, 3), torch.zeros(N, 3), W, H).scaled(w, h).K
    return m, Ks, (h, w)


def _mask_stats(masks: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Silhouette centroid in normalized image coordinates [N, 2] and area in pixels [N]."""
    N, H, W = masks.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=masks.dtype), torch.arange(W, dtype=masks.dtype), indexing="ij")
    area = masks.flatten(1).sum(1).clamp(min=1e-6)
    uc = (masks * u).flatten(1).sum(1) / area
    vc = (masks * v).flatten(1).sum(1) / area
    x = (uc - K[:, 0, 2]) / K[:, 0, 0]
    y = (vc - K[:, 1, 2]) / K[:, 1, 1]
    return torch.stack([x, y], -1), area


# ============================================================================= initial models
def box_from_silhouettes(masks: Tensor, K: Tensor) -> np.ndarray:
    """Semi-axes (a >= b >= c) of an ellipsoid whose silhouettes match the masks' second moments.

    Under (weak-perspective) projection a solid ellipsoid with semi-axes A >= B >= C gives a
    filled ellipse whose covariance has eigenvalues e1 >= e2 with ``4 e1 in [B^2, A^2]`` and
    ``4 e2 in [C^2, B^2]`` (Cauchy interlacing), so over many views A^2 ~ max 4 e1, C^2 ~ min
    4 e2 and B^2 lies between max 4 e2 and min 4 e1. The common depth is the unknown scale
    (the gauge): the result is in units of the mean depth and is rescaled by the caller.

    Args:
        masks: [N, H, W] silhouettes; K: [N, 3, 3].

    Returns:
        [3] semi-axes, descending.
    """
    N, H, W = masks.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    m = masks.double()
    e = []
    for i in range(N):
        x = (u - float(K[i, 0, 2])) / float(K[i, 0, 0])
        y = (v - float(K[i, 1, 2])) / float(K[i, 1, 1])
        a = m[i].sum()
        mx, my = (m[i] * x).sum() / a, (m[i] * y).sum() / a
        cxx = (m[i] * (x - mx) ** 2).sum() / a
        cyy = (m[i] * (y - my) ** 2).sum() / a
        cxy = (m[i] * (x - mx) * (y - my)).sum() / a
        e.append(np.linalg.eigvalsh(np.array([[cxx, cxy], [cxy, cyy]]))[::-1] * 4)
    e = np.array(e)
    A2, C2 = e[:, 0].max(), e[:, 1].min()
    lo, hi = e[:, 1].max(), e[:, 0].min()
    B2 = math.sqrt(lo * hi) if lo <= hi else 0.5 * (lo + hi)
    B2 = min(max(B2, C2), A2)
    return np.sqrt(np.array([A2, B2, C2]))


def _profiles(masks: Tensor, K: Tensor, bins: int = 48) -> list[tuple[float, np.ndarray]]:
    """Per view: the half length ``h`` of the silhouette along its major axis and its width
    profile across that axis ([bins] widths over ``s`` in [-h, h]), in units of the depth."""
    out = []
    for i in range(masks.shape[0]):
        m = masks[i].double().numpy() > 0.5
        v, u = np.nonzero(m)
        if len(u) < 4:
            out.append((0.0, np.zeros(bins)))
            continue
        x = (u - float(K[i, 0, 2])) / float(K[i, 0, 0])
        y = (v - float(K[i, 1, 2])) / float(K[i, 1, 1])
        p = np.stack([x, y], 1)
        p = p - p.mean(0)
        e1 = np.linalg.eigh(p.T @ p)[1][:, -1]
        sv = p @ e1
        lo, hi = np.percentile(sv, [0.5, 99.5])
        c = 0.5 * (lo + hi)
        h = 0.5 * (hi - lo)
        if h <= 0:
            out.append((0.0, np.zeros(bins)))
            continue
        counts, _ = np.histogram(sv, bins=bins, range=(c - h, c + h))
        px_area = 1.0 / (float(K[i, 0, 0]) * float(K[i, 1, 1]))
        out.append((h, counts * px_area / (2 * h / bins)))
    return out


def parts_from_silhouettes(masks: Tensor, K: Tensor) -> tuple[np.ndarray, np.ndarray, str] | None:
    """A LEO-style two-part model (a bus box and one thin slab for the wings) measured from the
    silhouettes, or None when they show no wings.

    Per view the width profile across the silhouette's major axis is measured at the centre
    (bus) and on the outer parts (wings). Over the sequence: the half span is the largest half
    length; the wing width the largest outer width (wings face-on); the bus size the central
    width in the view where the outer width is smallest (wings edge-on) and its length the run
    of that view's profile above the wings' edge-on width. "Wings" means: edge-on they are
    under 60% of the bus's width and face-on more than 2.5x their edge-on width.

    Returns:
        (V [V, 3], F [F, 3], description) in units of the mean depth, long axis along y, slab
        normal along x; or None.
    """
    import trimesh

    prof = _profiles(masks, K)
    hs = np.array([p[0] for p in prof])
    if hs.max() <= 0:
        return None
    L = float(hs.max())
    long_views = np.nonzero(hs >= 0.85 * L)[0]
    n = len(prof[0][1])
    s = (np.arange(n) + 0.5) / n * 2 - 1  # bin centres in [-1, 1]
    outer = (np.abs(s) > 0.4) & (np.abs(s) < 0.85)
    centre = np.abs(s) < 0.12
    O = np.array([np.median(prof[i][1][outer]) for i in range(len(prof))])
    C = np.array([np.median(prof[i][1][centre]) for i in range(len(prof))])
    j = long_views[np.argmin(O[long_views])]  # wings most nearly edge-on, long axis across the view
    wing_w, wing_t, bus_w = float(O[long_views].max()), float(O[j]), float(C[j])
    if not (wing_t < 0.6 * bus_w and wing_w > 2.5 * max(wing_t, 1e-9)):
        return None
    above = prof[j][1] > 0.5 * (bus_w + wing_t)
    bus_l = float(np.clip(above.sum() / n * 2 * hs[j], 0.5 * bus_w, L))
    t = max(wing_t, 0.02 * L)
    parts = [trimesh.creation.box((bus_w, bus_l, bus_w)), trimesh.creation.box((t, 2 * L, wing_w))]
    m = trimesh.util.concatenate(parts)
    desc = (f"bus {bus_w:.3g} x {bus_l:.3g} x {bus_w:.3g} + wings {t:.2g} x {2 * L:.3g} x {wing_w:.3g} "
            "(units of the mean depth)")
    return np.asarray(m.vertices), np.asarray(m.faces), desc


def _box_mesh(half: np.ndarray, shape: str) -> tuple[Tensor, Tensor]:
    import trimesh

    if shape == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=3)
        V = np.asarray(m.vertices) * half
    elif shape == "box":
        m = trimesh.creation.box(extents=2 * half).subdivide()
        V = np.asarray(m.vertices)
    else:
        raise ValueError(f"unknown init shape {shape!r}; choose box or ellipsoid")
    return torch.tensor(V, dtype=torch.float32), torch.tensor(np.asarray(m.faces), dtype=torch.int64)


def initial_model(masks: Tensor, K: Tensor, shape: str) -> tuple[Tensor, Tensor, np.ndarray]:
    """A box or ellipsoid fitted to the silhouettes, scaled to a bounding radius of 1.

    A box with the same silhouette moments as an ellipsoid of semi-axes A has half sides
    ``A sqrt(3) / 2`` (face-on: variance a^2 / 3 of a rectangle against A^2 / 4 of an ellipse).

    Returns:
        V [V, 3], F [F, 3] and the half extents [3] (before the sides are refined).
    """
    axes = box_from_silhouettes(masks, K)
    half = axes * (math.sqrt(3) / 2 if shape == "box" else 1.0)
    half = np.maximum(half, 0.05 * half.max())  # a flat silhouette set must not give a flat model
    half = half / np.linalg.norm(half) if shape == "box" else half / half.max()
    V, F = _box_mesh(half, shape)
    return V, F, half


# ============================================================================== coarse search
@dataclass
class Candidates:
    """The best distinct local minima of the coarse search, per view.

    Attributes:
        R: [N, C, 3, 3] rotations (model -> camera), t: [N, C, 3], loss: [N, C] Dice at the
            search resolution (``inf`` pads views with fewer than C candidates).
    """

    R: np.ndarray
    t: np.ndarray
    loss: np.ndarray


def _scales(K: Tensor, t: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per view: model radius in pixels rho, and pixel-unit factors for x-y and depth moves.

    Parameters are in pixels of silhouette motion, so one step size fits every view and every
    resolution: a rotation by 1 / rho rad, a lateral move by z / f and a depth change of
    z / rho each move the silhouette's rim by about one pixel.
    """
    f = K[:, 1, 1]
    z = t[:, 2].clamp(min=1e-6)
    rho = f * radius / z
    return rho, z / f, z / rho


def _pose(R0: Tensor, t0: Tensor, u: Tensor, v: Tensor, rho: Tensor, s_xy: Tensor, s_z: Tensor) -> tuple[Tensor, Tensor]:
    R = so3_exp(u / rho[:, None]) @ R0
    t = t0 + torch.stack([v[:, 0] * s_xy, v[:, 1] * s_xy, v[:, 2] * s_z], -1)
    return R, t


def _cosine(step: int, total: int, lr: float) -> float:
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / max(total, 1))))


def _place(renderer: SilhouetteRenderer, R: Tensor, K: Tensor, target_xy: Tensor, target_area: Tensor, size) -> Tensor:
    """Translations [B, 3] that put each rotated model's silhouette on the target centroid and area."""
    f = K[:, 1, 1]
    rho_t = (target_area / math.pi).sqrt()
    z = f * renderer.radius / rho_t.clamp(min=1.0)
    with torch.no_grad():
        for _ in range(2):  # area ~ 1 / z^2; the second pass corrects the centroid at the new depth
            t = z[:, None] * torch.cat([target_xy, torch.ones_like(z)[:, None]], -1)
            sil = renderer(R, t, K, size)
            xy, area = _mask_stats(sil, K)
            ok = sil.flatten(1).sum(1) > 0.5
            z = torch.where(ok, z * (area / target_area).sqrt(), z)
            off = xy - t[:, :2] / t[:, 2:3]  # the silhouette centroid relative to the projected origin
            target_xy = torch.where(ok[:, None], target_xy - off, target_xy)
        return z[:, None] * torch.cat([target_xy, torch.ones_like(z)[:, None]], -1)


def coarse_search(
    renderer: SilhouetteRenderer,
    masks: Tensor,
    K: Tensor,
    cfg: SearchConfig,
    log: Callable[[str], None] = lambda m: None,
    seed: int = 0,
) -> Candidates:
    """Multi-start Dice fits of every view at low resolution.

    Args:
        renderer: the model.
        masks: [N, H, W] true silhouettes (any resolution; resampled to ``cfg.resolution``).
        K: [N, 3, 3] intrinsics at the masks' resolution.

    Returns:
        The ``cfg.keep`` best distinct minima per view (sorted by Dice).
    """
    m, Kc, size = _resize(masks, K, cfg.resolution)
    N, S = m.shape[0], cfg.starts
    grid = torch.tensor(super_fibonacci(S), dtype=torch.float32)
    # a different random offset per view: starts that do not move (no overlap, no gradient)
    # must not sit at the same rotation in every view, or they look like a still trajectory
    from scipy.spatial.transform import Rotation

    offsets = torch.tensor(Rotation.random(N, random_state=seed).as_matrix(), dtype=torch.float32)
    xy, area = _mask_stats(m, Kc)
    C = cfg.keep
    outR = np.tile(np.eye(3), (N, C, 1, 1))
    outt = np.zeros((N, C, 3))
    outl = np.full((N, C), np.inf)
    t0 = time.perf_counter()
    for v0 in range(0, N, cfg.views_per_batch):
        views = list(range(v0, min(N, v0 + cfg.views_per_batch)))
        vi = torch.tensor(views).repeat_interleave(S)
        R0 = (grid[None] @ offsets[views][:, None]).reshape(-1, 3, 3)
        Kb, mb = Kc[vi], m[vi]
        t_init = _place(renderer, R0, Kb, xy[vi], area[vi], size)
        rho, s_xy, s_z = _scales(Kb, t_init, renderer.radius)
        u = torch.zeros(len(vi), 3, requires_grad=True)
        w = torch.zeros(len(vi), 3, requires_grad=True)
        opt = torch.optim.Adam([u, w], lr=cfg.lr_px)
        for k in range(cfg.steps):
            for g in opt.param_groups:
                g["lr"] = _cosine(k, cfg.steps, cfg.lr_px)
            R, t = _pose(R0, t_init, u, w, rho, s_xy, s_z)
            loss = dice_loss(renderer(R, t, Kb, size), mb)
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()
            opt.step()
        with torch.no_grad():
            R, t = _pose(R0, t_init, u, w, rho, s_xy, s_z)
            loss = dice_loss(renderer(R, t, Kb, size), mb)
        R, t, loss = R.double().numpy(), t.double().numpy(), loss.double().numpy()
        for j, view in enumerate(views):
            sl = slice(j * S, (j + 1) * S)
            order = np.argsort(loss[sl])
            kept: list[int] = []
            best = loss[sl][order[0]]
            for o in order:
                if len(kept) == C or loss[sl][o] > best + max(0.02, cfg.max_excess * best):
                    break
                if all(geodesic_deg(R[sl][o], R[sl][k]) > cfg.min_separation_deg for k in kept):
                    kept.append(int(o))
            for c, o in enumerate(kept):
                outR[view, c], outt[view, c], outl[view, c] = R[sl][o], t[sl][o], loss[sl][o]
    log(f"coarse search: {N} views x {S} starts x {cfg.steps} steps at {size[1]}x{size[0]} in "
        f"{time.perf_counter() - t0:.1f} s; best Dice loss mean {np.mean(outl[:, 0]):.3f}")
    return Candidates(outR, outt, outl)


# ============================================================================ smooth selection
def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    sh = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*sh, 3)


def select_sequence(cands: Candidates, cfg: SmoothConfig) -> np.ndarray:
    """[N] candidate index per view minimizing Dice + rotation acceleration (second-order Viterbi).

    Cost of a choice: ``sum_i dice_i / sigma_dice + sum_i min(|w_i - w_{i-1}| / sigma_acc, cap)
    + sum_i |w_i| / sigma_vel`` with ``w_i = log(R_{i+1} R_i^T)`` the frame-to-frame rotation
    (camera frame, degrees). The state is the pair (candidate at i-1, candidate at i), so the
    constant-velocity term is exact; C^3 work per view.
    """
    L = cands.loss
    N, C = L.shape
    finite = np.isfinite(L)
    unary = np.where(finite, L / cfg.sigma_dice, 1e9)
    if N == 1:
        return np.array([int(np.argmin(unary[0]))])
    # rel[i, a, b]: rotation from candidate a at view i to candidate b at view i + 1
    rel = _rotvec(np.einsum("nbij,nakj->nabik", cands.R[1:], cands.R[:-1]))  # [N-1, C, C, 3]
    rel_deg = np.degrees(rel)
    speed = np.linalg.norm(rel_deg, axis=-1) / cfg.sigma_velocity_deg  # [N-1, C, C]
    D = unary[0][:, None] + unary[1][None, :] + speed[0]  # D[a, b]: a at 0, b at 1
    back = []
    for i in range(1, N - 1):
        acc = np.linalg.norm(rel_deg[i][None, :, :] - rel_deg[i - 1][:, :, None], axis=-1)  # [a, b, c]
        cost = D[:, :, None] + np.minimum(acc / cfg.sigma_acceleration_deg, cfg.acceleration_cap)
        cost = cost + speed[i][None] + unary[i + 1][None, None, :]
        back.append(np.argmin(cost, 0))  # [b, c] -> a
        D = np.min(cost, 0)
    b, c = np.unravel_index(int(np.argmin(D)), D.shape)
    idx = [c, b]
    for bk in reversed(back):
        a = bk[idx[-1], idx[-2]]
        idx.append(a)
    return np.array(idx[::-1], dtype=np.int64)


def _exp_np(w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    sh = w.shape[:-1]
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(*sh, 3, 3)


@dataclass
class ConstantRate:
    """A constant angular velocity trajectory ``R_j = exp((j - i) w) R_i`` (camera-frame rate).

    Attributes:
        w: [3] rotation per frame (rad, camera frame). R_ref: [3, 3] rotation at view ``ref``.
        assignment: [N] the candidate matched to each view's prediction, -1 where none is close.
        inliers: fraction of views with a matched candidate.
    """

    w: np.ndarray
    ref: int
    R_ref: np.ndarray
    assignment: np.ndarray
    inliers: float

    def predict(self, n: int) -> np.ndarray:
        """[n, 3, 3] the model's rotation at every view."""
        k = np.arange(n) - self.ref
        return _exp_np(k[:, None] * self.w[None]) @ self.R_ref


def fit_constant_rate(
    cands: Candidates, cfg: SmoothConfig, hypotheses: int = 1, gaps: Sequence[int] = (1, 2, 3)
) -> list[ConstantRate]:
    """RANSAC-style fits of a constant-rate rotation to the candidates of every view.

    Every pair of candidates of views ``i`` and ``i + k`` (k in ``gaps``) proposes a rate
    ``w = log(R_{i+k} R_i^T) / k``. A proposal costs, per view, ``min(a / outlier_deg, cap) +
    dice / sigma_dice`` for its best candidate (``a``: angle between candidate and prediction);
    the cheapest proposals are polished by least squares on their inliers (``a < outlier_deg``).
    One consistent branch comes out even when a symmetric model's candidates mix several (a
    box's 180-degree twins), and views whose search failed get the prediction.

    Args:
        hypotheses: how many distinct trajectories to return, best first. Several are worth
            refining: the depth-reversed twin of a nearly mirror-symmetric object is as smooth
            and, at the search resolution, nearly as good as the truth.

    Returns:
        Up to ``hypotheses`` fits whose predicted trajectories differ by more than
        ``outlier_deg`` on average.
    """
    R, L = cands.R, cands.loss
    N, C = L.shape
    unary = np.where(np.isfinite(L), L / cfg.sigma_dice, 1e6)
    W, I, R0 = [], [], []
    for k in gaps:
        if k >= N:
            continue
        rel = _rotvec(np.einsum("nbij,nakj->nabik", R[k:], R[:-k]))  # [N-k, C, C, 3]
        ok = np.isfinite(L[:-k])[:, :, None] & np.isfinite(L[k:])[:, None, :]
        ok &= np.linalg.norm(rel, axis=-1) / k <= math.radians(cfg.max_rate_deg)
        ii, aa, bb = np.nonzero(ok)
        W.append(rel[ii, aa, bb] / k)
        I.append(ii)
        R0.append(R[ii, aa])
    if not W:  # one view
        return [ConstantRate(np.zeros(3), 0, R[0, 0], np.zeros(N, dtype=np.int64), 1.0)]
    W, I, R0 = np.concatenate(W), np.concatenate(I), np.concatenate(R0)
    if not len(W):
        return []
    sig = cfg.outlier_deg
    costs = []
    for h0 in range(0, len(W), 512):  # chunks of proposals bound the memory
        sl = slice(h0, h0 + 512)
        n = np.arange(N)[None, :] - I[sl, None]  # [H, N]
        P = _exp_np(n[..., None] * W[sl, None, :]) @ R0[sl, None]  # [H, N, 3, 3]
        ang = geodesic_deg(P[:, :, None], R[None])  # [H, N, C]
        costs.append((np.minimum(ang / sig, cfg.acceleration_cap) + unary[None]).min(-1).sum(-1))
    order = np.argsort(np.concatenate(costs))
    out: list[ConstantRate] = []
    for h in order[: 50 * hypotheses]:
        model = ConstantRate(W[h], int(I[h]), R0[h], np.zeros(N, dtype=np.int64), 0.0)
        P0 = model.predict(N)
        if any(geodesic_deg(P0, o.predict(N)).mean() < sig for o in out):
            continue
        for _ in range(2):  # polish on the inliers, then re-match
            ang = geodesic_deg(model.predict(N)[:, None], R)  # [N, C]
            score = np.where(ang < sig, ang / sig + unary, np.inf)
            assign = np.where(np.isfinite(score).any(1), np.argmin(score, 1), -1)
            good = np.nonzero(assign >= 0)[0]
            if len(good) >= 2:
                model = _polish_rate(model, R[good, assign[good]], good)
            model.assignment, model.inliers = assign, float(len(good) / N)
        if any(geodesic_deg(model.predict(N), o.predict(N)).mean() < sig for o in out):
            continue
        out.append(model)
        if len(out) == hypotheses:
            break
    return out


def _polish_rate(model: ConstantRate, Rg: np.ndarray, views: np.ndarray) -> ConstantRate:
    """Least squares on ``sum_j |log(R_j (exp((j - ref) w) R_ref)^T)|^2`` over matched views."""
    w = torch.tensor(model.w, dtype=torch.float64, requires_grad=True)
    d = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    Rr = torch.tensor(model.R_ref, dtype=torch.float64)
    Rt = torch.tensor(Rg, dtype=torch.float64)
    k = torch.tensor(views - model.ref, dtype=torch.float64)
    opt = torch.optim.LBFGS([w, d], max_iter=50, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        P = so3_exp(k[:, None] * w[None]) @ (so3_exp(d) @ Rr)
        loss = so3_log(Rt @ P.transpose(1, 2)).square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        R_ref = (so3_exp(d) @ Rr).numpy()
    return ConstantRate(w.detach().numpy(), model.ref, R_ref, model.assignment, model.inliers)


def _slerp_mid(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w = Rotation.from_matrix(R2 @ R1.T).as_rotvec()
    return Rotation.from_rotvec(0.5 * w).as_matrix() @ R1


def _predictions(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each view's pose predicted from its neighbours at constant velocity ([N, 3, 3], [N, 3])."""
    from scipy.spatial.transform import Rotation

    N = len(R)
    Rp, tp = R.copy(), t.copy()
    for i in range(1, N - 1):
        Rp[i], tp[i] = _slerp_mid(R[i - 1], R[i + 1]), 0.5 * (t[i - 1] + t[i + 1])
    if N >= 3:
        w = Rotation.from_matrix(R[2] @ R[1].T).as_rotvec()
        Rp[0], tp[0] = Rotation.from_rotvec(-w).as_matrix() @ R[1], 2 * t[1] - t[2]
        w = Rotation.from_matrix(R[-2] @ R[-3].T).as_rotvec()
        Rp[-1], tp[-1] = Rotation.from_rotvec(w).as_matrix() @ R[-2], 2 * t[-2] - t[-3]
    return Rp, tp


def repair_outliers(R: np.ndarray, t: np.ndarray, threshold_deg: float, max_fraction: float = 0.34) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Replace views that break the constant-velocity pattern by their neighbours' interpolation.

    Greedy: the view furthest from its prediction (more than ``threshold_deg``) is replaced,
    the predictions are recomputed, and so on (at most ``max_fraction`` of the views).

    Returns:
        R [N, 3, 3], t [N, 3] and the replaced view indices.
    """
    R, t = R.copy(), t.copy()
    N = len(R)
    replaced: list[int] = []
    if N < 4:
        return R, t, replaced
    for _ in range(int(max_fraction * N)):
        Rp, tp = _predictions(R, t)
        err = geodesic_deg(R, Rp)
        i = int(np.argmax(err))
        if err[i] <= threshold_deg:
            break
        R[i], t[i] = Rp[i], tp[i]
        replaced.append(i)
    return R, t, replaced


# ============================================================================ joint refinement
def _trajectory_prior(R: Tensor, t: Tensor, zbar: float) -> tuple[Tensor, Tensor]:
    """Mean squared second differences of the rotation increments (rad^2) and translations (/ depth^2)."""
    if R.shape[0] < 3:
        z = R.new_zeros(())
        return z, z
    w = so3_log(R[1:] @ R[:-1].transpose(1, 2))
    acc_r = (w[1:] - w[:-1]).square().sum(-1).mean()
    acc_t = (t[2:] - 2 * t[1:-1] + t[:-2]).square().sum(-1).mean() / zbar**2
    return acc_r, acc_t


def refine_poses(
    renderer: SilhouetteRenderer,
    masks: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    cfg: RefineConfig,
    smooth: SmoothConfig,
    resolutions: Sequence[int],
    shape: Literal["fixed", "scale", "deform"] = "fixed",
    fp_weight: float = 0.5,
    seed: int = 0,
    log: Callable[[str], None] = lambda m: None,
    progress: Callable[[Tensor, Tensor], None] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """All cameras at once: silhouette loss + constant-velocity prior, coarse to fine.

    ``progress(R, t)``, when given, sees the current cameras (model frame) a few times per stage.

    Args:
        renderer: the model.
        masks: [N, H, W] full-resolution silhouettes; K: [N, 3, 3] at that resolution.
        R, t: [N, 3, 3], [N, 3] initial cameras (model frame).
        resolutions: image heights of the stages.
        shape: keep the model (``fixed``), fit its three axis scales (``scale``: a box's side
            lengths) or per-vertex offsets (``deform``, with a Laplacian penalty on the offsets,
            so the rest shape is the model's and sharp plates stay sharp).
        fp_weight: Tversky weight of false-positive pixels (0.5: the Dice loss). A visual hull
            is a superset of the object, thickest where no view saw it edge-on: a lower weight
            stops that excess from pulling the cameras.

    Returns:
        R, t, the per-view loss [N] at the last stage, and the fitted vertices [V, 3] (None
        when ``shape="fixed"``).
    """
    N = R.shape[0]
    R, t = R.detach().float().clone(), t.detach().float().clone()
    gen = torch.Generator().manual_seed(seed)
    V0 = renderer.V
    log_s = torch.zeros(3, requires_grad=True) if shape == "scale" else None
    offs = torch.zeros_like(V0, requires_grad=True) if shape == "deform" else None
    topo = None
    if offs is not None:
        from studio.geometry import MeshTopology, mean_edge_length

        topo = MeshTopology(renderer.F, V0.shape[0])
        edge = float(mean_edge_length(V0, renderer.F))

    def vertices() -> Tensor | None:
        if log_s is not None:
            return V0 * torch.exp(log_s - log_s.mean())
        if offs is not None:
            return V0 + offs
        return None

    loss_fn = dice_loss if fp_weight == 0.5 else (lambda p, g: tversky_loss(p, g, fp_weight))
    dice = torch.ones(N)
    for res in resolutions:
        m, Kr, size = _resize(masks, K, res)
        rho, s_xy, s_z = _scales(Kr, t, renderer.radius)
        zbar = float(t[:, 2].mean())
        u = torch.zeros(N, 3, requires_grad=True)
        w = torch.zeros(N, 3, requires_grad=True)
        groups = [{"params": [u, w], "lr": cfg.lr_px, "base": cfg.lr_px}]
        if log_s is not None:
            groups.append({"params": [log_s], "lr": cfg.lr_shape, "base": cfg.lr_shape})
        if offs is not None:  # in pixels of the stage, like the cameras
            px = float((zbar / Kr[:, 1, 1]).mean())
            groups.append({"params": [offs], "lr": cfg.lr_px * px, "base": cfg.lr_px * px})
        opt = torch.optim.Adam(groups)
        t0 = time.perf_counter()
        for k in range(cfg.steps):
            for g in opt.param_groups:
                g["lr"] = _cosine(k, cfg.steps, g["base"])
            Rk, tk = _pose(R, t, u, w, rho, s_xy, s_z)
            idx = torch.arange(N) if not cfg.batch_views or cfg.batch_views >= N else torch.randperm(N, generator=gen)[: cfg.batch_views]
            loss = loss_fn(renderer(Rk[idx], tk[idx], Kr[idx], size, vertices()), m[idx]).mean()
            if smooth.enabled:
                acc_r, acc_t = _trajectory_prior(Rk, tk, zbar)
                loss = loss + smooth.rotation_weight * acc_r + smooth.translation_weight * acc_t
            if offs is not None:
                loss = loss + cfg.deform_laplacian * topo.laplacian(offs).square().sum(-1).mean() / edge**2
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if progress is not None and (k + 1) % max(1, cfg.steps // 5) == 0:
                progress(Rk.detach(), tk.detach())
        with torch.no_grad():
            R, t = _pose(R, t, u, w, rho, s_xy, s_z)
            # re-orthonormalize (exp keeps R a rotation up to round-off that accumulates over stages)
            U, _, Vh = torch.linalg.svd(R)
            R = U @ Vh
            V = vertices()
            dice = torch.cat([loss_fn(renderer(R[i : i + 16], t[i : i + 16], Kr[i : i + 16], size, V), m[i : i + 16])
                              for i in range(0, N, 16)])
            acc_r, acc_t = _trajectory_prior(R, t, zbar)
        log(f"refine at {size[1]}x{size[0]}{'' if shape == 'fixed' else ' (' + shape + ')'}: "
            f"{'Dice' if fp_weight == 0.5 else 'Tversky'} loss {float(dice.mean()):.4f}, rotation acceleration "
            f"{math.degrees(math.sqrt(float(acc_r))):.2f} deg rms, {cfg.steps} steps in {time.perf_counter() - t0:.1f} s")
    V = vertices()
    return R, t, dice, None if V is None else V.detach()


# ================================================================================= model refit
def soft_visual_hull(
    R: Tensor,
    t: Tensor,
    K: Tensor,
    masks: Tensor,
    extent: float,
    resolution: int = 80,
    dilation_px: float = 1.5,
    outlier_views: float = 0.05,
    max_faces: int = 3000,
) -> tuple[Tensor, Tensor]:
    """A visual hull that tolerates pose errors: the model refit of the alternation.

    A grid point inside ``[-extent, extent]^3`` survives when, in all but
    ``floor(outlier_views * N)`` views, it projects within ``dilation_px`` pixels of the mask.
    The tolerance is raised to half a grid cell in each view so that structures thinner than a
    cell (a 4 cm solar panel) keep a layer of points. Marching cubes, then components under 1 %
    of the volume are dropped and the mesh is decimated (quadric edge collapse) to ``max_faces``.

    Args:
        R, t, K: [N, 3, 3], [N, 3], [N, 3, 3] cameras (model frame, pixels of ``masks``).
        masks: [N, H, W] silhouettes.

    Returns:
        V [V, 3] float32, F [F, 3] int64, outward (counter-clockwise) faces.

    Raises:
        ValueError: nothing survives (the cameras disagree).
    """
    import trimesh
    from scipy.ndimage import distance_transform_edt
    from skimage.measure import marching_cubes

    N, H, W = masks.shape
    fg = masks.cpu().numpy() > 0.5
    dist = torch.from_numpy(np.stack([distance_transform_edt(~f) for f in fg]).astype(np.float32))  # [N, H, W]
    ax = torch.linspace(-extent, extent, resolution)
    pts = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    cell = 2 * extent / (resolution - 1)
    misses = torch.zeros(len(pts), dtype=torch.int32)
    for i in range(N):
        Xc = pts @ R[i].T.float() + t[i].float()
        z = Xc[:, 2]
        uv = (Xc @ K[i].T.float())[:, :2] / z.clamp(min=1e-9)[:, None]
        u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
        inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = torch.full((len(pts),), float("inf"))
        d[inside] = dist[i, v[inside], u[inside]]
        tol = max(dilation_px, 0.5 * cell * float(K[i, 1, 1]) / float(t[i, 2]))
        misses += (d > tol).int()
    occ = (misses <= int(outlier_views * N)).reshape(resolution, resolution, resolution)
    if int(occ.sum()) < 8:
        raise ValueError("the refitted visual hull is empty: the recovered cameras disagree with each other")
    grid = np.pad(occ.numpy().astype(np.float32), 1)
    Vm, Fm, _, _ = marching_cubes(grid, level=0.5, spacing=(cell, cell, cell))
    Vm = Vm - cell - extent
    mesh = trimesh.Trimesh(Vm, Fm, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's centre of mass of flat bits
            vols = np.array([abs(p.volume) for p in parts])
        mesh = trimesh.util.concatenate([p for p, v in zip(parts, vols) if v >= 0.01 * vols.sum()])
    if len(mesh.faces) > max_faces:
        import pymeshlab

        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices), face_matrix=np.asarray(mesh.faces, dtype=np.int32)))
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(max_faces), preservenormal=True, preservetopology=True)
        cm = ms.current_mesh()
        mesh = trimesh.Trimesh(cm.vertex_matrix(), cm.face_matrix(), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return torch.tensor(np.asarray(mesh.vertices), dtype=torch.float32), torch.tensor(np.asarray(mesh.faces), dtype=torch.int64)


# ==================================================================================== pipeline
@dataclass
class PoseResult:
    """Recovered cameras and the model they were fitted with, in the output frame.

    Attributes:
        R, t: [N, 3, 3], [N, 3] (``X_camera = R X + t``).
        K: [N, 3, 3] intrinsics used.
        dice: [N] final Dice loss per view (full resolution of the last stage).
        vertices, faces: the final model ([V, 3], [F, 3]).
        model_kind: how the model was made.
        stages: log of the pipeline stages (name, seconds, mean Dice).
        replaced_views: views whose pose came from the trajectory fit (no search candidate
            agreed with it) or, for the Viterbi selection, from their neighbours' interpolation.
        mirrored: whether the depth-reversed solution won the Necker check (the model, and the
            frame of the cameras, are then the mirror image of the initial model's).
    """

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    dice: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    model_kind: str
    stages: list[dict] = field(default_factory=list)
    replaced_views: list[int] = field(default_factory=list)
    mirrored: bool = False


def _stage_resolutions(cfg: RefineConfig, height: int) -> list[int]:
    out = sorted({min(int(r), height) for r in cfg.resolutions})
    return out or [height]


def _initial_trajectories(
    renderer: SilhouetteRenderer, masks: Tensor, K: Tensor, cands: Candidates, cfg: PoseFitConfig, log
) -> list[tuple[Tensor, Tensor, str, list[int]]]:
    """Trajectory hypotheses from the candidates: constant-rate fits and a Viterbi selection.

    Returns:
        (R [N, 3, 3], t [N, 3], how it was chosen, views that got a prediction) per hypothesis.
    """
    N = cands.loss.shape[0]
    rows = np.arange(N)
    as_t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    if not cfg.smooth.enabled or N < 3:
        idx = np.argmin(cands.loss, 1) if not cfg.smooth.enabled or N < 2 else select_sequence(cands, cfg.smooth)
        return [(as_t(cands.R[rows, idx]), as_t(cands.t[rows, idx]), "best candidate", [])]
    out = []
    for k, rate in enumerate(fit_constant_rate(cands, cfg.smooth, cfg.smooth.hypotheses)):
        if rate.inliers < cfg.smooth.min_inliers:
            continue
        a = rate.assignment
        R = rate.predict(N)
        t = np.zeros((N, 3))
        hit = a >= 0
        R[hit], t[hit] = cands.R[rows[hit], a[hit]], cands.t[rows[hit], a[hit]]
        miss = np.nonzero(~hit)[0].tolist()
        R, t = as_t(R), as_t(t)
        if miss:
            m, Kc, size = _resize(masks[miss], K[miss], cfg.search.resolution)
            xy, area = _mask_stats(m, Kc)
            t[miss] = _place(renderer, R[miss], Kc, xy, area, size).float()
        log(f"constant-rate fit {k + 1}: {math.degrees(float(np.linalg.norm(rate.w))):.2f} deg per frame, "
            f"{100 * rate.inliers:.0f} % of the views match a candidate" + (f"; predicted views {miss}" if miss else ""))
        out.append((R, t, f"constant-rate {k + 1}", miss))
    # the Viterbi selection is always a hypothesis too: it needs no constant rate
    idx = select_sequence(cands, cfg.smooth)
    R, t, replaced = repair_outliers(cands.R[rows, idx], cands.t[rows, idx], cfg.smooth.outlier_deg)
    log("second-order Viterbi selection" + (f", replaced outlier views {replaced} by interpolation" if replaced else ""))
    out.append((as_t(R), as_t(t), "viterbi", replaced))
    return out


def recover_poses(
    masks: Tensor,
    K: Tensor,
    cfg: PoseFitConfig | None = None,
    init_mesh: tuple[Tensor, Tensor] | None = None,
    init_cameras: tuple[Tensor, Tensor] | None = None,
    log: Callable[[str], None] = print,
    progress: Callable[[np.ndarray, np.ndarray, str], None] | None = None,
) -> PoseResult:
    """Cameras of every view from silhouettes alone (see the module docstring).

    Args:
        masks: [N, H, W] silhouettes in time order.
        K: [N, 3, 3] (or [3, 3]) intrinsics, pixels of ``masks``.
        cfg: settings (``fit_preset("default")`` when None).
        init_mesh: (V, F) model in its own frame; None fits a box (or ellipsoid) to the masks.
        init_cameras: (R, t) noisy cameras in the frame of ``init_mesh`` (skips the search).
        progress: ``progress(R [N, 3, 3], t [N, 3], stage)``, the current estimate in the output
            frame, called after the search and a few times per refinement stage (the studio
            shows the frusta converging with it).

    Returns:
        PoseResult in the frame of ``init_mesh`` (its units), or of the fitted box (bounding
        radius 1, centred at 0) when none is given.
    """
    cfg = cfg or PoseFitConfig()
    masks = masks.float()
    N, H, W = masks.shape
    K = torch.as_tensor(K, dtype=torch.float32)
    K = K.expand(N, 3, 3).clone() if K.dim() == 2 else K.float()
    stages: list[dict] = []
    t_start = time.perf_counter()

    def stage(name: str, t0: float, dice: Tensor | np.ndarray | None = None, **kw) -> None:
        d = {"stage": name, "seconds": round(time.perf_counter() - t0, 2)}
        if dice is not None:
            d["dice_loss"] = round(float(np.mean(np.asarray(dice))), 5)
        d.update(kw)
        stages.append(d)

    # model in the normalized frame (bounding radius 1 about the origin)
    if init_mesh is not None:
        V0, F0 = (torch.as_tensor(init_mesh[0], dtype=torch.float32), torch.as_tensor(init_mesh[1], dtype=torch.int64))
        center = 0.5 * (V0.min(0).values + V0.max(0).values)
        scale = float((V0 - center).norm(dim=-1).max())
        Vn, Fm = (V0 - center) / scale, F0
        kind, fit_box = "mesh", False
    else:
        shape = cfg.model.init_shape
        parts = parts_from_silhouettes(masks, K) if shape in ("auto", "parts") else None
        if shape == "parts" and parts is None:
            log("the silhouettes show no wings (edge-on thin, face-on wide) for a parts model; using a box")
        center, scale = torch.zeros(3), 1.0  # a model of our own: its frame is the output's
        if parts is not None:
            Vp = torch.as_tensor(parts[0], dtype=torch.float32)
            mid = 0.5 * (Vp.min(0).values + Vp.max(0).values)
            Vn = (Vp - mid) / float((Vp - mid).norm(dim=-1).max())  # bounding radius 1, like the box
            Fm, kind, fit_box = torch.as_tensor(parts[1], dtype=torch.int64), f"parts: {parts[2]}", False
        else:
            box = "box" if shape in ("auto", "parts") else shape
            Vn, Fm, half = initial_model(masks, K, box)
            kind, fit_box = f"{box} (half sides {np.round(half, 3).tolist()})", True
        log(f"initial model: {kind}")
    renderer = SilhouetteRenderer(Vn, Fm)
    res_all = _stage_resolutions(cfg.refine, H)

    def emit(label: str):
        """A refine_poses progress hook reporting in the output frame (see the end)."""
        if progress is None:
            return None
        c = center.double().numpy()

        def hook(R_: Tensor, t_: Tensor) -> None:
            Rn_ = R_.detach().double().numpy()
            progress(Rn_, scale * t_.detach().double().numpy() - np.einsum("nij,j->ni", Rn_, c), label)

        return hook

    first = res_all[: max(1, len(res_all) - 1)] if cfg.model.rounds > 0 else res_all
    if init_cameras is not None:
        R = torch.as_tensor(init_cameras[0], dtype=torch.float32)
        t = torch.as_tensor(init_cameras[1], dtype=torch.float32)
        t = (torch.einsum("nij,j->ni", R, center) + t) / scale  # the cameras seeing the normalized model
        hyps = [(R, t, "given cameras", [])]
    else:
        t0 = time.perf_counter()
        cands = coarse_search(renderer, masks, K, cfg.search, log, cfg.seed)
        hyps = _initial_trajectories(renderer, masks, K, cands, cfg, log)
        stage("coarse search + selection", t0, None, hypotheses=[h[2] for h in hyps])
        if progress is not None:
            emit(f"coarse search: {hyps[0][2]}")(hyps[0][0], hyps[0][1])

    # refine the hypotheses on the initial model (a box's three side lengths too), stage by
    # stage, dropping those whose loss is more than 20 % above the best
    t0 = time.perf_counter()
    live = [(R, t, None, None, how, miss) for R, t, how, miss in hyps]
    for res in first:
        done = []
        for R, t, _, Vh, how, miss in live:
            if len(live) > 1:
                log(f"hypothesis {how}:")
            r_h = renderer if Vh is None else SilhouetteRenderer(Vh, Fm)
            Rh, th, dh, Vn_ = refine_poses(r_h, masks, K, R, t, cfg.refine, cfg.smooth, [res],
                                           "scale" if fit_box else "fixed", seed=cfg.seed, log=log,
                                           progress=emit(f"refining {how} at {res} px"))
            done.append((Rh, th, dh, Vn_ if Vn_ is not None else Vh, how, miss))
        best_loss = min(float(d[2].mean()) for d in done)
        live = sorted((d for d in done if float(d[2].mean()) <= 1.2 * best_loss), key=lambda d: float(d[2].mean()))
    R, t, dice, Vfit, selection, replaced = live[0]
    stage(f"refine on the {kind.split(' ')[0]}", t0, dice, chosen=selection, kept=[d[4] for d in live])
    if Vfit is not None:
        renderer = SilhouetteRenderer(Vfit, Fm)

    mirrored = False
    mc, rc = cfg.model, cfg.refine
    shape = "deform" if mc.deform else "fixed"
    M = torch.diag(torch.tensor([1.0, 1.0, -1.0]))
    for rnd in range(mc.rounds):
        t0 = time.perf_counter()
        dil = mc.hull_dilation_px[min(rnd, len(mc.hull_dilation_px) - 1)]
        outl = mc.hull_outlier_views[min(rnd, len(mc.hull_outlier_views) - 1)]
        res = res_all[-2:] if rnd == 0 else res_all[-1:]

        def hull(R_h: Tensor, t_h: Tensor, radius: float) -> SilhouetteRenderer:
            Vh, Fh = soft_visual_hull(R_h, t_h, K, masks, 1.4 * radius, mc.hull_resolution, dil, outl, mc.max_faces)
            return SilhouetteRenderer(Vh, Fh)

        if rnd == 0:
            # A tournament on refitted hulls, whose loss tells trajectories apart far better
            # than a box's: the best hypotheses, each with its depth-reversed twin (mirrored
            # hull, M R M cameras: the same weak-perspective images; perspective decides).
            entrants = []
            for R_h, t_h, _, V_h, how, miss in live[: max(1, mc.hull_hypotheses)]:
                r_h = hull(R_h, t_h, renderer.radius if V_h is None else float(V_h.norm(dim=-1).max()))
                entrants.append((r_h, R_h, t_h, how, miss, False))
                if mc.necker_check:
                    r_m = SilhouetteRenderer(r_h.V @ M, r_h.F[:, [0, 2, 1]])
                    entrants.append((r_m, M @ R_h @ M, t_h, how, miss, True))
            results = []
            for r_e, R_e, t_e, how, miss, mir in entrants:
                if len(entrants) > 1:
                    log(f"round 1 entrant: {how}{', depth-reversed' if mir else ''} ({len(r_e.F)} faces):")
                fit = refine_poses(r_e, masks, K, R_e, t_e, rc, cfg.smooth, res[:1], shape, rc.fp_weight, cfg.seed, log,
                                   emit(f"round 1: {how}{', depth-reversed' if mir else ''} on its hull"))
                results.append((fit, r_e, how, miss, mir))
            (R, t, dice, Vd), r_best, selection, replaced, mirrored = min(results, key=lambda r: float(r[0][2].mean()))
            if len(results) > 1:
                log(f"round 1: kept {selection}{', depth-reversed' if mirrored else ''} (Dice loss {float(dice.mean()):.4f} "
                    f"against {', '.join(f'{float(r[0][2].mean()):.4f}' for r in results)})")
            renderer = r_best if Vd is None else SilhouetteRenderer(Vd, r_best.F)
            res = res[1:]
        else:
            renderer = hull(R, t, renderer.radius)
            log(f"round {rnd + 1}: refitted the model as a visual hull ({len(renderer.F)} faces; "
                f"tolerance {dil:g} px, {100 * outl:g} % of the views)")
        if res:
            R, t, dice, Vd = refine_poses(renderer, masks, K, R, t, rc, cfg.smooth, res, shape, rc.fp_weight, cfg.seed, log,
                                          emit(f"round {rnd + 1}: refining on the hull"))
            if Vd is not None:
                renderer = SilhouetteRenderer(Vd, renderer.F)
        stage(f"round {rnd + 1}: hull refit + refine", t0, dice, faces=int(len(renderer.F)), chosen=selection,
              mirrored=mirrored)

    # back to the output frame: X_out = scale * X_n + center; t_out = scale * t_n - R center
    Rn = R.double().numpy()
    tn = scale * t.double().numpy() - np.einsum("nij,j->ni", Rn, center.double().numpy())
    Vout = (renderer.V.double() * scale + center.double()).numpy()
    log(f"recovered {N} cameras in {time.perf_counter() - t_start:.1f} s; final Dice loss {float(dice.mean()):.4f}")
    if progress is not None:
        progress(Rn, tn, "done")
    kind_out = kind if cfg.model.rounds == 0 else f"visual hull refit ({cfg.model.rounds} rounds) from {kind}"
    return PoseResult(Rn, tn, K.double().numpy(), dice.double().numpy(), Vout, renderer.F.numpy(), kind_out,
                      stages, replaced, mirrored)


# ================================================================================== evaluation
def evaluate_poses(result: PoseResult, truth: Truth) -> dict:
    """Errors of the recovered cameras against the truth after the similarity alignment (JSON-ready)."""
    sim = align_trajectory(result.R, result.t, truth.R, truth.t)
    err = pose_errors(result.R, result.t, truth.R, truth.t, sim, truth.object_center)
    err["alignment"] = sim.to_dict()
    err["truth"] = truth.source
    err["note"] = GAUGE_NOTE
    return err


def trajectory_stats(R: np.ndarray) -> dict:
    """Mean frame-to-frame rotation and rms change of it (degrees): how close to constant velocity."""
    if len(R) < 2:
        return {}
    w = np.degrees(_rotvec(np.einsum("nij,nkj->nik", R[1:], R[:-1])))
    out = {"mean_rotation_per_frame_deg": float(np.linalg.norm(w, axis=1).mean())}
    if len(R) >= 3:
        out["rms_rotation_acceleration_deg"] = float(np.sqrt((np.diff(w, axis=0) ** 2).sum(1).mean()))
    return out


# ====================================================================================== output
def write_dataset(out: Path, seq: ImageSequence, result: PoseResult, R: np.ndarray | None = None, t: np.ndarray | None = None) -> None:
    """The NDS layout with the recovered cameras: views/<name>.png (+ _k, _r, _t), bbox.txt, model.ply.

    ``views/*.png`` are the input RGBA files copied (or composed from images/ + masks/).
    """
    import trimesh

    R = result.R if R is None else R
    t = result.t if t is None else t
    vdir = Path(out) / "views"
    vdir.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(seq.names):
        dst = vdir / f"{name}.png"
        if seq.mask_files is None:
            shutil.copyfile(seq.image_files[i], dst)
        else:
            img = _read_image(seq.image_files[i])
            rgb = np.repeat(img[..., None], 3, -1) if img.ndim == 2 else img[..., :3]
            if rgb.dtype != np.uint8:
                rgb = (rgb.astype(np.float64) / np.iinfo(rgb.dtype).max * 255).round().astype(np.uint8) if np.issubdtype(rgb.dtype, np.integer) else (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
            alpha = (seq.masks[i].numpy() > 0.5).astype(np.uint8) * 255
            iio.imwrite(dst, np.concatenate([rgb, alpha[..., None]], -1))
        np.savetxt(vdir / f"{name}_k.txt", result.K[i])
        np.savetxt(vdir / f"{name}_r.txt", R[i])
        np.savetxt(vdir / f"{name}_t.txt", t[i])
    lights, _ = camera_lights(seq.root, seq.names)  # the sun as the observer saw it: camera axes
    if lights is not None:
        np.savetxt(Path(out) / "light_dirs.txt", lights)
    V = result.vertices
    lo, hi = V.min(0), V.max(0)
    pad = 0.05 * float((hi - lo).max())  # as studio synth pads its bbox.txt
    np.savetxt(Path(out) / "bbox.txt", np.stack([lo - pad, hi + pad]))
    trimesh.Trimesh(V, result.faces, process=False).export(Path(out) / "model.ply")


# ========================================================================================= CLI
@dataclass
class PosesConfig:
    """Recover the cameras of images without calibration from their silhouettes, write an NDS dataset."""

    data: tyro.conf.Positional[Path]
    """Folder with views/*.png (RGBA, alpha = mask) or images/ + masks/, in time order."""
    out: Path = Path("poses")
    """Output folder: NDS layout (views/NNN.png + _k/_r/_t.txt, bbox.txt), model.ply, pose_report.json."""
    init_mesh: Optional[Path] = None
    """Initial model (any trimesh-readable mesh; the cameras come out in its frame and units).
    Without one a box is fitted to the silhouettes."""
    fov: Optional[float] = None
    """Vertical field of view guess, degrees (default: views/*_k.txt when present, else 25)."""
    preset: Literal["default", "fast"] = "default"
    """Settings: default (benchmark) or fast (a few times cheaper)."""
    init_shape: Optional[Literal["auto", "parts", "box", "ellipsoid"]] = None
    """Model measured from the silhouettes without --init-mesh (default: auto, see ModelConfig.init_shape)."""
    cameras: Literal["ignore", "init"] = "ignore"
    """Cameras in views/*_r.txt, _t.txt: ignore them, or refine them (noisy cameras; skips the search)."""
    starts: Optional[int] = None
    """Override: rotations tried per view in the coarse search."""
    search_steps: Optional[int] = None
    """Override: Adam steps from each start of the coarse search."""
    steps: Optional[int] = None
    """Override: Adam steps per refinement stage."""
    rounds: Optional[int] = None
    """Override: model refit / camera refit alternations (0: keep the initial model)."""
    max_resolution: Optional[int] = None
    """Override: largest image height used by the refinement."""
    unordered: bool = False
    """The views are not a time sequence: no smoothness prior."""
    truth: Optional[Path] = None
    """True cameras for the report (default: DATA/poses.json when present)."""
    align_output: bool = False
    """Write the cameras aligned to the truth's frame (evaluation convenience) instead of the model's."""
    threads: Optional[int] = None
    """Torch CPU threads (default: torch's choice)."""
    seed: int = 0
    """Seed of the view mini-batches."""

    def fit_config(self) -> PoseFitConfig:
        cfg = fit_preset(self.preset)
        if self.init_shape is not None:
            cfg.model.init_shape = self.init_shape
        if self.starts is not None:
            cfg.search.starts = int(self.starts)
        if self.search_steps is not None:
            cfg.search.steps = int(self.search_steps)
        if self.steps is not None:
            cfg.refine.steps = int(self.steps)
        if self.rounds is not None:
            cfg.model.rounds = int(self.rounds)
        if self.max_resolution is not None:
            cfg.refine.resolutions = tuple(r for r in cfg.refine.resolutions if r < self.max_resolution) + (int(self.max_resolution),)
        cfg.smooth.enabled = not self.unordered
        cfg.seed = self.seed
        return cfg

    def intrinsics(self, seq: ImageSequence) -> tuple[np.ndarray, str]:
        """[N, 3, 3] intrinsics of ``seq`` and where they came from: ``--fov``, else
        views/*_k.txt, else a 25 degree vertical field of view."""
        N, H, W = len(seq), seq.height, seq.width
        if self.fov is not None:
            if not 0 < self.fov < 170:
                raise ValueError(f"--fov must be in (0, 170) degrees, got {self.fov}")
            return intrinsics_from_fov(self.fov, W, H).double().numpy()[None].repeat(N, 0), f"--fov {self.fov:g}"
        if seq.K is not None:
            return seq.K, "views/*_k.txt"
        return intrinsics_from_fov(25.0, W, H).double().numpy()[None].repeat(N, 0), "default fov 25 deg (no --fov)"

    def run(self, progress: Callable[[np.ndarray, np.ndarray, str], None] | None = None, seq: ImageSequence | None = None) -> int:
        """Recover, write the dataset and the report; ``progress`` as in :func:`recover_poses`
        (its cameras are in the model frame, i.e. before ``--align-output``). ``seq``: the views
        if the caller has read them already (``load_views(self.data, self.truth)``)."""
        from studio.geometry.visual_hull import load_init_mesh

        if self.threads:
            torch.set_num_threads(int(self.threads))
        t_start = time.perf_counter()
        seq = load_views(self.data, self.truth) if seq is None else seq
        N, H, W = len(seq), seq.height, seq.width
        K, k_src = self.intrinsics(seq)
        if self.fov is None and seq.K is None:
            print("warning: no --fov and no views/*_k.txt: assuming a 25 degree vertical field of view", file=sys.stderr)
        mesh = load_init_mesh(self.init_mesh) if self.init_mesh is not None else None
        init_cams = None
        if self.cameras == "init":
            if seq.R is None:
                raise DatasetError(f"{seq.root / 'views'}: --cameras init needs views/<name>_r.txt and _t.txt for every view")
            init_cams = (torch.tensor(seq.R, dtype=torch.float32), torch.tensor(seq.t, dtype=torch.float32))
            if mesh is None:
                mesh = _hull_from_cameras(seq, K)
        cfg = self.fit_config()
        print(f"{N} views {W}x{H} ({seq.layout}) from {self.data}; intrinsics: {k_src}")
        result = recover_poses(seq.masks, torch.tensor(K, dtype=torch.float32), cfg, mesh, init_cams, log=print,
                               progress=progress)

        report: dict = {
            "data": str(Path(self.data).resolve()),
            "views": N,
            "image_size": [W, H],
            "intrinsics": k_src,
            "fov_y_deg": float(math.degrees(2 * math.atan(H / (2 * K[0, 1, 1])))),
            "initial_model": str(self.init_mesh) if self.init_mesh is not None else (cfg.model.init_shape + " fitted to the silhouettes"),
            "model": result.model_kind,
            "frame": ("model frame (the init mesh's units)" if self.init_mesh is not None
                      else "fitted model frame: centred at 0, bounding radius 1")
            + ("; mirrored (z -> -z): the depth-reversed twin fitted better, see model.ply" if result.mirrored else ""),
            "dice_loss": {"mean": float(result.dice.mean()), "max": float(result.dice.max()),
                          "per_view": [round(float(d), 5) for d in result.dice]},
            "trajectory": trajectory_stats(result.R),
            "replaced_views": result.replaced_views,
            "necker_mirrored": result.mirrored,
            "stages": result.stages,
            "config": _jsonable(dataclasses.asdict(cfg)),
        }
        if result.dice.mean() > POOR_FIT_DICE:
            report["warning"] = (
                f"the silhouettes are poorly explained (mean Dice loss {result.dice.mean():.3f} > {POOR_FIT_DICE}): "
                "the cameras are probably wrong. An object spinning about its own long axis defeats the "
                "automatic box; give --init-mesh a rough model of the main parts (a box per part)."
            )
            print(f"warning: {report['warning']}", file=sys.stderr)
        R_out, t_out = result.R, result.t
        truth = seq.truth
        if truth is None and seq.R is not None and self.cameras == "ignore":
            truth = Truth(seq.K if seq.K is not None else K, seq.R, seq.t, str(seq.root / "views" / "*_r.txt, *_t.txt"))
        if truth is not None:
            ev = evaluate_poses(result, truth)
            report["errors"] = ev
            if self.align_output:
                sim = Similarity(ev["alignment"]["scale"], np.array(ev["alignment"]["rotation"]), np.array(ev["alignment"]["translation"]))
                R_out, t_out = sim.cameras(result.R, result.t)
                result = dataclasses.replace(result, vertices=sim.points(result.vertices))
                report["frame"] = "aligned to the truth's frame (--align-output)"
        elif self.align_output:
            raise ValueError("--align-output needs the true cameras (poses.json or --truth)")
        out = Path(self.out)
        write_dataset(out, seq, result, R_out, t_out)
        report["seconds"] = round(time.perf_counter() - t_start, 1)
        (out / "pose_report.json").write_text(json.dumps(report, indent=1) + "\n")
        line = f"wrote {N} cameras to {out} (Dice loss {report['dice_loss']['mean']:.4f})"
        if "errors" in report:
            e = report["errors"]
            line += (f"; vs truth: rotation {e['rotation_error_deg']['mean_geodesic']:.2f} deg mean geodesic "
                     f"(euler xyz {', '.join(f'{x:.2f}' for x in e['rotation_error_deg']['mean_abs_euler_xyz'])}), "
                     f"translation {e['translation_error_pct']['mean']:.2f} % of the camera distance")
        print(line)
        return 0


def _hull_from_cameras(seq: ImageSequence, K: np.ndarray) -> tuple[Tensor, Tensor]:
    """Initial model for ``--cameras init`` without a mesh: a tolerant hull of the given cameras."""
    from studio.data.bbox import estimate_bbox

    R = torch.tensor(seq.R, dtype=torch.float32)
    t = torch.tensor(seq.t, dtype=torch.float32)
    Kt = torch.tensor(K, dtype=torch.float32)
    bb_file = seq.root / "bbox.txt"
    if bb_file.is_file():
        bbox = torch.tensor(_loadtxt(bb_file, 6).reshape(2, 3), dtype=torch.float32)
    else:
        bbox = estimate_bbox(Cameras(Kt, R, t, seq.width, seq.height), seq.masks, dilate_px=4)
    c = 0.5 * (bbox[0] + bbox[1])
    s = float((bbox[1] - bbox[0]).norm() / 2)
    tn = (torch.einsum("nij,j->ni", R, c) + t) / s
    V, F = soft_visual_hull(R, tn, Kt, seq.masks, 1.0, 64, 3.0, 0.1)
    return V * s + c, F


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


if __name__ == "__main__":
    from studio.cli import run_command

    raise SystemExit(run_command(tyro.cli(PosesConfig)))
