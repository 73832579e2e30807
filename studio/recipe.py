"""What to run: a method's configuration from a preset and the command line's flags, the session
of a dataset, the check that ``--resume`` continues the saved settings, and one whole run
(:class:`RunSpec` -> :func:`fit_run`: load, train, score) as the batch and the benchmarks do it.

How a session is trained is :mod:`studio.trainer`'s business; this module only decides what.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

from studio.nds.config import ReconConfig, config_from_dict, preset, scale_iterations
from studio.overrides import apply_overrides, config_to_dict, with_settings
from studio.runfolder import RunError, RunFolder, RunInfo
from studio.trainer import CheckpointPolicy, Trainer


def apply_settings(cfg, method: str = "mesh", iterations: int | None = None, sets: tuple[str, ...] | list[str] = (),
                   seed: int | None = None, lighting: str | None = None, kind: str | None = None, mesh=None,
                   hull_resolution: int | None = None, precision: str | None = None):
    """``cfg`` (either method's, frozen) with the command line's settings: a new config; None
    leaves a setting as it is. The mesh method's remesh schedule scales with ``iterations``;
    ``sets`` (``section.field=value``) come last. Raises ValueError naming a bad assignment."""
    if iterations is not None:
        cfg = with_settings(cfg, {"optim.iterations": int(iterations)}) if method == "nerf" else scale_iterations(cfg, int(iterations))
    changes: dict[str, object] = {}
    if method == "mesh":
        if mesh is not None:
            changes.update({"init.mesh": Path(mesh), "init.kind": "mesh"})
        if kind is not None:
            changes["init.kind"] = kind
        if hull_resolution is not None:
            changes["init.hull_resolution"] = int(hull_resolution)
        if precision is not None:
            changes["optim.precision"] = precision
        if lighting is not None:
            changes["lighting"] = lighting
    if seed is not None and hasattr(cfg, "seed"):
        changes["seed"] = int(seed)
    cfg = with_settings(cfg, changes)
    try:
        return apply_overrides(cfg, list(sets))
    except ValueError as e:
        raise ValueError(f"--set {e}") from None


def build_config(preset_name: str = "default", iterations: int | None = None, sets: tuple[str, ...] | list[str] = (),
                 seed: int = 0, lighting: str = "auto", **init) -> ReconConfig:
    """A mesh preset with :func:`apply_settings`; ``init`` may hold ``kind``, ``mesh``,
    ``hull_resolution`` and ``precision``. Raises ValueError naming a bad preset or assignment."""
    return apply_settings(preset(preset_name), "mesh", iterations, sets, seed, lighting, **init)


def build_nerf_config(preset_name: str = "default", iterations: int | None = None, sets: tuple[str, ...] | list[str] = (),
                      seed: int = 0):
    """A NeRF preset (``studio.nerf``: default, fast) with :func:`apply_settings`."""
    from studio.nerf import NERF_PRESETS, nerf_preset

    if preset_name not in NERF_PRESETS:
        raise ValueError(f"--method nerf: preset {preset_name!r} is a mesh preset; NeRF presets: {', '.join(NERF_PRESETS)}")
    return apply_settings(nerf_preset(preset_name), "nerf", iterations, sets, seed)


def config_for(method: str, preset_name: str = "default", iterations: int | None = None,
               sets: tuple[str, ...] | list[str] = (), seed: int = 0, lighting: str = "auto", **init):
    """The configuration of ``method`` ("mesh" or "nerf"): :func:`build_config` or :func:`build_nerf_config`."""
    if method == "nerf":
        return build_nerf_config(preset_name, iterations, sets, seed)
    return build_config(preset_name, iterations, sets, seed, lighting, **init)


def make_session(ds, method: str, config, device: str = "cpu", log: Callable[[str], None] | None = None,
                 profile: bool | None = None):
    """The session of ``method`` on a dataset's training views (``config`` from :func:`config_for`).

    Raises the session's own error (an empty visual hull, a light input without lights, ...)."""
    if method == "nerf":
        from studio.nerf import NerfSession

        return NerfSession.from_dataset(ds, config, device=device, log=log, profile=bool(profile))
    from studio.nds.session import ReconstructionSession

    # the mesh method's profiler is always on (its timing table is cheap); ``profile`` prints it
    return ReconstructionSession.from_dataset(ds, config, device=device, log=log)


def config_dict(config) -> dict:
    """Either method's configuration as ``config.json``'s ``recon`` holds it."""
    return config_to_dict(config)


def config_from_saved(method: str, recon: dict):
    """The configuration a run folder's ``config.json`` (``recon``) records, as its method's dataclass."""
    if method == "nerf":
        from studio.nerf.config import nerf_config_from_dict

        return nerf_config_from_dict(recon)
    return config_from_dict(recon)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(saved: dict, given: dict) -> list[tuple[str, object, object]]:
    """``(key, saved value, given value)`` for every setting that differs (dotted keys, sorted),
    leaving out what a session decides itself: a given None (resolved when the session starts,
    e.g. a field's density bias) and the ``light_input`` switches (set by the data's lights)."""
    a, b = _flat(saved), _flat(given)
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and b.get(k) is not None and not k.endswith(".light_input")]


