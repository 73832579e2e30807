"""Many clients against one studio: exceptions, memory, novel views, training rate (issue 7).

    python benchmarks/soak.py [--clients 8] [--seconds 60] [--solo 15] [--data DIR]

One studio trains the default preset on the embedded satellite scene (or DATA), remeshed
``--remesh`` times first (a mid-run mesh). Then ``--clients`` scripted clients, in a separate process, connect to
the real viser websocket with the browser's protocol (the viser version subprotocol, msgpack
camera messages, zstd-compressed message windows back) and move their cameras along orbits for
``--seconds``, each stopping for a moment now and then so that full-resolution views are asked
for too. Measured:

- exceptions: in any server thread (``threading.excepthook``), in the render threads, in the
  training loop, and in the clients (a dropped connection counts);
- memory: the server's resident set every second; "bounded" = the growth over the second half
  of the soak stays under ``--rss-slack`` MB;
- novel views: background images each client received, and its longest wait between two;
- training: iterations per second during the soak against the solo rate measured before and
  after it (their mean, so a drifting machine load cancels), goal >= 50%.

Prints a table with the goals; exit status 1 if one is missed.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see studio/__init__.py

import argparse
import asyncio
import json
import math
import socket
import subprocess
import sys
import threading
import time

import numpy as np

import common  # the repository root on sys.path


# ----------------------------------------------------------------------------- the clients
def look_at_wxyz(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of R_world_camera for an OpenCV camera at ``eye`` looking at
    ``target`` with image-up ``up``: the project's own look-at."""
    from studio.cameras import Cameras, intrinsics_from_fov, rotmat_to_wxyz

    K = intrinsics_from_fov(30.0, 64, 64)
    cam = Cameras.look_at(eye[None].astype(np.float32), target.astype(np.float32), up.astype(np.float32), K, 64, 64)
    return tuple(float(v) for v in rotmat_to_wxyz(cam.R[0].double().numpy().T))


