"""The reconstruction studio: ``python app.py [DATA | RUN_DIR] [--port 8080] [--preset fast] ...``.

Loads a multi-view dataset (the embedded satellite scene when DATA is not given), starts the
NDS optimization (``--method nerf``: the radiance-field baseline, ``studio.nerf``) in a
background thread and serves the viser studio: the live mesh, the cameras, novel views, the
controls, plots and exports. Open the printed URL. Images with masks but no cameras
(``views/*.png`` RGBA or ``images/`` + ``masks/``) first go through pose recovery from the
silhouettes, with the frusta converging live in the browser. A run folder of either method
(``reconstruct``'s, a batch's, or one saved by the studio) opens for inspection, without
training; ``RUN_A --compare RUN_B`` renders two runs of the same data side by side.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
from pathlib import Path
from typing import Literal

import tyro

from studio.recipe import RunArgs


@dataclasses.dataclass(kw_only=True)
class AppArgs(RunArgs):
    """Serve the reconstruction studio in the browser (the run settings are `reconstruct`'s)."""

    data: tyro.conf.Positional[Path | None] = None
    """Dataset folder (NDS, IDR/NeuS, NeRF-synthetic or COLMAP layout), or a run folder to inspect;
    the embedded satellite when omitted."""
    dataset: Path | None = None
    """For a run folder: its dataset, when the one recorded in its config.json has moved."""
    port: int = 8080
    """Port of the web server (the next free one if it is taken)."""
    host: str = "127.0.0.1"
    """Interface to listen on (0.0.0.0 to serve other machines: then with an access token, see
    --token and docs/remote.md; an SSH tunnel to the default needs none)."""
    token: str | None = None
    """Access token every page and websocket must carry when --host is not loopback (given, on
    loopback too); default: $NDS_STUDIO_TOKEN, else a random one. Printed once in the URL to
    open (http://HOST:PORT/?token=...); a cookie carries it after the first visit."""
    no_token: bool = False
    """Serve beyond loopback without a token: anyone who reaches the port can pause, reset and
    steer the training, upload, save and resume run folders and download the results."""
    paused: bool = False
    """Wait for "Start" instead of training at once."""
    run_dir: Path | None = None
    """Where the run is checkpointed while it trains, and the default folder of "Save run"
    (runs/studio-<time> when omitted)."""
    eval_every: int = 100
    """Evaluate the held-out views every this many iterations."""
    eval_duty: float = 0.1
    """... and at most this share of the time (the evaluation shares the cores with training)."""
    train_threads: int = 0
    """Intra-op threads of the training thread (0: all but one, at least one; the free core
    serves the view and a browser on this machine)."""
    mesh_every: int = 250
    """--method nerf: extract the field's mesh (marching cubes, seconds) for the 3-D view every
    this many iterations, besides at completion and on request (0: not by iteration)."""
    compare: Path | None = None
    """With a run folder as DATA: a second run folder of the same data, rendered in the right
    half of every novel view (DATA's run in the left half) with both runs' held-out scores."""
    fov: float | None = None
    """For images without cameras: vertical field of view guess in degrees (default: 25)."""
    poses_preset: Literal["default", "fast"] = "default"
    """For images without cameras: settings of the pose recovery (see `studio poses`)."""


def default_data() -> Path:
    """The embedded default scene (rendered once, then cached)."""
    from studio.data.default_scene import default_scene

    return default_scene()


def open_front(args: AppArgs):
    """viser's server on --host/--port; off loopback behind the access-token proxy
    (studio/ui/auth.py). ValueError (an empty --token) or OSError (cannot listen)."""
    from studio.ui.auth import configure_access_log, open_front as open_

    configure_access_log(None)  # the console; the run folder's access.log once the studio has one
    return open_(args.host, args.port, args.token, args.no_token)


def _stop_on_signals() -> None:
    """Ctrl+C and ``kill`` (SIGINT, SIGTERM) both end the studio cleanly (threads stopped, the run
    folder left as last checkpointed), also when a shell started it in the background, where
    SIGINT arrives ignored and Python would otherwise never see it."""
    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, stop)


def serve(studio, front) -> int:
    from studio.ui.auth import configure_access_log

    _stop_on_signals()
    try:  # a signal from here on stops the studio: the URL is the first thing a waiting caller sees
        configure_access_log(studio.run_dir)
        print(f"studio running at {front.url}  (Ctrl+C to stop)", flush=True)
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        studio.stop()
        front.stop()
    return 0


