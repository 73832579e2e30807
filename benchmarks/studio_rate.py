"""The studio's training rate against the CLI's, on the same mesh (issue 19: >= 80 %).

    python benchmarks/studio_rate.py [--data DIR] [--method mesh|nerf] [--iterations 300] [--seconds 20] [--repeats 3] [--client browser|browser-mesh|browser-nocameras|none]
                                     [--options mesh_hz=2 render.refresh_duty=0.05]

Both sides run the default preset on the same dataset from the same state: ``--iterations``
steps first (the remesh schedule scaled to twice that, so the mesh is mid-run), then

- *CLI*: a fresh process, started like ``python -m studio reconstruct`` (the wait policy
  ``spin_if_idle`` picks), steps the session for ``--seconds``;
- *studio*: a fresh process, started like ``app.py`` (the studio's wait policy), serves the
  session with one headless Chromium connected in "neural shading" mode and the camera still
  (``--client none``: no browser; ``browser-mesh``: the browser in "mesh only" mode;
  ``browser-nocameras``: neural shading with the View panel's "Cameras" off), and reads the studio's own rate (its status line's it/s)
  over ``--seconds``.

With ``--repeats N`` the two alternate N times (CLI, studio, CLI, ...), so that a machine whose
speed drifts moves both sides alike; the table gives each pair and the medians.

Prints both rates and their ratio, and what each process ran on.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

import common
from common import ROOT

CHILD = r'''
import json, sys, time
sys.path.insert(0, {root!r})
mode, data, iterations, seconds, client, options, method = {args!r}
import studio
if mode == "cli":
    studio.spin_if_idle()
import os
from studio.data import load_dataset
from studio.overrides import with_settings
sys.path.insert(0, {bench!r})
import common
ds = load_dataset(data, holdout=8)
if method == "nerf":
    from studio.nerf import NerfSession
    from studio.nerf.config import nerf_preset
    cfg = with_settings(nerf_preset("default"), {{"optim.iterations": 10**6}})
    s = NerfSession.from_dataset(ds, cfg, log=lambda m: None)
    while s.iteration < iterations:
        s.step()
else:
    from studio.nds.config import preset, scale_iterations
    from studio.nds.session import ReconstructionSession
    cfg = scale_iterations(preset("default"), 2 * iterations)
    cfg = with_settings(cfg, {{"optim.iterations": 10**6}})  # never completes here
    s = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    s.set_schedule(remesh_at=tuple(i for i in s.state.remesh_at if i <= iterations))
    while s.iteration < iterations:
        s.step()
    s.set_schedule(remesh_at=())
out = {{"machine": common.machine(), "faces": int(s.faces.shape[0]) if method == "mesh" else 0, "policy": os.environ.get("OMP_WAIT_POLICY")}}
if mode == "cli":
    for _ in range(5):
        s.step()
    t0, n0 = time.perf_counter(), s.iteration
    while time.perf_counter() - t0 < seconds:
        s.step()
    out["rate"] = (s.iteration - n0) / (time.perf_counter() - t0)
else:
    from net_utils import free_port
    from studio.ui import Studio, StudioOptions
    from studio.overrides import apply_overrides
    opts = apply_overrides(StudioOptions(autostart=True, eval_every=100), options)  # mesh_hz=2 render.refresh_duty=0.05
    st = Studio(s, ds, port=free_port(), options=opts).start()
    try:
        if client.startswith("browser"):
            from studio.ui.browser import chromium, open_studio
            with chromium(1000, 700) as (_, page):
                open_studio(page, st.url)
                page.get_by_label("Render mode").click()
                page.get_by_role("option", name="mesh only" if client == "browser-mesh" else "neural shading").click()
                if client == "browser-nocameras":
                    page.get_by_label("Cameras").click()  # the View panel's checkbox: frusta hidden
                time.sleep(8.0)  # the first full-resolution view, then a still camera
                t0, n0 = time.perf_counter(), st.runner.steps_done
                time.sleep(seconds)
                out["rate"] = (st.runner.steps_done - n0) / (time.perf_counter() - t0)
                out["status_rate"] = st.runner.iterations_per_second()
        else:
            time.sleep(5.0)
            t0, n0 = time.perf_counter(), st.runner.steps_done
            time.sleep(seconds)
            out["rate"] = (st.runner.steps_done - n0) / (time.perf_counter() - t0)
            out["status_rate"] = st.runner.iterations_per_second()
    finally:
        st.stop()
print("RESULT " + json.dumps(out))
'''


def child(mode: str, data: str, iterations: int, seconds: float, client: str, env: dict | None = None,
          options: list[str] | None = None, method: str = "mesh") -> dict:
    import os

    code = CHILD.format(root=str(ROOT), bench=str(common.BENCH), args=(mode, data, iterations, seconds, client, list(options or ()), method))
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT / "tests", capture_output=True, text=True, env={**os.environ, **(env or {})})
    line = next((l for l in p.stdout.splitlines() if l.startswith("RESULT ")), None)
    if line is None:
        raise SystemExit(f"{mode} child failed:\n{p.stderr[-3000:]}")
    return json.loads(line[7:])


def wait_for_idle(timeout: float = 60.0) -> None:
    """Wait until under a quarter of a core is busy (a browser of the last studio run may still
    be closing): ``spin_if_idle`` would otherwise leave the CLI side's threads sleeping."""
    import studio  # no torch; but it sets OMP_WAIT_POLICY=PASSIVE here, which the children must not inherit

    if studio.USER_WAIT_POLICY is None:
        os.environ.pop("OMP_WAIT_POLICY", None)
    end = time.monotonic() + timeout
    while studio._busy_cores() >= 0.25 and time.monotonic() < end:
        time.sleep(0.5)


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--data", default=None, help="dataset (default: the embedded satellite)")
    ap.add_argument("--method", choices=["mesh", "nerf"], default="mesh", help="the method both sides train")
    ap.add_argument("--iterations", type=int, default=300, help="steps before the rates are measured")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--client", choices=["browser", "browser-mesh", "browser-nocameras", "none"], default="browser")
    ap.add_argument("--studio-env", nargs="*", default=[], metavar="KEY=VALUE",
                    help="environment of the studio process only, e.g. OMP_WAIT_POLICY=ACTIVE or GOMP_SPINCOUNT=20000")
    ap.add_argument("--options", nargs="*", default=[], metavar="KEY=VALUE",
                    help="StudioOptions fields of the studio process, e.g. mesh_hz=2 render.refresh_duty=0.05")
    ap.add_argument("--repeats", type=int, default=3, help="CLI / studio pairs, alternated (medians reported)")
    args = ap.parse_args()
    data = args.data or str(common.default_scene_path())
    env = dict(a.split("=", 1) for a in args.studio_env)
    pairs = []
    for _ in range(max(1, args.repeats)):
        wait_for_idle()  # the CLI side chooses its wait policy as reconstruct does: on an idle machine
        cli = child("cli", data, args.iterations, args.seconds, args.client, method=args.method)
        st = child("studio", data, args.iterations, args.seconds, args.client, env, args.options, method=args.method)
        pairs.append((cli, st))
    cli, st = pairs[0]
    print(common.machine_text(cli["machine"]))
    what = f"{cli['faces']} faces" if args.method == "mesh" else "radiance field"
    print(f"{data}: {args.method} method, {what} after {args.iterations} iterations")
    extra = f"client {args.client}" + ("; " + " ".join(args.options) if args.options else "") \
        + ("; " + " ".join(args.studio_env) if args.studio_env else "")
    print(f"studio: {st['policy']} threads ({extra})")
    print(f"{'pair':>5} {'CLI it/s':>9} {'CLI policy':>11} {'studio it/s':>12} {'status line':>12} {'studio/CLI':>11}")
    ratios = []
    for k, (c, t) in enumerate(pairs):
        ratios.append(t["rate"] / c["rate"])
        print(f"{k:>5} {c['rate']:>9.2f} {c['policy']:>11} {t['rate']:>12.2f} {t['status_rate']:>12.2f} {100 * ratios[-1]:>10.0f}%")
    if len(pairs) > 1:
        med = lambda v: float(statistics.median(v))  # noqa: E731
        print(f"{'med.':>5} {med([c['rate'] for c, _ in pairs]):>9.2f} {'':>11} {med([t['rate'] for _, t in pairs]):>12.2f} "
              f"{med([t['status_rate'] for _, t in pairs]):>12.2f} {100 * med(ratios):>10.0f}%")
    print(f"studio / CLI = {100 * statistics.median(ratios):.0f}%  (goal >= 80%)")
    rows = [{"pair": k, "cli_rate": c["rate"], "cli_policy": c["policy"], "studio_rate": t["rate"],
             "status_rate": t["status_rate"], "ratio": t["rate"] / c["rate"]} for k, (c, t) in enumerate(pairs)]
    r = common.spread(ratios)
    cli_s, st_s = common.spread([c["rate"] for c, _ in pairs]), common.spread([t["rate"] for _, t in pairs])
    summary = [common.case(f"studio rate / CLI rate, {args.method}" + (f" at {cli['faces']} faces" if args.method == "mesh" else "")
                           + f", client {args.client}" + (f" ({extra})" if args.options or args.studio_env else ""),
                           f"{100 * r['median']:.0f} % (median of {r['n']}, {100 * r['min']:.0f}-{100 * r['max']:.0f} %: "
                           f"CLI {cli_s['min']:.2f}-{cli_s['max']:.2f} it/s, studio {st_s['min']:.2f}-{st_s['max']:.2f})",
                           ">= 80 %")]
    name = "studio_rate" + ("" if args.method == "mesh" else f"_{args.method}") + ("" if args.client == "browser" else f"_{args.client}")
    common.write_result(name, rows, cli["machine"], summary, args=args)


if __name__ == "__main__":
    main()