def resume_config(folder: RunFolder, method: str, settings: Callable | None = None,
                  log: Callable[[str], None] | None = None):
    """The configuration a ``--resume`` continues with: the one saved in ``config.json``
    (``recon``), never the defaults of today's flags.

    ``settings(cfg)`` applies the settings the user passed explicitly to a configuration and
    returns it (None: none were passed); it is applied to the saved one, and every setting that
    changes is said through ``log`` ("resuming with changed settings: ..."). A saved run of
    the other method, or one without saved settings, is a :class:`~studio.runfolder.RunError`
    naming ``config.json``.
    """
    saved_cfg = folder.read_config()
    saved_method = saved_cfg.get("method", "mesh")
    if saved_method != method:
        raise RunError(f"{folder.path(RunFolder.CONFIG)}: a {saved_method} run; resume it with --method {saved_method}")
    recon = saved_cfg.get("recon")
    if not isinstance(recon, dict):
        raise RunError(f"{folder.path(RunFolder.CONFIG)}: no saved settings ('recon') to resume with")
    saved = config_from_saved(method, recon)
    if settings is None:
        return saved
    given = settings(saved)  # configs are frozen: ``settings`` returns a new one
    diffs = config_differences(config_dict(saved), config_dict(given))
    if diffs and log is not None:
        log("resuming with changed settings: " + ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in diffs))
    return given


PresetName = Literal["default", "fast", "nds", "silhouette-only"]


@dataclass
class RunArgs:
    """The settings of a run as ``reconstruct`` and ``app.py`` take them (one set of flags, one
    set of defaults for both)."""

    method: Literal["mesh", "nerf"] = "mesh"
    """mesh: Neural Deferred Shading (a mesh and a neural shader); nerf: the volumetric baseline
    (a hash-grid radiance field, studio/nerf/; presets default and fast), scored the same way."""
    preset: PresetName = "default"
    """Hyperparameter preset: NDS made fast on CPUs plus the shader polish, a 3x shorter
    schedule, NDS exactly as published, or LEO's silhouette-only baseline (--method nerf:
    default or fast)."""
    iterations: int | None = None
    """Override the preset's iteration count (the remesh schedule scales with it)."""
    holdout: int = 8
    """Leave every k-th view (0, k, 2k, ... in file order) out of training, for the held-out
    scores of `evaluate` and the studio's plot (0: train on all)."""
    downscale: float = 1.0
    """Divide the image resolution by this factor."""
    pixel_offset: float = 0.0
    """Where the cameras put the centre of the top-left pixel (0 for calibrated originals; 0.375
    for DTU images resized 1600 -> 400 px with only K scaled; see studio/data/loaders.py)."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    init: Literal["hull", "sphere", "mesh"] | None = None
    """Initial mesh (default from the preset: the visual hull)."""
    init_mesh: Path | None = None
    """Mesh file for --init mesh (world units)."""
    hull_resolution: int | None = None
    """Visual hull grid resolution (16, 32, 64)."""
    precision: Literal["auto", "bf16", "fp32"] | None = None
    """Shader arithmetic (default auto: bf16 where the hardware computes it natively or a timed
    probe finds it faster, else fp32; see studio/precision.py)."""
    seed: int = 0
    """Random seed."""
    lighting: Literal["auto", "object"] = "auto"
    """auto: when the dataset records each view's sun direction (poses.json from synth, or
    light_dirs.txt), the shader takes it as an input; object: NDS's object-fixed lighting."""
    checkpoint_seconds: float = CheckpointPolicy.seconds
    """Write the run folder and session.pt (atomically) after each remesh and whenever this
    many seconds of wall time passed since the last write (0: not by time), so a killed run
    loses at most about this much work, however slow the machine."""
    set: tuple[str, ...] = ()
    """Override any setting of the preset, applied last, as section.field=value: e.g.
    shader.encoding=gaussian weights.laplacian=20 optim.lr_shader=2e-3 (see config.json)."""

    _SETTINGS = ("preset", "iterations", "init", "init_mesh", "hull_resolution", "precision", "seed", "lighting", "set")

    def config(self):
        """The method's configuration these settings make (ValueError naming a bad one)."""
        return config_for(self.method, self.preset, self.iterations, self.set, self.seed, self.lighting,
                          kind=self.init, mesh=self.init_mesh, hull_resolution=self.hull_resolution,
                          precision=self.precision)

    def explicit_settings(self) -> list[str]:
        """The setting flags given with other values than their defaults."""
        defaults = {f.name: f.default for f in dataclasses.fields(RunArgs) if f.name in self._SETTINGS}
        return [k for k, v in defaults.items() if getattr(self, k) != v]

    def apply_explicit(self, cfg):
        """``cfg`` with only the settings given explicitly (--resume applies them to the saved ones)."""
        given = self.explicit_settings()
        if "preset" in given:
            return self.config()
        pick = {k: getattr(self, k) if k in given else None for k in ("iterations", "seed", "lighting", "precision")}
        return apply_settings(cfg, self.method, pick["iterations"], self.set, pick["seed"], pick["lighting"],
                              kind=self.init, mesh=self.init_mesh, hull_resolution=self.hull_resolution,
                              precision=pick["precision"])