def inspect(args: AppArgs) -> int:
    """Serve a finished run folder: mesh, frusta, comparisons and novel views; no training."""
    from studio.data import DatasetError
    from studio.runfolder import RunError
    from studio.ui import Studio, StudioOptions
    from studio.ui.compare import open_comparison
    from studio.ui.inspect import inspect_method, open_run, run_method

    compare = None
    try:
        session, ds, info = open_run(args.data, args.dataset, args.device, log=lambda m: print(m, flush=True))
        method = inspect_method(session, args.data)
        if args.compare is not None:
            compare = open_comparison(args.data, info, run_method(args.data), args.compare, args.device)
    except (RunError, DatasetError, ValueError, FileNotFoundError) as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return 2
    faces = len(method.mesh_world()[1]) if method is not None else session.faces.shape[0]
    print(f"{args.data}: run at iteration {session.iteration}, {faces} faces ({run_method(args.data)}); "
          f"{len(ds)} training views" + (f", {len(ds.heldout)} held out" if ds.heldout is not None else ""), flush=True)
    if compare is not None:
        print(f"comparing with {args.compare}: left A = {compare.label_a}, right B = {compare.label_b}", flush=True)
        for w in compare.warnings:
            print(f"warning: {w}", file=sys.stderr, flush=True)
    opts = StudioOptions(autostart=False, eval_every=0)
    try:
        front = open_front(args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    studio = Studio(session, ds, host=args.host, port=args.port, options=opts, info=info, run_dir=args.data,
                    training=False, method=method, compare=compare).start(front.server)
    if ds.heldout is not None and compare is None:  # score the held-out views once, in the background
        # (the "Compare" panel scores both runs itself)
        import threading

        threading.Thread(target=studio.runner.evaluate_heldout, name="studio-eval-once", daemon=True).start()
    return serve(studio, front)


def make_session(args: AppArgs, ds):
    """The session of ``--method`` on the training views: ValueError (a bad preset or --set) or
    the session's own error (an empty visual hull, ...) with a message for the user."""
    from studio.recipe import make_session as session_of

    return session_of(ds, args.method, args.config(), device=args.device, log=lambda m: print(m, flush=True))


def main(args: AppArgs) -> int:
    from studio.data import DatasetError, load_dataset
    from studio.nds.session import ReconstructionError
    from studio.runfolder import RunInfo
    from studio.ui import Studio, StudioOptions
    from studio.ui.inspect import is_run_folder

    if args.data is not None and is_run_folder(args.data):
        return inspect(args)
    if args.compare is not None:
        print(f"error: --compare needs a run folder as DATA (mesh.ply and config.json); {args.data} is not one",
              file=sys.stderr)
        return 2
    data = args.data
    if data is None:
        print("no dataset given: using the embedded satellite scene (rendered on first use) ...", flush=True)
        data = default_data()
    front = None
    try:
        ds = load_dataset(data, downscale=args.downscale, holdout=args.holdout, pixel_offset=args.pixel_offset)
    except DatasetError as e:
        from studio.ui.poses_live import PoseStage, read_without_cameras

        seq = read_without_cameras(data)
        if seq is None:
            print(f"error: {e}", file=sys.stderr)
            return 2
        # images and masks but no cameras: recover them first, live in the browser
        try:
            front = open_front(args)
        except (ValueError, OSError) as e2:
            print(f"error: {e2}", file=sys.stderr)
            return 2
        server = front.server
        out = (args.run_dir / "poses") if args.run_dir else Path("runs") / f"{Path(data).name}-poses-{time.strftime('%Y%m%d-%H%M%S')}"
        print(f"{data}: no cameras ({' '.join(str(e).split())})\nrecovering them from the silhouettes into {out}; "
              f"watch at {front.url}", flush=True)
        stage = PoseStage(server, data, out, args.fov, args.poses_preset, seq=seq).start()
        try:
            data = stage.wait()
            ds = load_dataset(data, downscale=args.downscale, holdout=args.holdout, pixel_offset=args.pixel_offset)
        except (RuntimeError, DatasetError, ValueError) as e2:
            print(f"error: {e2}", file=sys.stderr)
            server.stop()
            front.stop()
            return 2
        stage.clear()
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{data}: {len(ds)} training views of {ds.width}x{ds.height} ({ds.format})"
          + (f", {len(ds.heldout)} held out" if ds.heldout is not None else ""), flush=True)
    try:
        session = make_session(args, ds)
    except (ReconstructionError, ValueError, RuntimeError) as e:  # e.g. an empty visual hull, with its diagnosis
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return 2
    info = RunInfo(str(Path(data).resolve()), args.holdout if ds.heldout is not None else 0, args.downscale,
                   args.pixel_offset, args.device, " ".join(sys.argv))
    opts = StudioOptions(autostart=not args.paused, eval_every=args.eval_every, eval_duty=args.eval_duty,
                         mesh_every=max(0, args.mesh_every), train_threads=max(0, args.train_threads),
                         checkpoint_seconds=args.checkpoint_seconds)
    try:
        front = front or open_front(args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    studio = Studio(session, ds, host=args.host, port=args.port, options=opts, info=info, run_dir=args.run_dir,
                    autosave=True).start(front.server)
    when = "after each remesh" if args.method == "mesh" else "at the mesh extractions"
    print(f"checkpointing the {args.method} run into {studio.run_dir} (every {opts.checkpoint_seconds:.0f} s, {when}; "
          f"reopen it with `python app.py {studio.run_dir}`)", flush=True)
    return serve(studio, front)


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(AppArgs)))
