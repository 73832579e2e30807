"""``python -m studio poses DATA --out DIR``: the command line of the camera recovery.

:class:`PosesConfig` is the ``poses`` subcommand that :mod:`studio.cli` registers: it reads the
views, recovers the cameras (:func:`studio.poses.pipeline.recover_poses`), writes the NDS
dataset, ``model.ply`` and ``pose_report.json``, and returns the exit code 0. Bad input raises
:class:`~studio.data.dataset.DatasetError` or ``ValueError``, which ``studio.cli.run_command``
turns into a one-line ``error: ...`` and exit code 2.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal, Optional

import numpy as np
import torch
import tyro
from torch import Tensor

from studio.cameras import Cameras, intrinsics_from_fov
from studio.data.dataset import DatasetError
from studio.poses.config import PoseFitConfig, fit_preset
from studio.poses.models import soft_visual_hull
from studio.poses.colmap import SfMConfig, SfMResult, object_frame, run_sfm
from studio.poses.pipeline import PoseResult, evaluate_poses, recover_poses, trajectory_stats, write_dataset
from studio.poses.rotations import Similarity, align_trajectory, pose_errors
from studio.poses.views import ImageSequence, Truth, finite_matrix, load_views

__all__ = ["POOR_FIT_DICE", "REPORT_FILE", "MethodCallback", "PosesConfig"]

REPORT_FILE = "pose_report.json"  # in the output folder, next to views/ and model.ply
MethodCallback = Callable[[str, str, np.ndarray | None, np.ndarray | None], None]
"""``on_method(method, label, R, t)`` of :meth:`PosesConfig.run`: "sfm" or "silhouettes", what it
does or why it was decided (one line), and, when the method is accepted with its cameras, R [N, 3, 3],
t [N, 3] (x_cam = R X + t, the frame of ``progress``) with NaN rows for the views it did not place;
None while it runs or when it was not accepted."""

POOR_FIT_DICE = 0.1  # measured: 0.03-0.05 when right (thin satellites, 128 px), 0.11-0.21 when lost


@dataclass
class PosesConfig:
    """Recover the cameras of images without calibration (structure from motion where the texture
    registers, else silhouettes), write an NDS dataset."""

    data: tyro.conf.Positional[Path]
    """Folder with views/*.png (RGBA, alpha = mask) or images/ + masks/, in time order."""
    out: Path = Path("poses")
    """Output folder: NDS layout (views/NNN.png + _k/_r/_t.txt, bbox.txt), model.ply, pose_report.json."""
    init_mesh: Optional[Path] = None
    """Initial model (any trimesh-readable mesh; the cameras come out in its frame and units).
    Without one a box is fitted to the silhouettes."""
    fov: Optional[float] = None
    """Vertical field of view guess, degrees (default: views/*_k.txt when present, else 25)."""
    method: Literal["auto", "sfm", "silhouettes"] = "auto"
    """auto: structure from motion (pycolmap) where it registers the views, else silhouettes;
    sfm: SfM only (an error when it is not accepted); silhouettes: the silhouette solver only.
    With --init-mesh or --cameras init, auto is silhouettes (their frame is the mesh's)."""
    sfm: SfMConfig = field(default_factory=SfMConfig)
    """Structure from motion: COLMAP's settings and when its result is accepted."""
    preset: Literal["default", "fast"] = "default"
    """Settings of the silhouette solver: default (benchmark) or fast (a few times cheaper)."""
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

    def run(self, progress: Callable[[np.ndarray, np.ndarray, str], None] | None = None, seq: ImageSequence | None = None,
            on_method: MethodCallback | None = None) -> int:
        """Recover, write the dataset and the report (``out / REPORT_FILE``); ``progress`` as in
        :func:`recover_poses` (its cameras are in the model frame, i.e. before ``--align-output``;
        the SfM path calls it once, when every view registered). ``seq``: the views if the caller
        has read them already (``load_views(self.data, self.truth)``). ``on_method``: told when a
        method starts and how it was judged (:data:`MethodCallback`), so that a viewer can say
        which method placed which camera; an accepted SfM run that left views out reports its
        cameras only there."""
        if self.threads:
            torch.set_num_threads(int(self.threads))
        t_start = time.perf_counter()
        seq = load_views(self.data, self.truth) if seq is None else seq
        N = len(seq)
        out = Path(self.out)
        say: MethodCallback = on_method or (lambda *_: None)
        sfm, verdict, frame = self._try_sfm(seq, out, say)
        if frame is not None:
            report, result, kept = self._sfm_report(seq, sfm, verdict, frame)
            R_all, t_all = np.full((N, 3, 3), np.nan), np.full((N, 3), np.nan)
            R_all[kept], t_all[kept] = result.R, result.t
            say("sfm", f"accepted: {verdict.removeprefix('sfm: ')}", R_all, t_all)
            if progress is not None and len(kept) == N:
                progress(result.R, result.t, "done")
        else:
            say("silhouettes", f"silhouette solver on {N} views ({verdict.removeprefix('silhouettes: ')})", None, None)
            report, result = self._silhouettes(seq, progress)
            kept = np.arange(N)
            report["method"] = "silhouettes"
            report["decision"] = verdict
            if sfm is not None:
                report["sfm"] = sfm.report()
                agree = _agreement(sfm, result)
                if agree is not None:
                    report["sfm_agreement"] = agree
            report["registration"] = {n: "silhouettes" for n in seq.names}
        out_seq = seq if len(kept) == N else _subset(seq, kept)
        R_out, t_out = result.R, result.t
        truth = seq.truth
        if truth is None and seq.R is not None and self.cameras == "ignore":
            truth = Truth(seq.K if seq.K is not None else result.K, seq.R, seq.t, str(seq.root / "views" / "*_r.txt, *_t.txt"))
        if truth is not None:
            truth = dataclasses.replace(truth, K=truth.K[kept], R=truth.R[kept], t=truth.t[kept])
            ev = evaluate_poses(result, truth)
            report["errors"] = ev
            if self.align_output:
                sim = Similarity(ev["alignment"]["scale"], np.array(ev["alignment"]["rotation"]), np.array(ev["alignment"]["translation"]))
                R_out, t_out = sim.cameras(result.R, result.t)
                result = dataclasses.replace(result, vertices=sim.points(result.vertices))
                report["frame"] = "aligned to the truth's frame (--align-output)"
        elif self.align_output:
            raise ValueError("--align-output needs the true cameras (poses.json or --truth)")
        write_dataset(out, out_seq, result, R_out, t_out)
        report["seconds"] = round(time.perf_counter() - t_start, 1)
        report["summary"] = _summary(report, seq.names)
        (out / REPORT_FILE).write_text(json.dumps(report, indent=1) + "\n")
        print(report["summary"])
        line = f"wrote {len(kept)} cameras to {out} (Dice loss {report['dice_loss']['mean']:.4f})"
        if "errors" in report:
            e = report["errors"]
            line += (f"; vs truth: rotation {e['rotation_error_deg']['mean_geodesic']:.2f} deg mean geodesic "
                     f"(euler xyz {', '.join(f'{x:.2f}' for x in e['rotation_error_deg']['mean_abs_euler_xyz'])}), "
                     f"translation {e['translation_error_pct']['mean']:.2f} % of the camera distance")
        print(line)
        return 0

    # ------------------------------------------------------------------------ structure from motion
    def _try_sfm(self, seq: ImageSequence, out: Path, say: MethodCallback) -> tuple[SfMResult | None, str, tuple | None]:
        """Run SfM when the method allows it; (its result, the verdict, the object frame
        (R, t, V, F, dice) of its registered views when accepted, else None). ``say`` hears when
        it starts and, when it is not accepted, why (``run`` announces an acceptance)."""
        if self.method == "silhouettes":
            return None, "--method silhouettes", None
        if self.method == "auto" and (self.init_mesh is not None or self.cameras == "init"):
            return None, "silhouettes: --init-mesh / --cameras init fix the frame to the mesh's", None
        known = None
        if self.fov is not None or seq.K is not None:
            known = self.intrinsics(seq)[0]
        say("sfm", f"structure from motion on {len(seq)} views", None, None)
        try:
            sfm = run_sfm(seq, known, self.sfm, log=print, workdir=out / "sfm")
        except ImportError as e:
            if self.method == "sfm":
                raise ValueError(str(e)) from None
            print(f"sfm: skipped: {e}; using the silhouettes", file=sys.stderr)
            say("sfm", f"unavailable ({e})", None, None)
            return None, f"silhouettes: SfM unavailable ({e})", None
        cfg, reg = self.sfm, sfm.registered
        reasons = []
        if sfm.note:
            reasons.append(sfm.note)
        if reg.sum() < 3:
            reasons.append(f"SfM registered {int(reg.sum())} views (< 3)")
        elif sfm.fraction < cfg.accept_fraction:
            reasons.append(f"SfM registered {int(reg.sum())} of {len(seq)} views (< {100 * cfg.accept_fraction:g} %)")
        elif sfm.reprojection_px > cfg.accept_reprojection_px:
            reasons.append(f"SfM's mean reprojection error {sfm.reprojection_px:.2f} px > {cfg.accept_reprojection_px:g} px")
        frame = None
        if not reasons:
            idx = np.nonzero(reg)[0]
            try:
                frame = object_frame(sfm.R[idx], sfm.t[idx], sfm.K[idx], seq.masks[idx])
            except ValueError as e:
                reasons.append(f"the masks disagree with SfM's cameras ({e})")
            else:
                if frame[4].mean() > cfg.accept_mask_dice:
                    reasons.append(f"the masks' visual hull under SfM's cameras explains them poorly "
                                   f"(Dice loss {frame[4].mean():.3f} > {cfg.accept_mask_dice:g})")
                    frame = None
        if reasons:
            verdict = "silhouettes: " + "; ".join(reasons)
            if self.method == "sfm":
                raise ValueError(f"{self.data}: structure from motion was not accepted: {'; '.join(reasons)}")
            print(f"sfm: not accepted ({'; '.join(reasons)}); falling back to the silhouette solver", file=sys.stderr)
            say("sfm", f"not accepted: {'; '.join(reasons)}", None, None)
            return sfm, verdict, None
        verdict = (f"sfm: {int(reg.sum())} of {len(seq)} views registered (>= {100 * cfg.accept_fraction:g} %), "
                   f"reprojection {sfm.reprojection_px:.2f} px, mask Dice loss {frame[4].mean():.3f}")
        return sfm, verdict, frame

    def _sfm_report(self, seq: ImageSequence, sfm: SfMResult, verdict: str, frame: tuple) -> tuple[dict, PoseResult, np.ndarray]:
        """The report and the PoseResult of an accepted SfM run (its registered views only)."""
        R, t, V, F, dice = frame
        kept = np.nonzero(sfm.registered)[0]
        K = sfm.K[kept]
        result = PoseResult(R, t, K, dice, V, F, "visual hull of the masks under the SfM cameras",
                            [{"stage": "structure from motion", **sfm.seconds}])
        report: dict = {
            "data": str(Path(self.data).resolve()),
            "views": len(seq),
            "image_size": [seq.width, seq.height],
            "method": "sfm",
            "decision": verdict,
            "intrinsics": sfm.intrinsics + (" from " + self.intrinsics(seq)[1] if sfm.intrinsics == "fixed" else ""),
            "fov_y_deg": float(math.degrees(2 * math.atan(seq.height / (2 * K[0, 1, 1])))),
            "model": result.model_kind,
            "frame": "object frame: the masks' visual hull under the SfM cameras, centred at 0, bounding radius 1",
            "dice_loss": {"mean": float(dice.mean()), "max": float(dice.max()), "per_view": [round(float(d), 5) for d in dice],
                          "note": "the masks' visual hull reprojected (silhouette coherence), not a fit"},
            "trajectory": trajectory_stats(R),
            "sfm": sfm.report(),
            "registration": {n: ("sfm" if r else "none") for n, r in zip(seq.names, sfm.registered)},
            "written_views": [seq.names[i] for i in kept],
            "config": {"sfm": _jsonable(dataclasses.asdict(self.sfm))},
        }
        if len(kept) < len(seq):
            report["warning"] = (f"{len(seq) - len(kept)} views not registered and left out of the dataset: "
                                 + ", ".join(seq.names[i] for i in range(len(seq)) if not sfm.registered[i]))
            print(f"warning: {report['warning']}", file=sys.stderr)
        return report, result, kept

    # ------------------------------------------------------------------------------- silhouettes
    def _silhouettes(self, seq: ImageSequence, progress) -> tuple[dict, PoseResult]:
        """The silhouette solver on every view; its report and result."""
        from studio.geometry.visual_hull import load_init_mesh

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
        return report, result


def _subset(seq: ImageSequence, idx: np.ndarray) -> ImageSequence:
    """The views ``idx`` of ``seq`` (the ones SfM registered), for writing the dataset."""
    import tempfile

    pick = lambda a: None if a is None else a[idx]  # noqa: E731
    root = seq.root
    if (root / "light_dirs.txt").is_file():  # one row per view of the folder: keep the chosen rows
        from studio.data.loaders import camera_lights

        lights, _ = camera_lights(root, seq.names)
        root = Path(tempfile.mkdtemp(prefix="studio-poses-"))
        np.savetxt(root / "light_dirs.txt", lights[idx])
    return dataclasses.replace(
        seq, masks=seq.masks[torch.as_tensor(idx)], names=[seq.names[i] for i in idx],
        image_files=[seq.image_files[i] for i in idx],
        mask_files=None if seq.mask_files is None else [seq.mask_files[i] for i in idx],
        root=root, K=pick(seq.K), R=pick(seq.R), t=pick(seq.t), truth=None,
    )


def _agreement(sfm: SfMResult, result: PoseResult) -> dict | None:
    """How far the silhouette cameras are from SfM's on the views SfM registered (after the
    similarity alignment): independent methods that agree are evidence a Dice loss is not."""
    idx = np.nonzero(sfm.registered)[0]
    if len(idx) < 3:
        return None
    sim = align_trajectory(result.R[idx], result.t[idx], sfm.R[idx], sfm.t[idx])
    e = pose_errors(result.R[idx], result.t[idx], sfm.R[idx], sfm.t[idx], sim)
    return {"views": len(idx), "rotation_deg_mean": round(e["rotation_error_deg"]["mean_geodesic"], 3),
            "rotation_deg_max": round(e["rotation_error_deg"]["max_geodesic"], 3),
            "note": "silhouette cameras against SfM's partial model on the views it registered, after a similarity alignment"}


def _summary(report: dict, names: list[str]) -> str:
    """One line: which method placed which views, and why."""
    reg = report["registration"]
    by: dict[str, list[str]] = {}
    for n in names:
        by.setdefault(reg[n], []).append(n)

    def views(ns: list[str]) -> str:
        return ", ".join(ns[:8]) + (f", ... ({len(ns)})" if len(ns) > 8 else "")

    parts = [f"{m} {len(ns)} of {len(names)}" + (f" ({views(ns)})" if m == "none" else "") for m, ns in by.items()]
    line = f"poses: {report['method']}: " + "; ".join(parts) + f" [{report['decision']}]"
    if "sfm_agreement" in report:
        a = report["sfm_agreement"]
        line += f"; silhouettes vs SfM's {a['views']} registered views: {a['rotation_deg_mean']:.2f} deg mean"
    return line


def _hull_from_cameras(seq: ImageSequence, K: np.ndarray) -> tuple[Tensor, Tensor]:
    """Initial model for ``--cameras init`` without a mesh: a tolerant hull of the given cameras."""
    from studio.data.bbox import estimate_bbox

    R = torch.tensor(seq.R, dtype=torch.float32)
    t = torch.tensor(seq.t, dtype=torch.float32)
    Kt = torch.tensor(K, dtype=torch.float32)
    bb_file = seq.root / "bbox.txt"
    if bb_file.is_file():
        bbox = torch.tensor(finite_matrix(bb_file, (2, 3), "bounding box"), dtype=torch.float32)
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
