"""The pipeline: :func:`recover_poses` from silhouettes to cameras, its evaluation and output.

Two recoveries of the first cameras, without a model of the user's: the motion searched by
silhouette coherence (:mod:`studio.poses.coherence`: a spin or a torque-free tumble, the model its
visual hull), and the per-view candidates of a model measured from the silhouettes
(:mod:`studio.poses.models`, coarse search :mod:`studio.poses.search`, smooth selection
:mod:`studio.poses.selection`), each refined jointly (:mod:`studio.poses.refine`). The one whose
hull better predicts held-out silhouettes from their neighbours' cameras
(:func:`~studio.poses.coherence.heldout_coherence`; a low Dice loss is no evidence: a wrong
model fits wrong cameras well) goes on to the alternation of model refits (tolerant visual
hulls) and refinements, whose first round is a tournament of the best hypotheses and their
depth-reversed twins. :func:`evaluate_poses` measures the result against
known cameras after the gauge alignment; :func:`write_dataset` writes it as an NDS dataset.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import imageio.v3 as iio
import numpy as np
import torch
from torch import Tensor

from studio.data.images import read_image, rgb
from studio.data.loaders import camera_lights
from studio.poses.coherence import MotionSearchConfig, heldout_coherence, search_motion
from studio.poses.config import PoseFitConfig, RefineConfig
from studio.poses.models import initial_model, parts_from_silhouettes, soft_visual_hull
from studio.poses.refine import refine_poses
from studio.poses.rotations import align_trajectory, pose_errors, so3_log_np
from studio.poses.search import coarse_search
from studio.poses.selection import Hypothesis, trajectory_hypotheses
from studio.poses.silhouettes import SilhouetteRenderer
from studio.poses.views import ImageSequence, Truth

__all__ = ["GAUGE_NOTE", "PoseResult", "evaluate_poses", "recover_poses", "trajectory_stats", "write_dataset"]

GAUGE_NOTE = (
    "Poses from images alone are defined up to a similarity of the world (the gauge: rotating, "
    "moving or scaling the object together with every camera changes no image), so errors are "
    "measured after aligning the recovered trajectory to the truth: rotation by chordal averaging "
    "of R_true_i^T R_i over the views, scale and offset by least squares on the camera centres "
    "(Umeyama with that rotation). The alignment is in 'alignment' (X_true = scale * rotation @ "
    "X_recovered + translation)."
)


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
        evidence: the held-out coherence of each recovery tried (``"motion"``, ``"candidates"``),
            which one was kept (``"chosen"``) and of the final cameras (``"final"``): the mean
            Dice of silhouettes predicted from their neighbours' cameras by the hull of the
            other views (see :func:`~studio.poses.coherence.heldout_coherence`).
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
    evidence: dict = field(default_factory=dict)


def _stage_resolutions(cfg: RefineConfig, height: int) -> list[int]:
    """The refinement's image heights, ascending, capped at the images' ``height``."""
    out = sorted({min(int(r), height) for r in cfg.resolutions})
    return out or [height]


def _output_cameras(R: Tensor, t: Tensor, center: Tensor, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Cameras R [N, 3, 3], t [N, 3] of the normalized frame in the output frame (float64).

    X_out = scale * X_n + center, so t_out = scale * t_n - R center.
    """
    Rn = R.detach().double().numpy()
    return Rn, scale * t.detach().double().numpy() - np.einsum("nij,j->ni", Rn, center.double().numpy())


@dataclass
class _Fit:
    """What every step of :func:`recover_poses` reads (inputs, settings, frame) and what it records."""

    masks: Tensor  # [N, H, W]
    K: Tensor  # [N, 3, 3]
    cfg: PoseFitConfig
    motion: MotionSearchConfig
    log: Callable[[str], None]
    progress: Callable[[np.ndarray, np.ndarray, str], None] | None
    center: Tensor  # [3]: the normalized (model) frame is X_n = (X_out - center) / scale
    scale: float
    res_all: list[int]  # image heights of the refinement stages
    first: list[int]  # those refined before the model refits
    stages: list[dict] = field(default_factory=list)
    evidence: dict = field(default_factory=dict)

    def stage(self, name: str, t0: float, dice: Tensor | np.ndarray | None = None, **kw) -> None:
        """Record a finished stage: its name, seconds since ``t0``, mean Dice loss and ``kw``."""
        d = {"stage": name, "seconds": round(time.perf_counter() - t0, 2)}
        if dice is not None:
            d["dice_loss"] = round(float(np.mean(np.asarray(dice))), 5)
        d.update(kw)
        self.stages.append(d)

    def emit(self, label: str) -> Callable[[Tensor, Tensor], None] | None:
        """A refine_poses progress hook reporting the cameras in the output frame (None without ``progress``)."""
        if self.progress is None:
            return None
        progress = self.progress

        def hook(R_: Tensor, t_: Tensor) -> None:
            progress(*_output_cameras(R_, t_, self.center, self.scale), label)

        return hook