@dataclass
class RunSpec:
    """One reconstruction of a batch (or a benchmark): what to fit, how, and where to write it."""

    name: str
    data: str
    """Dataset folder (absolute)."""
    out: str
    """Run folder to write (absolute)."""
    preset: str = "default"
    iterations: int | None = None
    sets: tuple[str, ...] = ()
    """``section.field=value`` overrides, applied last."""
    holdout: int = 0
    downscale: float = 1.0
    pixel_offset: float = 0.0
    gt_mesh: str | None = None
    """Ground-truth mesh for the surface metrics (default: the dataset's gt_mesh.ply, if any)."""
    device: str = "cpu"
    seed: int = 0
    samples: int = 100_000
    """Surface samples per mesh for the distances to ``gt_mesh``."""
    method: str = "mesh"
    """"mesh" (Neural Deferred Shading) or "nerf" (the volumetric baseline, ``studio.nerf``)."""
    checkpoint_seconds: float = CheckpointPolicy.seconds
    resume: bool = False
    """Continue from ``out/session.pt`` when it is there (a batch rerun after a kill); the
    saved settings must equal this spec's."""
    align_poses: bool = False
    """Score the held-out views a second time with their cameras aligned to the photos
    (``evaluate --align-poses``: the ``*_aligned`` metrics)."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def fit_run(spec: RunSpec, log: Callable[[str], None] | None = None) -> dict:
    """Reconstruct ``spec.data`` into ``spec.out`` and score it (``metrics.json``).

    Returns the scalar metrics (``studio.evaluation.evaluate_run``) plus ``seconds`` (wall time
    of the whole run), ``fit_seconds`` (of loading, training and writing the run folder: what
    ``reconstruct`` does), ``iterations`` and ``faces``. Raises what ``reconstruct`` raises on bad
    input (DatasetError, ValueError, RunError, ...).
    """
    from studio.data import load_dataset
    from studio.evaluation import evaluate_run

    t0 = time.perf_counter()
    logs: list[str] = []

    def note(msg: str) -> None:
        logs.append(msg)
        if log is not None:
            log(msg)

    ds = load_dataset(spec.data, downscale=spec.downscale, holdout=spec.holdout, pixel_offset=spec.pixel_offset)
    cfg = config_for(spec.method, spec.preset, spec.iterations, spec.sets, spec.seed)
    if spec.method == "mesh":  # what the data decides (as the session will), so a rerun compares like with like
        from studio.nds.camera_refine import for_dataset

        cfg, decided = for_dataset(cfg, ds)
        for msg in decided:
            note(msg)
    folder = RunFolder(spec.out)
    resuming = spec.resume and folder.has_state()
    if resuming:
        saved = resume_config(folder, spec.method)
        if diffs := config_differences(config_dict(saved), config_dict(cfg)):
            raise RunError(f"{folder.path(RunFolder.CONFIG)}: saved with other settings than this run's "
                           f"({', '.join(k for k, _, _ in diffs[:6])}); remove the folder or rerun with them")
    session = make_session(ds, spec.method, cfg, device=spec.device, log=note)
    if resuming:
        state = folder.load_state(spec.device)
        session.load_state_dict(state, keep_settings=True)  # the settings equal this run's (checked above)
        note(f"resumed from {folder.path(RunFolder.STATE)} at iteration {session.iteration}")
    info = RunInfo(str(Path(spec.data).resolve()), spec.holdout, spec.downscale, spec.pixel_offset, spec.device,
                   f"batch run {spec.name}")
    Trainer(session, folder, info, CheckpointPolicy(snapshot_every=0, seconds=spec.checkpoint_seconds)).run()
    fit_seconds = time.perf_counter() - t0
    folder.write_log(logs)
    metrics = evaluate_run(folder.root, gt_mesh=Path(spec.gt_mesh) if spec.gt_mesh else None, samples=spec.samples,
                           device=spec.device, align_poses=spec.align_poses)
    metrics.update(seconds=time.perf_counter() - t0, fit_seconds=fit_seconds, iterations=int(session.iteration),
                   faces=int(session.faces.shape[0]))
    return metrics
