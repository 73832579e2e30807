"""``python -m studio <subcommand>``: info, synth, poses, reconstruct, evaluate, render, batch.

Every subcommand is a dataclass (its fields are the flags, their docstrings the help) with a
``run() -> int``, registered in :data:`COMMANDS`. Each exits 0 on success and 2 with a
one-line ``error: ...`` on bad input (a malformed dataset, run folder or mesh), never with a
traceback.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import torch
import tyro

from studio.batch.driver import Batch
from studio.data.synth import SynthConfig
from studio.poses import PosesConfig
from studio.recipe import RunArgs, make_session, resume_config
from studio.runfolder import RunError, RunFolder, RunInfo
from studio.trainer import CheckpointPolicy, Trainer, TrainingInterrupted


# --------------------------------------------------------------------------------- commands
@dataclass
class Info:
    """Print what a dataset folder holds: format, views, resolution, bounding box, what is missing."""

    data: tyro.conf.Positional[Path]
    """Dataset folder (NDS, IDR/NeuS, NeRF-synthetic/Blender or COLMAP layout)."""

    def run(self) -> int:
        from studio.data.info import run_info

        return run_info(self.data)


@dataclass(kw_only=True)
class Reconstruct(RunArgs):
    """Fit a mesh and a neural shader to a dataset (Neural Deferred Shading)."""

    data: tyro.conf.Positional[Path]
    """Dataset folder."""
    out: Path = Path("runs/latest")
    """Run folder to write (mesh.ply, shader.pt, config.json, losses.csv, snapshots/)."""
    snapshot_every: int = 500
    """Write snapshots/mesh_NNNNN.ply and session.pt every N iterations (0: never)."""
    resume: bool = False
    """Continue from OUT/session.pt with the settings saved in OUT/config.json. Setting flags
    given with it (--iterations, --set, --seed, ...; not their defaults) change those settings,
    and each change is printed; --preset starts from that preset's settings instead."""
    profile: bool = False
    """Write profile.json and print the hierarchical timing table at the end."""

    def _session(self, ds, folder: RunFolder, log):
        """The session to train: a new one, or with --resume the saved one and its settings."""
        cfg = self.config()
        if self.resume:
            state = folder.load_state(self.device)  # "nothing to resume from" first
            cfg = resume_config(folder, self.method, self.apply_explicit if self.explicit_settings() else None, log)
        session = make_session(ds, self.method, cfg, device=self.device, log=log, profile=self.profile)
        if self.resume:
            try:  # the session was made with the resumed settings: keep them
                session.load_state_dict(state, keep_settings=True)
            except (KeyError, RuntimeError, ValueError) as e:
                raise RunError(f"{folder.path(RunFolder.STATE)}: cannot continue with these settings "
                               f"({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
            log(f"resumed from {folder.path(RunFolder.STATE)} at iteration {session.iteration}")
        return session

    def run(self) -> int:
        import signal

        from studio.data import load_dataset

        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available")
        self.config()  # a bad preset or --set fails before the data is read
        t0 = time.perf_counter()
        ds = load_dataset(self.data, downscale=self.downscale, holdout=self.holdout, pixel_offset=self.pixel_offset)
        t_read = time.perf_counter() - t0
        bars = _Bars(self.method)
        folder = RunFolder(self.out)
        session = self._session(ds, folder, bars.log)
        session.profiler.totals["reading data"] = t_read
        session.profiler.counts["reading data"] = 1
        info = RunInfo(str(Path(self.data).resolve()), self.holdout, self.downscale, self.pixel_offset, self.device,
                       " ".join(sys.argv))
        print(self._summary(ds, session))
        signal.signal(signal.SIGTERM, _terminate)
        bars.start(session)
        # a field's mesh is a marching-cubes pass: no snapshots of it
        policy = CheckpointPolicy(self.snapshot_every if self.method == "mesh" else 0, self.checkpoint_seconds)
        trainer = Trainer(session, folder, info, policy, on_step=bars.on_step, on_polish=bars.on_polish)
        trainer.on_texture = bars.on_texture
        try:
            trainer.run()
        except TrainingInterrupted as e:
            bars.close()
            print(_interrupted(e.phase, session.iteration, folder.root))
            return 130
        bars.close()
        folder.write_log(bars.logs)
        self._report(session, folder, trainer, time.perf_counter() - t0)
        return 0

    def _summary(self, ds, session) -> str:
        """The line printed before training: the data, the initial model, the threads."""
        return (
            f"{ds.format} dataset {self.data}: {len(ds)} training views"
            + (f", {len(ds.heldout)} held out" if ds.heldout is not None else "")
            + f", {ds.width}x{ds.height}; "
            + (f"initial mesh {session.faces.shape[0]} faces; " if self.method == "mesh" else "radiance field (nerf); ")
            + f"{torch.get_num_threads()} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
            + (" (machine idle: spinning threads)" if os.environ.get("OMP_WAIT_POLICY") == "ACTIVE" else "")
        )

    def _report(self, session, folder: RunFolder, trainer: Trainer, elapsed: float) -> None:
        """Print what a finished run wrote (and with --profile write profile.json and print its table)."""
        out = folder.root
        print(f"done: {session.iteration} iterations in {elapsed:.1f} s; mesh {session.faces.shape[0]} faces -> {out}/mesh.ply"
              + (f", {out}/field.pt" if self.method == "nerf" else "")
              + (f", textured {out}/{RunFolder.GLB}" if trainer.textured and trainer.textured[0] is not None else ""))
        if self.profile:
            from studio.precision import cpu_description

            folder.write_json(RunFolder.PROFILE, session.profiler.rows())
            print(f"machine: {cpu_description()}; {session.precision_choice}")
            print(session.profiler.table())


def _terminate(signum, frame):  # SIGTERM: save like Ctrl-C does
    raise KeyboardInterrupt


def _interrupted(phase: str, iteration: int, root: Path) -> str:
    """What an interrupted run left in its folder ``root``, by the phase it was in."""
    if phase == "training":
        return f"interrupted at iteration {iteration}; saved to {root} (resume with --resume)"
    if phase == "texture":
        return f"texture interrupted; {root} holds the polished run without its texture"
    return f"polish interrupted; {root} holds the shader of iteration {iteration} before it"


class _Bars:
    """The progress bars of a reconstruct run (training, then shader polish, then texture) and its log.

    Messages print above the current bar and are kept for ``log.txt``.
    """

    def __init__(self, method: str) -> None:
        self.method = method
        self.logs: list[str] = []
        self.bars: dict = {}
        self.session = self.cfg = None

    def log(self, msg: str) -> None:
        """Keep ``msg`` for the log and print it above the current bar."""
        self.logs.append(msg)
        bar = self.bars.get("texture") or self.bars.get("polish") or self.bars.get("train")
        (bar.write if bar is not None else print)(msg)

    def start(self, session) -> None:
        """The training bar, from the session's iteration to its last."""
        from tqdm import tqdm

        self.session, self.cfg = session, session.config
        self.bars["train"] = tqdm(total=self.cfg.optim.iterations, initial=session.iteration, unit="it", dynamic_ncols=True,
                                  file=sys.stdout)

    def on_step(self, r) -> None:
        """One training step: the bar advances, with the step's losses."""
        bar = self.bars["train"]
        bar.update(1)
        if self.method == "mesh":
            text = (f"loss {r.losses['total']:.4f} mask {r.losses['mask']:.4f} shade {r.losses['shading']:.4f} "
                    f"faces {self.session.faces.shape[0]}")
        else:
            text = " ".join(f"{k} {v:.4f}" for k, v in list(r.losses.items())[:3])
        bar.set_postfix_str(text, refresh=False)

    def on_polish(self, k: int, loss: float) -> None:
        """One shader polish step (the first replaces the training bar by the polish bar)."""
        from tqdm import tqdm

        if "polish" not in self.bars:
            self.bars.pop("train").close()
            self.bars["polish"] = tqdm(total=self.session.polish_steps, unit="step", desc="shader polish",
                                       dynamic_ncols=True, file=sys.stdout)
        bar = self.bars["polish"]
        bar.total = self.session.polish_steps  # known once the samples are cached (polish.epochs)
        bar.update(1)
        bar.set_postfix_str(f"{self.cfg.polish.loss.upper()} {loss:.4f}", refresh=False)

    def on_texture(self, done: int, total: int) -> None:
        """One texture fit step (the first closes the other bars)."""
        from tqdm import tqdm

        if "texture" not in self.bars:
            for k in ("train", "polish"):
                if k in self.bars:
                    self.bars.pop(k).close()
            self.bars["texture"] = tqdm(total=total, unit="step", desc="texture", dynamic_ncols=True, file=sys.stdout)
        self.bars["texture"].update(1)

    def close(self) -> None:
        """Close every open bar."""
        for bar in self.bars.values():
            bar.close()


@dataclass
class Evaluate:
    """Score a run: held-out mask IoU, PSNR and SSIM; surface distances with a ground-truth mesh."""

    run_dir: tyro.conf.Positional[Path]
    """Run folder written by `reconstruct`."""
    data: Path | None = None
    """Dataset (default: the one the run was trained on)."""
    gt_mesh: Path | None = None
    """Ground-truth mesh (default: the dataset's gt_mesh.ply when present)."""
    samples: int = 100_000
    """Surface samples per mesh for the distances."""
    device: str = "cpu"
    align_poses: bool = False
    """Score each view again after fitting its camera alone to its photo (frozen mesh and shader):
    the test-time pose optimization for runs on recovered cameras (keys psnr_aligned, ...).
    Always on for a run that refined its cameras (optim.lr_cameras > 0)."""
    align_steps: int | None = None
    """Adam steps of that alignment per view (default 120)."""

    def run(self) -> int:
        from studio.evaluation import evaluate_run

        metrics = evaluate_run(self.run_dir, self.data, self.gt_mesh, self.samples, self.device,
                               self.align_poses, self.align_steps)
        print(format_metrics(metrics))
        return 0


@dataclass
class Render:
    """Render a mesh or a finished run from every camera of a dataset, or an orbit video."""

    source: tyro.conf.Positional[Path]
    """A mesh file (any trimesh-readable format) or a run folder (for --mode shaded)."""
    data: Path | None = None
    """Dataset whose cameras to render (default for a run: its training data)."""
    out: Path = Path("renders")
    """Output folder."""
    mode: Literal["mask", "normals", "depth", "shaded", "textured"] = "mask"
    """mask: 0/255 grayscale; normals; depth; shaded: the run's neural shader; textured: the
    run's textured mesh (mesh.glb with appearance.pt), no shader."""
    orbit: int = 0
    """Render N views on a circle around the object and write orbit.mp4 instead."""
    downscale: float = 1.0
    """Divide the dataset's resolution by this factor."""
    pixel_offset: float | None = None
    """The dataset's pixel convention (see reconstruct --pixel-offset; default: the run's, else 0)."""
    device: str = "cpu"

    def run(self) -> int:
        from studio.evaluation import render_command

        return render_command(self)


def format_metrics(m: dict) -> str:
    lines = [f"{'metric':<34} {'value':>12}"]
    for k, v in m.items():
        if isinstance(v, (int, float)):
            lines.append(f"{k:<34} {v:>12.4f}")
        elif isinstance(v, dict):  # a block (pose_alignment): its numbers, named by block.key
            lines += [f"{k + '.' + kk:<34} {vv:>12.4f}" for kk, vv in v.items() if isinstance(vv, (int, float))]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------- main
COMMANDS: dict[str, type] = {
    "info": Info,
    "synth": SynthConfig,
    "poses": PosesConfig,
    "reconstruct": Reconstruct,
    "evaluate": Evaluate,
    "render": Render,
    "batch": Batch,
}
"""Subcommand name -> its config dataclass (each with ``run() -> int``)."""


def main(argv: list[str] | None = None) -> None:
    union = Union[tuple(Annotated[c, tyro.conf.subcommand(name)] for name, c in COMMANDS.items())]  # type: ignore
    args = tyro.cli(union, args=argv, description="Neural Deferred Shading studio: multi-view mesh reconstruction.")
    sys.exit(run_command(args))


def run_command(args) -> int:
    """Run a parsed command; bad input becomes one ``error: ...`` line on stderr and exit code 2."""
    from studio.data import DatasetError
    from studio.geometry import VisualHullError
    from studio.nds.session import ReconstructionError
    from studio.runfolder import RunError

    try:
        return int(args.run() or 0)
    except (DatasetError, RunError, VisualHullError, ReconstructionError, FileNotFoundError, ValueError) as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)  # always one line
        return 2