def _measured_model(masks: Tensor, K: Tensor, shape: str, log: Callable[[str], None]) -> tuple[Tensor, Tensor, str, bool]:
    """A model of our own from the silhouettes: V [V, 3] (bounding radius 1), F [F, 3], its kind, whether a box."""
    parts = parts_from_silhouettes(masks, K) if shape in ("auto", "parts") else None
    if shape == "parts" and parts is None:
        log("the silhouettes show no wings (edge-on thin, face-on wide) for a parts model; using a box")
    if parts is not None:
        Vp = torch.as_tensor(parts[0], dtype=torch.float32)
        mid = 0.5 * (Vp.min(0).values + Vp.max(0).values)
        Vn = (Vp - mid) / float((Vp - mid).norm(dim=-1).max())  # bounding radius 1, like the box
        return Vn, torch.as_tensor(parts[1], dtype=torch.int64), f"parts: {parts[2]}", False
    box = "box" if shape in ("auto", "parts") else shape
    Vn, Fm, half = initial_model(masks, K, box)
    return Vn, Fm, f"{box} (half sides {np.round(half, 3).tolist()})", True


def _initial_model(
    masks: Tensor, K: Tensor, cfg: PoseFitConfig, init_mesh: tuple[Tensor, Tensor] | None, own_model: bool,
    log: Callable[[str], None],
) -> tuple[Tensor, float, Tensor, Tensor, str, bool]:
    """The model to start from, in the normalized frame (bounding radius 1 about the origin).

    Returns:
        center [3] and scale of that frame in the output frame, V [V, 3], F [F, 3], how the model
        was made, and whether it is a box whose side lengths are fitted. ``own_model`` False: the
        searched motion's hull will be the model (the box returned is unused).
    """
    if init_mesh is not None:
        V0, F0 = (torch.as_tensor(init_mesh[0], dtype=torch.float32), torch.as_tensor(init_mesh[1], dtype=torch.int64))
        center = 0.5 * (V0.min(0).values + V0.max(0).values)
        scale = float((V0 - center).norm(dim=-1).max())
        return center, scale, (V0 - center) / scale, F0, "mesh", False
    if not own_model:
        Vn, Fm, _ = initial_model(masks, K, "box")  # unused: the motion's hull is the model
        return torch.zeros(3), 1.0, Vn, Fm, "visual hull of the searched motion", False
    Vn, Fm, kind, fit_box = _measured_model(masks, K, cfg.model.init_shape, log)
    log(f"initial model: {kind}")
    return torch.zeros(3), 1.0, Vn, Fm, kind, fit_box  # a model of our own: its frame is the output's


def _initial_hypotheses(
    fit: _Fit, renderer: SilhouetteRenderer, init_cameras: tuple[Tensor, Tensor] | None
) -> list[Hypothesis]:
    """The trajectories to refine on the model: the given cameras, or the coarse search's selections."""
    if init_cameras is not None:
        R = torch.as_tensor(init_cameras[0], dtype=torch.float32)
        t = torch.as_tensor(init_cameras[1], dtype=torch.float32)
        t = (torch.einsum("nij,j->ni", R, fit.center) + t) / fit.scale  # the cameras seeing the normalized model
        return [Hypothesis(R, t, "given cameras", [])]
    t0 = time.perf_counter()
    cands = coarse_search(renderer, fit.masks, fit.K, fit.cfg.search, fit.log, fit.cfg.seed)
    hyps = trajectory_hypotheses(renderer, fit.masks, fit.K, cands, fit.cfg, fit.log)
    fit.stage("coarse search + selection", t0, None, hypotheses=[h.label for h in hyps])
    if fit.progress is not None:
        fit.emit(f"coarse search: {hyps[0].label}")(hyps[0].R, hyps[0].t)
    return hyps


