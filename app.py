"""The reconstruction studio: ``python app.py [DATA | RUN_DIR] [--port 8080] [--preset fast] ...``.

Loads a multi-view dataset (the embedded satellite scene when DATA is not given), starts the
NDS optimization in a background thread and serves the viser studio: the live mesh, the
cameras, neural novel views, the controls, plots and exports. Open the printed URL. Images with
masks but no cameras (``views/*.png`` RGBA or ``images/`` + ``masks/``) first go through pose
recovery from the silhouettes, with the frusta converging live in the browser. A run folder
(``reconstruct``'s, or one saved by the studio) opens for inspection, without training.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Literal

import tyro

from studio.config import PRESETS

PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]


@dataclasses.dataclass
class AppArgs:
    """Serve the reconstruction studio in the browser."""

    data: tyro.conf.Positional[Path | None] = None
    """Dataset folder (NDS, IDR/NeuS, NeRF-synthetic or COLMAP layout), or a run folder to inspect;
    the embedded satellite when omitted."""
    dataset: Path | None = None
    """For a run folder: its dataset, when the one recorded in its config.json has moved."""
    port: int = 8080
    """Port of the web server (the next free one if it is taken)."""
    host: str = "127.0.0.1"
    """Interface to listen on (0.0.0.0 to serve other machines)."""
    preset: PresetName = "default"
    """Reconstruction preset (see studio.config.PRESETS)."""
    iterations: int | None = None
    """Total iterations (default: the preset's)."""
    holdout: int = 8
    """Hold out every k-th view for the held-out IoU/PSNR plot (0: none)."""
    downscale: float = 1.0
    """Divide the image size by this factor when loading."""
    pixel_offset: float = 0.0
    """Where the cameras put the centre of the top-left pixel (0.375 for ../shared/data's DTU at
    400x300; see studio/data/loaders.py)."""
    device: str = "cpu"
    """Where to optimize: cpu or cuda."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Shader arithmetic: auto picks bf16 only where the hardware computes it natively or a timed
    probe finds it faster (studio/precision.py); bf16 / fp32 force one."""
    paused: bool = False
    """Wait for "Start" instead of training at once."""
    run_dir: Path | None = None
    """Where the run is checkpointed while it trains, and the default folder of "Save run"
    (runs/studio-<time> when omitted)."""
    eval_every: int = 100
    """Evaluate the held-out views every this many iterations."""
    fov: float | None = None
    """For images without cameras: vertical field of view guess in degrees (default: 25)."""
    poses_preset: Literal["default", "fast"] = "default"
    """For images without cameras: settings of the pose recovery (see `studio poses`)."""


def default_data() -> Path:
    """The embedded default scene (rendered once, then cached)."""
    from studio.data.default_scene import default_scene

    return default_scene()


def serve(studio) -> int:
    print(f"studio running at {studio.url}  (Ctrl+C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        studio.stop()
    return 0


def inspect(args: AppArgs) -> int:
    """Serve a finished run folder: mesh, frusta, comparisons and novel views; no training."""
    from studio.data import DatasetError
    from studio.runio import RunError
    from studio.ui import Studio, StudioOptions
    from studio.ui.inspect import open_run

    try:
        session, ds, info = open_run(args.data, args.dataset, args.device, log=lambda m: print(m, flush=True))
    except (RunError, DatasetError, ValueError, FileNotFoundError) as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return 2
    print(f"{args.data}: run at iteration {session.iteration}, {session.faces.shape[0]} faces; "
          f"{len(ds)} training views" + (f", {len(ds.heldout)} held out" if ds.heldout is not None else ""), flush=True)
    opts = StudioOptions(autostart=False, eval_every=0)
    studio = Studio(session, ds, host=args.host, port=args.port, options=opts, info=info, run_dir=args.data,
                    training=False).start()
    if ds.heldout is not None:  # score the held-out views once, in the background
        import threading

        threading.Thread(target=studio.runner.evaluate_heldout, name="studio-eval-once", daemon=True).start()
    return serve(studio)


def main(args: AppArgs) -> int:
    from studio.config import preset, scale_iterations
    from studio.data import DatasetError, load_dataset
    from studio.reconstruct import ReconstructionError, ReconstructionSession
    from studio.runio import RunInfo
    from studio.ui import Studio, StudioOptions
    from studio.ui.inspect import is_run_folder

    if args.data is not None and is_run_folder(args.data):
        return inspect(args)
    data = args.data
    if data is None:
        print("no dataset given: using the embedded satellite scene (rendered on first use) ...", flush=True)
        data = default_data()
    server = None
    try:
        ds = load_dataset(data, downscale=args.downscale, holdout=args.holdout, pixel_offset=args.pixel_offset)
    except DatasetError as e:
        from studio.ui.poses_live import PoseStage, read_without_cameras

        seq = read_without_cameras(data)
        if seq is None:
            print(f"error: {e}", file=sys.stderr)
            return 2
        # images and masks but no cameras: recover them first, live in the browser
        import viser

        server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
        out = (args.run_dir / "poses") if args.run_dir else Path("runs") / f"{Path(data).name}-poses-{time.strftime('%Y%m%d-%H%M%S')}"
        print(f"{data}: no cameras ({' '.join(str(e).split())})\nrecovering them from the silhouettes into {out}; "
              f"watch at http://{args.host}:{server.get_port()}", flush=True)
        stage = PoseStage(server, data, out, args.fov, args.poses_preset, seq=seq).start()
        try:
            data = stage.wait()
            ds = load_dataset(data, downscale=args.downscale, holdout=args.holdout, pixel_offset=args.pixel_offset)
        except (RuntimeError, DatasetError, ValueError) as e2:
            print(f"error: {e2}", file=sys.stderr)
            server.stop()
            return 2
        stage.clear()
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg = preset(args.preset)
    cfg.optim.precision = args.precision
    if args.iterations is not None:
        scale_iterations(cfg, int(args.iterations))  # the remesh schedule scales along
    print(f"{data}: {len(ds)} training views of {ds.width}x{ds.height} ({ds.format})"
          + (f", {len(ds.heldout)} held out" if ds.heldout is not None else ""), flush=True)
    try:
        session = ReconstructionSession.from_dataset(ds, cfg, device=args.device, log=lambda m: print(m, flush=True))
    except ReconstructionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # e.g. an empty visual hull, with its diagnosis
        print(f"error: {e}", file=sys.stderr)
        return 2
    info = RunInfo(str(Path(data).resolve()), args.holdout if ds.heldout is not None else 0, args.downscale,
                   args.pixel_offset, args.device, " ".join(sys.argv))
    opts = StudioOptions(autostart=not args.paused, eval_every=args.eval_every)
    studio = Studio(session, ds, host=args.host, port=args.port, options=opts, info=info, run_dir=args.run_dir,
                    autosave=True).start(server)
    print(f"checkpointing the run into {studio.run_dir} (every {opts.checkpoint_seconds:.0f} s and after each remesh; "
          f"reopen it with `python app.py {studio.run_dir}`)", flush=True)
    return serve(studio)


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(AppArgs)))
