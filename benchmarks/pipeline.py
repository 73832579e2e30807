"""Iterations per second and the per-stage breakdown of the default preset (issue 8).

    python benchmarks/pipeline.py [--scenes satellite dtu65] [--iterations 200] [--precision auto bf16 fp32]

Runs the default preset with its remesh schedule scaled to ``--iterations`` (so the mix of
mesh sizes matches a full 2000-iteration run), prints it/s, the hierarchical timing table,
and how close the shading MLP comes to this machine's own matrix-multiply throughput for
the same FLOPs. Goals on 2 cores: >= 10 it/s on the procedural satellite (256x256), >= 4 it/s
on dtu_scan65_400, MLP within 2x of matmul throughput.
"""

from __future__ import annotations

import common  # noqa: I001  (first: the repository root on sys.path)
import studio

# spinning OpenMP threads when the machine is idle, as `python -m studio reconstruct` does
WAIT_POLICY = studio.spin_if_idle()

import statistics
import time

import torch

from studio.nds.config import preset, scale_iterations
from studio.overrides import with_settings
from studio.overrides import apply_overrides

from studio.method import fused_adam  # noqa: E402
from studio.nds.session import ReconstructionSession  # noqa: E402
from studio.nds.shader import NeuralShader, ShaderConfig, shade

from common import DATA  # noqa: E402


def load_scene(name: str):
    from studio.data import load_dataset

    if name == "satellite":
        from studio.data.default_scene import default_scene

        return load_dataset(default_scene())
    if name == "dtu65":
        p = DATA / "dtu_scan65_400"
        if not p.exists():
            return None
        return load_dataset(p)
    return load_dataset(name)


def median_time(fn, reps: int = 15, warmup: int = 3) -> float:
    """Median seconds of ``reps`` calls of ``fn`` after ``warmup`` untimed ones."""
    return common.spread(common.repeat(fn, reps, warmup))["median"]


def matmul_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    if dtype == torch.bfloat16:
        a, b = a.bfloat16(), b.bfloat16()
    return 2 * n**3 / common.spread(common.repeat(lambda: a @ b, reps, warmup=1))["min"] / 1e9


def mlp_gflops(points: int, precision: str, reps: int = 5, config: ShaderConfig | None = None) -> tuple[float, float]:
    """Achieved GFLOP/s of shader forward+backward+Adam on ``points`` points (3x forward FLOPs),
    with the session's own optimizer (fused Adam where torch has it)."""
    sh = NeuralShader(config)
    opt = fused_adam(sh.parameters(), 1e-3)
    n_params = sum(p.numel() for p in sh.parameters())
    x = torch.rand(points, 3) * 2 - 1
    nrm = torch.nn.functional.normalize(torch.randn(points, 3), dim=-1)
    vd = torch.nn.functional.normalize(torch.randn(points, 3), dim=-1)

    def step() -> None:
        opt.zero_grad()
        shade(sh, x, nrm, vd, precision, light_dir=vd if sh.config.light_input else None).mean().backward()
        opt.step()

    t = median_time(step, reps, warmup=1)
    return 6 * n_params * points / t / 1e9, t