def _refine_on_model(
    fit: _Fit, renderer: SilhouetteRenderer, Fm: Tensor, hyps: list[Hypothesis], fit_box: bool, kind: str
) -> tuple[list[Hypothesis], SilhouetteRenderer]:
    """The hypotheses refined on the initial model (a box's three side lengths too), stage by stage.

    Those whose loss is more than 20 % above the best are dropped after each stage. Returns the
    survivors, best first, and the renderer of the best one's model.
    """
    cfg = fit.cfg
    t0 = time.perf_counter()
    live = hyps
    for res in fit.first:
        done = []
        for h in live:
            if len(live) > 1:
                fit.log(f"hypothesis {h.label}:")
            r_h = renderer if h.vertices is None else SilhouetteRenderer(h.vertices, Fm)
            Rh, th, dh, Vn_ = refine_poses(r_h, fit.masks, fit.K, h.R, h.t, cfg.refine, cfg.smooth, [res],
                                           "scale" if fit_box else "fixed", seed=cfg.seed, log=fit.log,
                                           progress=fit.emit(f"refining {h.label} at {res} px"))
            done.append(dataclasses.replace(h, R=Rh, t=th, dice=dh, vertices=Vn_ if Vn_ is not None else h.vertices))
        best_loss = min(float(d.dice.mean()) for d in done)
        live = sorted((d for d in done if float(d.dice.mean()) <= 1.2 * best_loss), key=lambda d: float(d.dice.mean()))
    fit.stage(f"refine on the {kind.split(' ')[0]}", t0, live[0].dice, chosen=live[0].label, kept=[d.label for d in live])
    if live[0].vertices is not None:
        renderer = SilhouetteRenderer(live[0].vertices, Fm)
    return live, renderer


def _motion_hypotheses(fit: _Fit) -> tuple[list[Hypothesis], list[SilhouetteRenderer]]:
    """The motions searched by silhouette coherence, each refined on its own visual hull, and those hulls."""
    cfg, mc = fit.cfg, fit.cfg.model
    t0 = time.perf_counter()
    found = search_motion(fit.masks, fit.K, fit.motion, fit.log)
    m_live: list[Hypothesis] = []
    m_renderers: list[SilhouetteRenderer] = []
    for k, mh in enumerate(found):
        label = f"motion {k + 1} ({mh.model})"
        R_m, t_m = torch.tensor(mh.R, dtype=torch.float32), torch.tensor(mh.t, dtype=torch.float32)
        Vh, Fh = soft_visual_hull(R_m, t_m, fit.K, fit.masks, 1.4, mc.hull_resolution, mc.hull_dilation_px[0],
                                  mc.hull_outlier_views[0], mc.max_faces)
        r_h = SilhouetteRenderer(Vh, Fh)
        fit.log(f"{label}: refining on its hull ({len(Fh)} faces):")
        Rh, th, dh, _ = refine_poses(r_h, fit.masks, fit.K, R_m, t_m, cfg.refine, cfg.smooth, fit.first[:1], "fixed",
                                     seed=cfg.seed, log=fit.log, progress=fit.emit(f"refining {label}"))
        m_live.append(Hypothesis(Rh, th, label, [], dice=dh, vertices=r_h.V))
        m_renderers.append(r_h)
    fit.stage("motion search + refine on its hull", t0, m_live[0].dice if m_live else None,
              motions=[dict(model=mh.model, coherence=round(mh.score, 4), heldout=round(mh.heldout, 4), params=mh.params)
                       for mh in found])
    return m_live, m_renderers


def _prefer_motion(fit: _Fit, m_live: list[Hypothesis], live: list[Hypothesis]) -> bool:
    """Whether the searched motion goes on: found, and (with candidates to compare) its hull predicts
    held-out silhouettes at least as well as theirs; the scores go to ``fit.evidence``."""
    if not (m_live and live):
        return bool(m_live)
    mcfg = fit.motion
    t0 = time.perf_counter()
    ev = {}
    for name, h in (("motion", m_live[0]), ("candidates", live[0])):
        ev[name] = heldout_coherence(fit.masks, fit.K, h.R, h.t, mcfg.evidence_resolution, mcfg.evidence_grid, mcfg.heldout_every)["heldout"]
    use_motion = ev["motion"] >= ev["candidates"]
    fit.evidence.update(ev)
    fit.log(f"evidence (held-out coherence): motion search {ev['motion']:.4f}, per-view candidates {ev['candidates']:.4f}: "
            f"keeping the {'motion search' if use_motion else 'per-view candidates'}")
    fit.stage("evidence", t0, None, **{k: round(v, 4) for k, v in ev.items()})
    return use_motion


def _hull(fit: _Fit, R: Tensor, t: Tensor, radius: float, dilation_px: float, outlier_views: float) -> SilhouetteRenderer:
    """The model refitted as the masks' tolerant visual hull under cameras R [N, 3, 3], t [N, 3]."""
    mc = fit.cfg.model
    Vh, Fh = soft_visual_hull(R, t, fit.K, fit.masks, 1.4 * radius, mc.hull_resolution, dilation_px, outlier_views,
                              mc.max_faces)
    return SilhouetteRenderer(Vh, Fh)


