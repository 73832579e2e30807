"""Camera recovery from silhouettes: images of an object with no (or noisy) cameras -> NDS dataset.

The LEO study (REFERENCE.md, "LEO: what the satellite study did"; ``leo_3d_structure.txt`` Sec.
3.2) had no calibration for its satellite images: it started from a simple hand-built model,
fitted each view's camera by gradient descent on a Dice loss between the rendered and the true
silhouette, then smoothed the fitted trajectory because the object "is undergoing little to no
acceleration". This package does the same, automatically and more robustly:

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

Modules, in pipeline order: :mod:`~studio.poses.config` (settings and presets),
:mod:`~studio.poses.views` (reading the silhouettes and the truth),
:mod:`~studio.poses.silhouettes` (renderer, Dice loss, pixel-unit pose steps),
:mod:`~studio.poses.models` (initial models, visual hull refit), :mod:`~studio.poses.search`
(coarse search), :mod:`~studio.poses.selection` (smooth selection, trajectory hypotheses),
:mod:`~studio.poses.refine` (joint refinement), :mod:`~studio.poses.pipeline`
(:func:`recover_poses`, evaluation, output), :mod:`~studio.poses.cli` (``studio poses``) and
:mod:`~studio.poses.rotations` (rotations, alignment, pose errors). Every public name is
re-exported here.
"""

from studio.poses.cli import POOR_FIT_DICE, PosesConfig
from studio.poses.config import ModelConfig, PoseFitConfig, RefineConfig, SearchConfig, SmoothConfig, fit_preset
from studio.poses.models import box_from_silhouettes, initial_model, parts_from_silhouettes, soft_visual_hull
from studio.poses.pipeline import GAUGE_NOTE, PoseResult, evaluate_poses, recover_poses, trajectory_stats, write_dataset
from studio.poses.refine import refine_poses
from studio.poses.search import Candidates, coarse_search
from studio.poses.selection import ConstantRate, fit_constant_rate, repair_outliers, select_sequence
from studio.poses.silhouettes import SilhouetteRenderer
from studio.poses.views import ImageSequence, Truth, load_views

__all__ = [
    "Candidates",
    "ConstantRate",
    "GAUGE_NOTE",
    "ImageSequence",
    "ModelConfig",
    "POOR_FIT_DICE",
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
    "parts_from_silhouettes",
    "recover_poses",
    "refine_poses",
    "repair_outliers",
    "select_sequence",
    "soft_visual_hull",
    "trajectory_stats",
    "write_dataset",
]
