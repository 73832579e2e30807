"""Speed of one NDS shader training step (forward + backward + Adam), float32 vs bfloat16.

    python benchmarks/shader.py                     # 30k, 60k, 120k points on the CPU
    python benchmarks/shader.py --points 250000 --device cuda

Prints, per point count, the median step time of each precision and the MLP's achieved FLOP
rate, next to the machine's measured ``torch.matmul`` throughput in the same precision. FLOPs
of one step are counted as 3 x forward (backward ~ 2 x forward), forward = 2 x params x points;
the encoding, activations and Adam are left out, so the ratio is a lower bound on how well the
step uses the matmul units. On a shared machine the numbers move by 10-30 %.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see studio/__init__.py
import sys  # noqa: E402

# the package, not benchmarks/studio.py, must answer `import studio`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import platform
import statistics
import time
from dataclasses import dataclass, field

import torch
import tyro

from studio.nds.shader import NeuralShader, ShaderConfig, bf16_supported, shade


@dataclass
class Args:
    points: list[int] = field(default_factory=lambda: [30_000, 60_000, 120_000])
    """Numbers of shaded points (covered pixels) per step."""
    repeats: int = 5
    """Timed runs per setting; the median is reported."""
    warmup: int = 2
    """Untimed runs before timing (oneDNN picks and caches kernels on the first calls)."""
    matmul_size: int = 2048
    """n of the n x n x n matmul used to measure the machine's throughput."""
    device: str = "cpu"
    """Torch device to run on."""
    threads: int | None = None
    """torch.set_num_threads; default: leave torch's choice."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


def matmul_gflops(n: int, dtype: torch.dtype, device: torch.device, repeats: int) -> float:
    g = torch.Generator(device=device).manual_seed(0)
    a = torch.randn(n, n, generator=g, device=device).to(dtype)
    b = torch.randn(n, n, generator=g, device=device).to(dtype)
    for _ in range(2):
        torch.matmul(a, b)
    # The best of the runs: the machine's throughput, not its current load.
    t = min(_timed(lambda: torch.matmul(a, b), device) for _ in range(repeats))
    return 2 * n**3 / t / 1e9


def make_step(points: int, precision: str, device: torch.device):
    """One shader training step on random G-buffer samples, as in a reconstruction iteration."""
    torch.manual_seed(0)
    shader = NeuralShader(ShaderConfig()).to(device)
    opt = torch.optim.Adam(shader.parameters(), lr=1e-3)
    pos = torch.rand(points, 3, device=device) * 2 - 1
    nrm = torch.nn.functional.normalize(torch.randn(points, 3, device=device), dim=1)
    view = torch.nn.functional.normalize(torch.randn(points, 3, device=device), dim=1)
    target = torch.rand(points, 3, device=device)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        rgb = shade(shader, pos, nrm, view, precision=precision)
        torch.nn.functional.l1_loss(rgb, target).backward()
        opt.step()

    return step


def step_times(points: int, precisions: list[str], device: torch.device, repeats: int,
               warmup: int) -> dict[str, list[float]]:
    """Step times per precision; the precisions alternate run by run so that both see the
    same background load on a shared machine."""
    steps = {p: make_step(points, p, device) for p in precisions}
    for p in precisions:
        for _ in range(warmup):
            steps[p]()
    times: dict[str, list[float]] = {p: [] for p in precisions}
    for _ in range(repeats):
        for p in precisions:
            times[p].append(_timed(steps[p], device))
    return times


def main(args: Args) -> None:
    device = torch.device(args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    n_params = sum(p.numel() for p in NeuralShader().parameters())
    has_bf16 = bf16_supported(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine()
    from studio.precision import cpu_description, resolve_precision

    print(f"device {device} ({name}); machine: {cpu_description()}; 'auto' would choose: {resolve_precision('auto', device)}")
    if device.type == "cpu":
        print(f"CPU capability: {torch.backends.cpu.get_cpu_capability()}")
    print(f"NDS shader: {n_params:,} parameters; step FLOPs = 6 x params x points")

    peak = {"fp32": matmul_gflops(args.matmul_size, torch.float32, device, args.repeats)}
    if has_bf16:
        peak["bf16"] = matmul_gflops(args.matmul_size, torch.bfloat16, device, args.repeats)
    n = args.matmul_size
    print(f"matmul {n}x{n}x{n}: float32 {peak['fp32']:.0f} GFLOP/s"
          + (f", bfloat16 {peak['bf16']:.0f} GFLOP/s" if has_bf16 else ", bfloat16 unsupported"))
    print()

    precisions = ["fp32"] + (["bf16"] if has_bf16 else [])
    header = (f"{'points':>8} | {'precision':>9} | {'median ms':>9} | {'min ms':>7} | {'speedup':>7} | "
              f"{'MLP GFLOP/s':>11} | {'of matmul':>9}")
    print(header)
    print("-" * len(header))
    for points in args.points:
        times = step_times(points, precisions, device, args.repeats, args.warmup)
        base = statistics.median(times["fp32"])
        for prec in precisions:
            t = statistics.median(times[prec])
            rate = 6 * n_params * points / t / 1e9
            print(f"{points:>8} | {prec:>9} | {t * 1e3:>9.1f} | {min(times[prec]) * 1e3:>7.1f} | "
                  f"{base / t:>6.2f}x | {rate:>11.0f} | {100 * rate / peak[prec]:>8.0f}%")
    print(f"\nstep: median (and min) of {args.repeats} runs after {args.warmup} warm-up runs, "
          "precisions interleaved; speedup and GFLOP/s from the medians; matmul: best of "
          f"{args.repeats}")


if __name__ == "__main__":
    main(tyro.cli(Args))
