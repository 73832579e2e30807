"""Streaming through the access-token proxy (``studio/ui/auth.py``) against direct (issue 36:
>= 95 % of the direct frame rate and bytes per second, the training rate unchanged).

    python benchmarks/auth_stream.py [--data DIR] [--seconds 8] [--rounds 5] [--preset fast]

One studio trains (``--preset``, the embedded satellite or DATA) behind an :class:`AuthProxy`
on 127.0.0.1; a raw websocket client (viser's protocol, no browser: its decoding would
dominate) connects either straight to viser's port or through the proxy with the token's
cookie, and counts what arrives over ``--seconds``:

- *mesh*: render mode "mesh only", the live mesh pushed while the session trains (frames:
  vertex updates and whole meshes);
- *novel view*: render mode "neural shading", the client's camera orbiting at 30 updates/s,
  so the studio's render thread streams this client's low-resolution views (frames: background
  images).

Side by side: in each of ``--rounds`` windows one direct and one proxied client are connected
at once (who connects first alternates), so both see the same broadcast mesh and the same
machine load (on a shared machine the load drifts more than the proxy could cost); per-client
novel views share the studio's render budget between the two alike. The table gives the medians,
the median of the rounds' proxied / direct ratios and the training rate meanwhile. Last, the
training rate with one client alone (novel views streaming), direct and proxied in alternation.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see studio/__init__.py

import argparse
import asyncio
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import msgspec  # noqa: E402
import zstandard  # noqa: E402

FRAME_TYPES = {"mesh": ("MeshMessage", "vertices"), "novel view": ("BackgroundImageMessage", None)}


def machine() -> str:
    """CPU model and family (lscpu) and ATen's CPU capability."""
    import torch

    fields = {}
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout.splitlines():
            k, _, v = line.partition(":")
            fields[k.strip()] = v.strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return (f"{fields.get('Model name', 'unknown CPU')} (family {fields.get('CPU family', '?')}, "
            f"model {fields.get('Model', '?')}), {os.cpu_count()} logical CPUs, "
            f"torch CPU capability {torch.backends.cpu.get_cpu_capability()}")


def frames_in(raw: bytes, phase: str, dec: zstandard.ZstdDecompressor) -> int:
    """How many frames of ``phase`` one viser websocket message carries."""
    n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    msgs = msgspec.msgpack.decode(dec.decompress(raw[16 : 16 + c], max_output_size=n))["messages"]
    kind, key = FRAME_TYPES[phase]
    return sum(m["type"] == kind or (key is not None and m["type"] == "SceneNodeUpdateMessage" and key in m.get("updates", {}))
               for m in msgs)


def orbit_camera(t: float, center, up, radius: float) -> dict:
    """ViewerCameraMessage of a camera circling ``center`` about ``up``, as viser's page sends it
    (display units; T_world_camera in OpenCV axes: x right, y down, z forward)."""
    import numpy as np

    from studio.cameras import rotmat_to_wxyz

    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    az = 0.6 * t
    eye = np.asarray(center) + radius * (math.cos(az) * a + math.sin(az) * b + 0.3 * up)
    z = np.asarray(center) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, -up)
    x /= np.linalg.norm(x)
    R_world_camera = np.stack([x, np.cross(z, x), z], 1)
    return dict(type="ViewerCameraMessage", wxyz=[float(v) for v in rotmat_to_wxyz(R_world_camera)],
                position=[float(v) for v in eye], fov=0.7, near=0.01, far=1000.0, image_height=600, image_width=800,
                look_at=[float(v) for v in center], up_direction=[float(v) for v in up])


async def _client(url: str, cookie: str | None, phase: str, seconds: float, studio, count: dict, go: asyncio.Event,
                  stop: asyncio.Event) -> None:
    """One client: connect, move its camera, count frames and bytes while ``go`` is set."""
    import viser
    from websockets.asyncio.client import connect

    dec = zstandard.ZstdDecompressor()
    sc = studio.scene
    center, up, radius = sc.display(sc.center), sc.up, 2.5 * float(sc.radius) / sc.scale
    headers = {"Cookie": cookie} if cookie else {}
    async with connect(url, subprotocols=[f"viser-v{viser.__version__}"], additional_headers=headers, max_size=None,
                       compression=None) as ws:
        t_start = time.perf_counter()

        async def read() -> None:
            async for raw in ws:
                f = frames_in(raw, phase, dec)
                if go.is_set() and not stop.is_set():
                    count["frames"] += f
                    count["bytes"] += len(raw)

        async def move() -> None:
            while True:
                await ws.send(msgspec.msgpack.encode(orbit_camera(time.perf_counter() - t_start, center, up, radius)))
                await asyncio.sleep(1 / 30)

        tasks = [asyncio.create_task(read()), asyncio.create_task(move())]
        await stop.wait()
        for t in tasks:
            t.cancel()


