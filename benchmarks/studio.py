"""How the studio holds up while training runs: novel-view latency, mesh lag, training rate.

    python benchmarks/studio.py [--data DIR] [--client sim|browser] [--seconds 20] [--remesh 1]

Phases, on the embedded satellite scene (or DATA) with the "fast" preset:

1. training with no view to render: the baseline iteration rate;
2. one client whose camera orbits the object (``sim``: a scripted camera at 30 updates/s fed
   to the studio's own per-client render thread, images encoded and queued by the real viser
   server; ``browser``: headless chromium dragging the canvas): the iteration rate, renders.
   With ``sim`` the two alternate ``--rounds`` times (``--seconds`` of motion in all), so that
   the load of other processes on the machine drifts out of the ratio;
3. camera stops, ``--stops`` times: the full-resolution (512 x 512 for ``sim``) neural view's
   render time and its latency after the last camera update (which includes the 0.3 s the
   camera must stay still); then the same with training paused, for reference.

The mesh lag is measured server-side for every push to the browser: from the end of the
oldest step not yet shown to the push (pushes happen while the mesh node is shown: in the
``sim`` baselines' "mesh only" mode, not under the neural view). Prints a table with the targets.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see studio/__init__.py

import argparse
import math
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from studio.cameras import Cameras, intrinsics_from_fov, rotmat_to_wxyz  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ScriptedCamera:
    """The part of viser's CameraHandle the render thread reads, moved by a script."""

    def __init__(self, fov: float, aspect: float = 1.0) -> None:
        self.wxyz = np.array([1.0, 0, 0, 0])
        self.position = np.zeros(3)
        self.fov = fov
        self.aspect = aspect
        self._callbacks = []

    def on_update(self, fn):
        self._callbacks.append(fn)
        return fn

    def set_pose(self, eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> None:
        K = intrinsics_from_fov(math.degrees(self.fov), 64, 64)
        cam = Cameras.look_at(eye[None].astype(np.float32), target.astype(np.float32), up.astype(np.float32), K, 64, 64)
        self.wxyz = rotmat_to_wxyz(cam.R[0].double().numpy().T)  # R_world_camera
        self.position = np.asarray(eye, np.float64)
        for fn in self._callbacks:
            fn(self)


class ScriptedClient:
    client_id = -1

    def __init__(self, camera: ScriptedCamera, scene) -> None:
        self.camera = camera
        self.scene = scene  # the server's scene API: encodes and queues like a real client's


def orbit(studio, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = studio.dataset.cameras.centers.double().numpy()
    radius = 0.75 * float(np.median(np.linalg.norm(c - studio.scene.center, axis=1)))
    up = studio.scene.up
    a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    az, el = 0.6 * t, 0.3 * math.sin(0.4 * t)
    d = math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up
    return studio.scene.center + radius * d, studio.scene.center, up


def lag_stats(pushes: list[dict], t_from: float) -> tuple[float, float, int]:
    lags = [p["lag"] for p in pushes if p["time"] >= t_from]
    if not lags:
        return math.nan, math.nan, 0
    return float(np.max(lags)), float(np.percentile(lags, 95)), len(lags)


def run(args) -> int:
    import torch

    from studio.data import load_dataset
    from studio.nds.config import preset
    from studio.nds.session import ReconstructionSession
    from studio.ui import ClientRenderer, Studio, StudioOptions

    data = args.data
    if data is None:
        from studio.data.default_scene import default_scene

        data = default_scene()
    ds = load_dataset(data, holdout=8)
    cfg = preset(args.preset)
    cfg.optim.iterations = 1_000_000
    cfg.remesh.iterations = ()
    session = ReconstructionSession.from_dataset(ds, cfg)
    for _ in range(args.remesh):
        session.remesh()
    opts = StudioOptions(autostart=False, eval_every=0)
    studio = Studio(session, ds, port=free_port(), options=opts).start()
    print(f"{data}: {len(ds)} views {ds.width}x{ds.height}, mesh {len(session.faces):,} faces, "
          f"torch threads {torch.get_num_threads()}, client={args.client}; {session.precision_choice}", flush=True)
    from studio.precision import cpu_description

    print(f"machine: {cpu_description()}", flush=True)
    rows = []
    coverage: list[tuple[int, float]] = []  # (pixels, covered fraction) of every view rendered

    render_only: list[tuple[int, float]] = []  # (pixels, seconds in render_fn) of every view

    def render_fn(camera, mode, priority=False):
        t0 = time.perf_counter()
        out = studio.render_view(camera, mode, priority=priority)
        render_only.append((camera.width * camera.height, time.perf_counter() - t0))
        coverage.append((camera.width * camera.height, float(out["mask"].mean())))
        return out

    try:
        for _ in range(5):
            studio.runner.step_once()
        s = studio.session

        def rate_while(action, seconds: float) -> float:
            studio.runner.resume()
            time.sleep(0.7)  # settle
            i0, t0 = s.iteration, time.perf_counter()
            action(seconds)
            return (s.iteration - i0) / (time.perf_counter() - t0)

        # 1. baseline (browser mode: before the browser connects)
        base_rates, move_rates = [], []
        if args.client == "browser":
            base_rates.append(rate_while(time.sleep, args.seconds))
            print(f"baseline {base_rates[-1]:.2f} it/s", flush=True)

        # 2. one client, camera moving
        stop_moving = threading.Event()
        if args.client == "sim":
            cam = ScriptedCamera(float(ds.cameras.fov_y[0]), aspect=1.0)
            client = ScriptedClient(cam, studio.server.scene)
            renderer = ClientRenderer(client, render_fn, studio.render_mode, studio._model_version, studio.options.render)
            studio._all_renderers.append(renderer)
            renderer.start()

            def mover():
                t0 = time.perf_counter()
                while not stop_moving.is_set():
                    cam.set_pose(*orbit(studio, time.perf_counter() - t0))
                    time.sleep(1 / 30)

            def move_for(seconds: float) -> None:
                stop_moving.clear()
                th = threading.Thread(target=mover, daemon=True)
                th.start()
                time.sleep(seconds)
                stop_moving.set()
                th.join()

            cam.set_pose(*orbit(studio, 0.0))
            time.sleep(1.0)
            browser_ctx = None
        else:
            from studio.ui.browser import browser_missing, chromium, dismiss_notifications, drag_camera, open_studio

            reason = browser_missing()
            if reason:
                print(f"no browser: {reason}", file=sys.stderr)
                return 2
            browser_ctx = chromium(900, 900)
            _, page = browser_ctx.__enter__()
            open_studio(page, studio.url)
            dismiss_notifications(page)
            while not studio.renderers:
                time.sleep(0.1)
            renderer = next(iter(studio.renderers.values()))

            def move_for(seconds: float) -> None:
                end = time.perf_counter() + seconds
                k = 0
                while time.perf_counter() < end:
                    drag_camera(page, dx=60 if k % 2 == 0 else -60, dy=10, steps=8)
                    k += 1

        t_moving = time.perf_counter()
        r0, low0 = renderer.rendered, renderer.rendered_low
        # sim: alternate baseline and moving phases so that a drifting machine load cancels out;
        # the renderer idles in "mesh only" during the baselines
        for k in range(args.rounds):
            if args.client == "sim":
                studio.panels.view.mode.value = "mesh only"
                base_rates.append(rate_while(time.sleep, args.seconds / args.rounds))
                studio.panels.view.mode.value = "neural shading"
            move_rates.append(rate_while(move_for, args.seconds / args.rounds))
            print(f"round {k}: baseline {base_rates[-1]:.2f} it/s, moving {move_rates[-1]:.2f} it/s", flush=True)
        base, moving_rate = float(np.mean(base_rates)), float(np.mean(move_rates))
        low_times = renderer.render_seconds[-max(1, renderer.rendered_low - low0):]
        moving_renders = renderer.rendered - r0

        # 3. camera stops: full-resolution view latency, training still running (then paused)
        def stops() -> tuple[list[float], list[float]]:
            full_render, latencies = [], []
            for _ in range(args.stops):
                move_for(0.6)
                n_full = renderer.rendered_full
                t_wait = time.perf_counter()
                while renderer.rendered_full == n_full and time.perf_counter() - t_wait < 10:
                    time.sleep(0.005)
                full_render.append(renderer.last_render_seconds)
                latencies.append(renderer.last_latency_seconds)
                time.sleep(0.3)
            return full_render, latencies

        n_before = len(render_only)
        full_render, latencies = stops()
        full_render_fn = [t for n, t in render_only[n_before:] if n >= 512 * 512 * 0.9]
        lag_max, lag_p95, n_push = lag_stats(studio.mesh_pushes, t_moving)
        studio.runner.pause()
        time.sleep(0.5)
        n_before = len(render_only)
        full_alone, _ = stops()
        alone_render_fn = [t for n, t in render_only[n_before:] if n >= 512 * 512 * 0.9]
        full_cov = [c for n, c in coverage if n >= 512 * 512 * 0.9]
        full_size = next(((w, h) for (_, w, h, f) in reversed(renderer.log) if f), (0, 0))
        if browser_ctx is not None:
            browser_ctx.__exit__(None, None, None)

        rows = [
            ("training rate, no browser", f"{base:.2f} it/s", ""),
            ("training rate, camera moving", f"{moving_rate:.2f} it/s ({100 * moving_rate / base:.0f}%)", ">= 70%"),
            ("low-res views while moving",
             f"{moving_renders} in {args.seconds:.0f} s, {1e3 * np.median(low_times):.0f} ms median each", ""),
            (f"full view {full_size[0]}x{full_size[1]}: render+send",
             f"{1e3 * np.median(full_render):.0f} ms median, {1e3 * np.max(full_render):.0f} max"
             + (f" ({100 * np.mean(full_cov):.0f}% of pixels shaded)" if full_cov else ""), "<= 300 ms"),
            ("  of which rendering", f"{1e3 * np.median(full_render_fn):.0f} ms median" if full_render_fn else "-", ""),
            ("  same, training paused", f"{1e3 * np.median(full_alone):.0f} ms median"
             + (f" ({1e3 * np.median(alone_render_fn):.0f} ms rendering)" if alone_render_fn else ""), ""),
            ("  after the camera stops",
             f"{1e3 * np.median(latencies):.0f} ms median"
             f" (incl. {1e3 * studio.options.render.still_delay:.0f} ms still delay)", ""),
            ("mesh lag behind the session", f"{lag_max:.2f} s max, {lag_p95:.2f} s p95 ({n_push} pushes)" if n_push else
             "- (no pushes: the mesh node is hidden in neural shading, its vertices wait until it is shown)", "<= 1 s"),
        ]
    finally:
        studio.stop()
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print()
    print(f"{'measure':<{w0}}  {'value':<{w1}}  target")
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:<{w1}}  {c}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--client", choices=("sim", "browser"), default="sim")
    ap.add_argument("--seconds", type=float, default=24.0, help="seconds of camera motion in all")
    ap.add_argument("--rounds", type=int, default=3, help="baseline / moving alternations (sim)")
    ap.add_argument("--stops", type=int, default=6)
    ap.add_argument("--remesh", type=int, default=1, help="remesh this many times first (a mid-run mesh)")
    ap.add_argument("--preset", default="fast")
    return run(ap.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