def _tournament(
    fit: _Fit, live: list[Hypothesis], renderer: SilhouetteRenderer, res: list[int], shape: str,
    dilation_px: float, outlier_views: float,
) -> tuple[Hypothesis, SilhouetteRenderer]:
    """Round 1: the best hypotheses refined on refitted hulls, the lowest loss winning; it and its model's renderer.

    A hull's loss tells trajectories apart far better than a box's. With ``necker_check`` each
    entrant also has its depth-reversed twin (mirrored hull, M R M cameras: the same
    weak-perspective images; perspective decides).
    """
    mc, rc = fit.cfg.model, fit.cfg.refine
    M = torch.diag(torch.tensor([1.0, 1.0, -1.0]))  # z -> -z
    entrants: list[tuple[SilhouetteRenderer, Hypothesis]] = []
    for h in live[: max(1, mc.hull_hypotheses)]:
        radius = renderer.radius if h.vertices is None else float(h.vertices.norm(dim=-1).max())
        r_h = _hull(fit, h.R, h.t, radius, dilation_px, outlier_views)
        entrants.append((r_h, h))
        if mc.necker_check:
            r_m = SilhouetteRenderer(r_h.V @ M, r_h.F[:, [0, 2, 1]])
            entrants.append((r_m, dataclasses.replace(h, R=M @ h.R @ M, mirrored=True)))
    results: list[tuple[Hypothesis, SilhouetteRenderer]] = []
    for r_e, e in entrants:
        twin = ", depth-reversed" if e.mirrored else ""
        if len(entrants) > 1:
            fit.log(f"round 1 entrant: {e.label}{twin} ({len(r_e.F)} faces):")
        R_e, t_e, d_e, V_e = refine_poses(r_e, fit.masks, fit.K, e.R, e.t, rc, fit.cfg.smooth, res, shape, rc.fp_weight,
                                          fit.cfg.seed, fit.log, fit.emit(f"round 1: {e.label}{twin} on its hull"))
        results.append((dataclasses.replace(e, R=R_e, t=t_e, dice=d_e, vertices=V_e), r_e))
    win, r_best = min(results, key=lambda r: float(r[0].dice.mean()))
    if len(results) > 1:
        fit.log(f"round 1: kept {win.label}{', depth-reversed' if win.mirrored else ''} (Dice loss {float(win.dice.mean()):.4f} "
                f"against {', '.join(f'{float(r[0].dice.mean()):.4f}' for r in results)})")
    return win, (r_best if win.vertices is None else SilhouetteRenderer(win.vertices, r_best.F))


def _refit_round(
    fit: _Fit, rnd: int, best: Hypothesis, live: list[Hypothesis], renderer: SilhouetteRenderer
) -> tuple[Hypothesis, SilhouetteRenderer]:
    """Alternation ``rnd``: the model refitted as a visual hull (round 0: the tournament), the cameras refined on it."""
    mc, rc = fit.cfg.model, fit.cfg.refine
    t0 = time.perf_counter()
    dil = mc.hull_dilation_px[min(rnd, len(mc.hull_dilation_px) - 1)]
    outl = mc.hull_outlier_views[min(rnd, len(mc.hull_outlier_views) - 1)]
    res = fit.res_all[-2:] if rnd == 0 else fit.res_all[-1:]
    shape = "deform" if mc.deform else "fixed"
    if rnd == 0:
        best, renderer = _tournament(fit, live, renderer, res[:1], shape, dil, outl)
        res = res[1:]
    else:
        renderer = _hull(fit, best.R, best.t, renderer.radius, dil, outl)
        fit.log(f"round {rnd + 1}: refitted the model as a visual hull ({len(renderer.F)} faces; "
                f"tolerance {dil:g} px, {100 * outl:g} % of the views)")
    if res:
        R, t, dice, Vd = refine_poses(renderer, fit.masks, fit.K, best.R, best.t, rc, fit.cfg.smooth, res, shape,
                                      rc.fp_weight, fit.cfg.seed, fit.log, fit.emit(f"round {rnd + 1}: refining on the hull"))
        best = dataclasses.replace(best, R=R, t=t, dice=dice)
        if Vd is not None:
            renderer = SilhouetteRenderer(Vd, renderer.F)
    fit.stage(f"round {rnd + 1}: hull refit + refine", t0, best.dice, faces=int(len(renderer.F)), chosen=best.label,
              mirrored=best.mirrored)
    return best, renderer