async def window(paths: dict[str, tuple[str, str | None]], phase: str, seconds: float, studio) -> dict[str, dict]:
    """Both clients at once (the same broadcast mesh, the same machine load): connect, let the
    backlog pass, then count each one's frames and bytes over the same ``seconds``."""
    counts = {name: {"frames": 0, "bytes": 0} for name in paths}
    go, stop = asyncio.Event(), asyncio.Event()
    clients = [asyncio.create_task(_client(url, cookie, phase, seconds, studio, counts[name], go, stop))
               for name, (url, cookie) in paths.items()]
    await asyncio.sleep(2.0)  # the backlog (the scene, the GUI) and the first views pass
    it0, t0 = studio.session.iteration, time.perf_counter()
    go.set()
    await asyncio.sleep(seconds)
    stop.set()
    dt, its = time.perf_counter() - t0, (studio.session.iteration - it0) / (time.perf_counter() - t0)
    await asyncio.gather(*clients)
    return {name: {"fps": c["frames"] / dt, "Bps": c["bytes"] / dt, "its": its} for name, c in counts.items()}


def run(args) -> int:
    from studio.data import load_dataset
    from studio.nds.config import preset
    from studio.overrides import with_settings
    from studio.nds.session import ReconstructionSession
    from studio.ui import Studio, StudioOptions
    from studio.ui.auth import AuthProxy, cookie_name, open_front

    data = args.data
    if data is None:
        from studio.data.default_scene import default_scene

        data = default_scene()
    ds = load_dataset(data, holdout=8)
    cfg = with_settings(preset(args.preset), {"optim.iterations": 10**7})
    session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    front = open_front("127.0.0.1", 18600, "benchmark-token")  # a token on loopback: the proxy is used
    proxy: AuthProxy = front.proxy
    studio = Studio(session, ds, options=StudioOptions(autostart=True, eval_every=0, initial_mode="mesh only"))
    studio.start(front.server)
    print(f"machine: {machine()}")
    print(f"{data}: {len(ds)} views {ds.width}x{ds.height}, {len(session.faces):,} faces at the start, preset {args.preset}; "
          f"{args.rounds} rounds of {args.seconds:.0f} s per path and phase", flush=True)
    paths = {"direct": (f"ws://127.0.0.1:{front.server.get_port()}", None),
             "proxy": (f"ws://127.0.0.1:{proxy.port}", f"{cookie_name(proxy.port)}={proxy.token}")}
    results: dict[tuple[str, str], list[dict]] = {}
    try:
        for phase in FRAME_TYPES:
            studio.panels.view.mode.value = "mesh only" if phase == "mesh" else "neural shading"
            for k in range(args.rounds):
                order = ("direct", "proxy") if k % 2 == 0 else ("proxy", "direct")  # who connects first
                rs = asyncio.run(window({name: paths[name] for name in order}, phase, args.seconds, studio))
                for name, r in rs.items():
                    results.setdefault((phase, name), []).append(r)
                    print(f"  {phase:<10} round {k} {name:<6} {r['fps']:7.2f} frames/s {r['Bps'] / 1e6:8.3f} MB/s "
                          f"(training {r['its']:.2f} it/s)", flush=True)
        # the training rate with one client alone, direct or through the proxy, alternated
        # (novel views streaming: the heavier traffic), pairs of adjacent windows compared
        studio.panels.view.mode.value = "neural shading"
        alone: dict[str, list[float]] = {"direct": [], "proxy": []}
        for k in range(args.rounds):
            for name in (("direct", "proxy") if k % 2 == 0 else ("proxy", "direct")):
                r = asyncio.run(window({name: paths[name]}, "novel view", args.seconds, studio))[name]
                alone[name].append(r["its"])
                print(f"  training   round {k} {name:<6} alone: {r['its']:.2f} it/s ({r['fps']:.2f} frames/s)", flush=True)
    finally:
        studio.stop()
        front.stop()
    med = lambda phase, name, key: statistics.median(r[key] for r in results[(phase, name)])  # noqa: E731
    print()
    print(f"{'phase':<11} {'path':<7} {'frames/s':>9} {'MB/s':>8}")
    for phase in FRAME_TYPES:
        for name in ("direct", "proxy"):
            print(f"{phase:<11} {name:<7} {med(phase, name, 'fps'):>9.2f} {med(phase, name, 'Bps') / 1e6:>8.3f}")
        # per round (same window, same load), then the median of the rounds' ratios
        ratio = [statistics.median(p[k] / max(d[k], 1e-12) for p, d in zip(results[(phase, "proxy")], results[(phase, "direct")]))
                 for k in ("fps", "Bps")]
        print(f"{phase:<11} {'ratio':<7} {100 * ratio[0]:>8.1f}% {100 * ratio[1]:>7.1f}%   (proxy / direct, median of the "
              f"rounds; goal >= 95 %); training {med(phase, 'direct', 'its'):.2f} it/s meanwhile")
    pair = [p / max(d, 1e-12) for p, d in zip(alone["proxy"], alone["direct"])]
    print(f"{'training':<11} direct alone {statistics.median(alone['direct']):.2f} it/s, proxy alone "
          f"{statistics.median(alone['proxy']):.2f} it/s: ratio {100 * statistics.median(pair):.1f}% (median of the "
          f"rounds' proxy / direct; per round {', '.join(f'{100 * x:.0f}%' for x in pair)})")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="dataset (default: the embedded satellite)")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per window")
    ap.add_argument("--rounds", type=int, default=5, help="direct / proxy alternations per phase (medians)")
    return run(ap.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