def gemm_floor_gflops(points: int, precision: str, reps: int = 15, config: ShaderConfig | None = None) -> tuple[float, float]:
    """GFLOP/s of only the shader's matrix products (forward, input and weight gradients, the
    exact layer shapes, no padding, no activations, bias, encoding or Adam): the best any
    implementation of this MLP could reach with this machine's GEMM library."""
    sh = NeuralShader(config)
    dt = torch.bfloat16 if precision == "bf16" else torch.float32
    lins = [m for m in sh.modules() if isinstance(m, torch.nn.Linear)]
    Ws = [m.weight.detach().to(dt) for m in lins]
    Xs = [torch.randn(points, m.in_features, dtype=dt) for m in lins]
    Gs = [torch.randn(points, m.out_features, dtype=dt) for m in lins]

    def gemms() -> None:
        for W, X, G in zip(Ws, Xs, Gs):
            X @ W.t()
            G @ W
            G.t() @ X

    t = median_time(gemms, reps, warmup=3)
    flops = 6 * sum(m.in_features * m.out_features for m in lins) * points
    return flops / t / 1e9, t


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--scenes", nargs="+", default=["satellite", "dtu65"])
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="override settings, as reconstruct --set")
    ap.add_argument("--precision", nargs="+", default=["auto"], help="auto (studio.precision: bf16 only where fast), bf16, fp32")
    args = ap.parse_args()
    machine = common.machine()
    print(common.machine_text(machine))
    summary = []
    for name in args.scenes:
        ds = load_scene(name)
        if ds is None:
            print(f"{name}: skipped (data not found)")
            continue
        for prec in args.precision:
            cfg = scale_iterations(apply_overrides(preset(args.preset), args.set), args.iterations)
            cfg = with_settings(cfg, {"optim.precision": prec})
            session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
            prec = session.precision  # what "auto" resolved to
            print(f"{name}: {session.precision_choice}")
            session.step()  # warm-up
            session.profiler.reset()
            n_pts = []
            t0 = time.perf_counter()
            while session.iteration < args.iterations:
                session.step()
                w = session.weights
                n = int(session.masks[session.last_views].sum() * w.shading_fraction)
                n_pts.append(min(n, w.shading_pixels) if w.shading_pixels > 0 else n)
            wall = time.perf_counter() - t0
            its = (args.iterations - 1) / wall
            t_remesh = session.profiler.totals.get("remeshing", 0.0)
            t_iter = (wall - t_remesh) / (args.iterations - 1)
            n_remesh = len(cfg.remesh.iterations)
            # the full schedule remeshes as often (same mesh sizes) but over 2000 iterations
            projected = 1.0 / (t_iter + t_remesh / 2000) if args.iterations < 2000 else its
            print(
                f"\n== {name} ({ds.width}x{ds.height}, {len(ds)} views), precision {prec}: {its:.2f} it/s measured "
                f"over {args.iterations} iterations incl. {n_remesh} remeshes ({t_remesh:.1f} s); "
                f"{1 / t_iter:.2f} it/s without them; {projected:.2f} it/s projected for 2000 iterations; "
                f"final faces {session.faces.shape[0]}"
            )
            print(session.profiler.table())
            pts = int(statistics.median(n_pts))
            dt = torch.bfloat16 if prec == "bf16" else torch.float32
            mm = matmul_gflops(dt)
            mg, mt = mlp_gflops(pts, prec, config=cfg.shader)
            gg, gt = gemm_floor_gflops(pts, prec, config=cfg.shader)
            print(
                f"shading MLP at {pts} points: {mt * 1e3:.1f} ms fwd+bwd+step = {mg:.0f} GFLOP/s; "
                f"{prec} matmul {mm:.0f} GFLOP/s; ratio matmul/MLP = {mm / mg:.2f}x (goal <= 2)\n"
                f"  floor: the MLP's own GEMMs alone (exact shapes) {gt * 1e3:.1f} ms = {gg:.0f} GFLOP/s, "
                f"ratio {mm / gg:.2f}x; everything else (activations, bias, encoding, padding, casts, Adam) "
                f"{(mt - gt) * 1e3:.1f} ms (MLP / its own GEMMs = {mt / gt:.2f}x)"
            )
            summary.append({"scene": name, "precision": prec, "its": its, "its_no_remesh": 1 / t_iter, "its_2000": projected,
                            "matmul_gflops": mm, "mlp_gflops": mg, "gemm_gflops": gg, "matmul_over_mlp": mm / mg,
                            "points": pts, "faces": int(session.faces.shape[0]), "iterations": args.iterations,
                            "preset": args.preset, "set": list(args.set)})
    common.print_table(summary, ["scene", "precision", "its", "its_no_remesh", "its_2000", "matmul_over_mlp"],
                       ["scene", "precision", "it/s", "no remesh", "@2000", "matmul/MLP"], digits=2)
    cases = [common.case(f"{r['scene']}, `--preset {r['preset']}`, {r['iterations']} iterations in one process, {r['precision']}",
                         f"{r['its_no_remesh']:.2f} it/s without the remeshes; MLP at {r['matmul_over_mlp']:.2f}x of matmul time",
                         "MLP within 2x of matmul") for r in summary]
    common.write_result("pipeline", summary, machine, cases, args=args)


if __name__ == "__main__":
    main()