def _result(fit: _Fit, best: Hypothesis, renderer: SilhouetteRenderer, kind: str, t_start: float) -> PoseResult:
    """The final cameras and model in the output frame, with the held-out coherence of the cameras."""
    N = len(fit.masks)
    mcfg = fit.motion
    Rn, tn = _output_cameras(best.R, best.t, fit.center, fit.scale)
    Vout = (renderer.V.double() * fit.scale + fit.center.double()).numpy()
    if N >= 2 * mcfg.heldout_every:  # a confidence that wrong cameras cannot earn (held-out silhouettes)
        fit.evidence["final"] = heldout_coherence(fit.masks, fit.K, best.R, best.t, mcfg.evidence_resolution,
                                                  mcfg.evidence_grid, mcfg.heldout_every)["heldout"]
    fit.log(f"recovered {N} cameras in {time.perf_counter() - t_start:.1f} s; final Dice loss {float(best.dice.mean()):.4f}"
            + (f", held-out coherence {fit.evidence['final']:.4f}" if "final" in fit.evidence else ""))
    if fit.progress is not None:
        fit.progress(Rn, tn, "done")
    rounds = fit.cfg.model.rounds
    kind_out = kind if rounds == 0 else f"visual hull refit ({rounds} rounds) from {kind}"
    return PoseResult(Rn, tn, fit.K.double().numpy(), best.dice.double().numpy(), Vout, renderer.F.numpy(), kind_out,
                      fit.stages, best.replaced, best.mirrored, fit.evidence)


def recover_poses(
    masks: Tensor,
    K: Tensor,
    cfg: PoseFitConfig | None = None,
    init_mesh: tuple[Tensor, Tensor] | None = None,
    init_cameras: tuple[Tensor, Tensor] | None = None,
    log: Callable[[str], None] = print,
    progress: Callable[[np.ndarray, np.ndarray, str], None] | None = None,
    motion: MotionSearchConfig | None = None,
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
        motion: the model-free motion search and which recoveries run (default: both, when
            neither ``init_mesh`` nor ``init_cameras`` is given and the views are a sequence).

    Returns:
        PoseResult in the frame of ``init_mesh`` (its units), or of the fitted box or the
        searched motion's hull (bounding radius ~1, centred at 0) when none is given.
    """
    cfg = cfg or PoseFitConfig()
    masks = masks.float()
    N, H, W = masks.shape
    K = torch.as_tensor(K, dtype=torch.float32)
    K = K.expand(N, 3, 3).clone() if K.dim() == 2 else K.float()
    t_start = time.perf_counter()
    mcfg = motion or MotionSearchConfig()
    run_motion = init_mesh is None and init_cameras is None and cfg.smooth.enabled and N >= 8 and mcfg.paths != "candidates"
    run_candidates = not run_motion or mcfg.paths != "motion"

    center, scale, Vn, Fm, kind, fit_box = _initial_model(masks, K, cfg, init_mesh, run_candidates, log)
    renderer = SilhouetteRenderer(Vn, Fm)
    res_all = _stage_resolutions(cfg.refine, H)
    first = res_all[: max(1, len(res_all) - 1)] if cfg.model.rounds > 0 else res_all
    fit = _Fit(masks, K, cfg, mcfg, log, progress, center, scale, res_all, first)

    live: list[Hypothesis] = []
    if run_candidates:
        hyps = _initial_hypotheses(fit, renderer, init_cameras)
        live, renderer = _refine_on_model(fit, renderer, Fm, hyps, fit_box, kind)
    if run_motion:
        m_live, m_renderers = _motion_hypotheses(fit)
        use_motion = _prefer_motion(fit, m_live, live)
        if use_motion:
            live, renderer, kind = m_live, m_renderers[0], "visual hull of the searched motion"
        fit.evidence["chosen"] = "motion" if use_motion else "candidates"
    else:
        fit.evidence["chosen"] = "candidates"

    best = live[0]
    for rnd in range(cfg.model.rounds):
        best, renderer = _refit_round(fit, rnd, best, live, renderer)
    return _result(fit, best, renderer, kind, t_start)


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
    w = np.degrees(so3_log_np(np.einsum("nij,nkj->nik", R[1:], R[:-1])))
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
            colour = (rgb(read_image(seq.image_files[i])) * 255).round().astype(np.uint8)  # 8-bit input: the same values
            alpha = (seq.masks[i].numpy() > 0.5).astype(np.uint8) * 255
            iio.imwrite(dst, np.concatenate([colour, alpha[..., None]], -1))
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