async def one_client(k: int, args, stats: dict, t_end: float) -> None:
    import msgspec
    import viser
    import websockets
    import zstandard

    center, up = np.array(args.center), np.array(args.up)
    up = up / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    st = stats[k] = {"images": 0, "image_times": [], "bytes": 0, "messages": 0, "errors": [], "camera_updates": 0}
    dec = zstandard.ZstdDecompressor()
    uri = f"ws://127.0.0.1:{args.port}"
    try:
        async with websockets.connect(uri, subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            st["connected"] = time.time()

            async def reader() -> None:
                async for raw in ws:
                    st["bytes"] += len(raw)
                    n_inner = int.from_bytes(raw[0:8], "little")
                    n_comp = int.from_bytes(raw[8:16], "little")
                    inner = msgspec.msgpack.decode(dec.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner))
                    for m in inner["messages"]:
                        st["messages"] += 1
                        if m.get("type") == "BackgroundImageMessage" and m.get("rgb_data") is not None:
                            st["images"] += 1
                            st["image_times"].append(time.time())

            task = asyncio.create_task(reader())
            t0 = time.time()
            phase = 2 * math.pi * k / max(1, args.clients)
            while time.time() < t_end:
                t = time.time() - t0
                # move for 4.5 s, hold still for 1.5 s (a full-resolution view is asked for)
                cycle = t % 6.0
                if cycle < 4.5 or st["camera_updates"] == 0:
                    tm = t - (t // 6.0) * 1.5
                    az, el = phase + 0.5 * tm, 0.35 * math.sin(0.4 * tm + phase)
                    d = math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up
                    eye = center + args.radius * d
                    msg = {
                        "type": "ViewerCameraMessage",
                        "wxyz": look_at_wxyz(eye, center, up),
                        "position": tuple(float(v) for v in eye),
                        "fov": args.fov,
                        "near": 0.01,
                        "far": 1000.0,
                        "image_height": 600,
                        "image_width": 800,
                        "look_at": tuple(float(v) for v in center),
                        "up_direction": tuple(float(v) for v in up),
                    }
                    await ws.send(msgspec.msgpack.encode(msg))
                    st["camera_updates"] += 1
                if task.done():  # the reader ended: the server closed the connection
                    exc = task.exception()
                    st["errors"].append(f"connection closed early: {exc!r}")
                    break
                await asyncio.sleep(1 / 30)
            task.cancel()
    except Exception as e:  # noqa: BLE001 - every failure is a finding to report
        st["errors"].append(f"{type(e).__name__}: {e}")


def client_main(args) -> None:
    """The client process: ``--clients`` websocket clients in one event loop; JSON on stdout."""
    stats: dict = {}
    t_end = time.time() + args.seconds

    async def all_clients() -> None:
        tasks = []
        for k in range(args.clients):
            tasks.append(asyncio.create_task(one_client(k, args, stats, t_end)))
            await asyncio.sleep(0.2)  # staggered arrivals
        await asyncio.gather(*tasks)

    asyncio.run(all_clients())
    print(json.dumps(stats))


# ----------------------------------------------------------------------------- the server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


def server_main(args) -> int:
    import torch

    from studio.data import load_dataset
    from studio.nds.config import preset
    from studio.overrides import with_settings
    from studio.nds.session import ReconstructionSession
    from studio.ui import Studio, StudioOptions

    thread_errors: list[str] = []
    threading.excepthook = lambda a: thread_errors.append(f"{a.thread.name if a.thread else '?'}: {a.exc_type.__name__}: {a.exc_value}")

    data = args.data
    if data is None:
        from studio.data.default_scene import default_scene

        data = default_scene()
    ds = load_dataset(data, holdout=8)
    cfg = with_settings(preset(args.preset), {"optim.iterations": 1_000_000, "remesh.iterations": ()})
    session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    for _ in range(args.remesh):
        session.remesh()
    studio = Studio(session, ds, port=free_port(), options=StudioOptions(autostart=False, eval_every=0)).start()
    s = studio.session
    print(
        f"{data}: {len(ds)} views {ds.width}x{ds.height}, mesh {len(s.faces):,} faces, torch threads "
        f"{torch.get_num_threads()}, {args.clients} clients x {args.seconds:.0f} s; {s.precision_choice}",
        flush=True,
    )
    machine = common.machine()
    print(common.machine_text(machine), flush=True)
    for _ in range(3):
        studio.runner.step_once()

    def solo(seconds: float) -> float:
        studio.runner.resume()
        time.sleep(0.7)
        i0, t0 = s.iteration, time.perf_counter()
        time.sleep(seconds)
        return (s.iteration - i0) / (time.perf_counter() - t0)

    solo_before = solo(args.solo)
    print(f"solo before: {solo_before:.2f} it/s", flush=True)
    rss_start = rss_mb()
    threads_before = threading.active_count()
    threads_names_before = {t.name for t in threading.enumerate()}

    radius = 0.75 * float(np.median(np.linalg.norm(ds.cameras.centers.double().numpy() - studio.scene.center, axis=1)))
    cmd = [
        sys.executable, __file__, "--client-worker", "--port", str(studio.port), "--clients", str(args.clients),
        "--seconds", str(args.seconds), "--fov", str(float(ds.cameras.fov_y[0])), "--radius", str(radius),
        "--center", *map(str, studio.scene.center), "--up", *map(str, studio.scene.up),
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    # the soak window: from the moment all clients are connected to the clients' end
    t_wait = time.perf_counter()
    while len(studio.renderers) < args.clients and time.perf_counter() - t_wait < 30 and proc.poll() is None:
        time.sleep(0.05)
    connected = len(studio.renderers)
    i0, t0 = s.iteration, time.perf_counter()
    rss: list[tuple[float, float]] = []
    peak_renderers = connected
    while proc.poll() is None:
        rss.append((time.perf_counter() - t0, rss_mb()))
        peak_renderers = max(peak_renderers, len(studio.renderers))
        time.sleep(1.0)
    soak_window = time.perf_counter() - t0
    soak_rate = (s.iteration - i0) / soak_window
    out, err = proc.communicate()
    try:
        stats = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        print(f"client process failed (rc {proc.returncode}):\n{err[-2000:]}", file=sys.stderr)
        studio.stop()
        return 1
    time.sleep(2.0)  # disconnects reach the server
    left_renderers = len(studio.renderers)
    rss_after = rss_mb()
    solo_after = solo(args.solo)
    print(f"solo after: {solo_after:.2f} it/s", flush=True)
    render_errors = [e for r in studio._all_renderers for e in r.errors]
    budget = studio.render_budget
    studio.stop()
    time.sleep(0.5)
    threads_after = threading.active_count()
    extra_threads = sorted({t.name for t in threading.enumerate()} - threads_names_before)

    # ---------------------------------------------------------------- figures
    solo_rate = 0.5 * (solo_before + solo_after)
    client_errors = [f"client {k}: {e}" for k, st in stats.items() for e in st["errors"]]
    errors = thread_errors + render_errors + list(studio.errors) + client_errors
    images = [st["images"] for st in stats.values()]
    gaps = []
    for st in stats.values():
        t = np.array(st["image_times"])
        t = t[t >= t[0] + 3.0] if len(t) else t  # after the first 3 s of each client
        gaps.append(float(np.max(np.diff(t))) if len(t) > 1 else math.inf)
    half = [m for (t, m) in rss if t >= soak_window / 2]
    growth = (max(half) - half[0]) if half else math.nan
    rows = [
        ("clients connected", f"{connected} of {args.clients} (most at once {peak_renderers})", f"{args.clients}",
         connected == args.clients),
        ("exceptions (server threads, renderers, training, clients)", f"{len(errors)}", "0", not errors),
        ("server memory (RSS)", f"{rss_start:.0f} MB before, peak {max(m for _, m in rss):.0f}, {rss_after:.0f} after", "", True),
        ("RSS growth over the second half", f"{growth:.0f} MB", f"<= {args.rss_slack:.0f} MB", growth <= args.rss_slack),
        ("novel views per client", f"min {min(images)}, median {int(np.median(images))}, max {max(images)}", ">= 1 every few s",
         min(images) > 0),
        ("longest wait for a view (any client)", f"{max(gaps):.2f} s", f"<= {args.max_gap:.0f} s", max(gaps) <= args.max_gap),
        ("render time, all clients", f"{budget.spent:.1f} s ({100 * budget.spent / (soak_window + 2 * args.solo):.0f}% of the time)", "", True),
        ("training rate solo (before / after)", f"{solo_before:.2f} / {solo_after:.2f} it/s", "", True),
        ("training rate during the soak", f"{soak_rate:.2f} it/s ({100 * soak_rate / solo_rate:.0f}% of solo)", ">= 50%",
         soak_rate >= 0.5 * solo_rate),
        ("renderers left after the clients went", f"{left_renderers}; threads {threads_before} before, {threads_after} after stop"
         + (f" ({', '.join(extra_threads)})" if extra_threads else ""),
         "0", left_renderers == 0),
    ]  # fmt: skip
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print()
    print(f"{'measure':<{w0}}  {'value':<{w1}}  {'goal':<18} ok")
    for a, b, c, ok in rows:
        print(f"{a:<{w0}}  {b:<{w1}}  {c:<18} {'yes' if ok else 'NO'}")
    for e in errors[:10]:
        print("error:", e.splitlines()[0])
    ok = all(r[3] for r in rows)
    summary = [common.case(f"{args.clients} websocket clients for {args.seconds:.0f} s, {len(s.faces):,} faces: exceptions, "
                           "views per client, RSS growth, training rate",
                           f"{len(errors)}, {min(images)}-{max(images)}, {growth:.0f} MB, {100 * soak_rate / solo_rate:.0f} % of solo",
                           f"0, >= 1, <= {args.rss_slack:.0f} MB, >= 50 %")]
    common.write_result("soak", [{"measure": a, "value": b, "goal": c, "ok": ok_} for a, b, c, ok_ in rows], machine, summary,
                        args=args, errors=errors[:10], all_ok=ok)
    return 0 if ok else 1


def main() -> int:
    ap = common.parser(__doc__)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--solo", type=float, default=15.0, help="seconds of solo training before and after")
    ap.add_argument("--data", default=None)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--remesh", type=int, default=2, help="remesh this many times first (2: ~35k faces, a mid-run mesh)")
    ap.add_argument("--rss-slack", type=float, default=100.0, help="MB of growth allowed over the second half")
    ap.add_argument("--max-gap", type=float, default=5.0, help="longest acceptable wait between two views")
    # the client process
    ap.add_argument("--client-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--fov", type=float, default=0.6, help=argparse.SUPPRESS)
    ap.add_argument("--radius", type=float, default=3.0, help=argparse.SUPPRESS)
    ap.add_argument("--center", type=float, nargs=3, default=[0, 0, 0], help=argparse.SUPPRESS)
    ap.add_argument("--up", type=float, nargs=3, default=[0, 0, 1], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client_worker:
        client_main(args)
        return 0
    return server_main(args)


if __name__ == "__main__":
    raise SystemExit(main())
