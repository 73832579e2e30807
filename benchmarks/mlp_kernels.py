"""Can the shading MLP get within 2x of this machine's matmul throughput? Candidates side by side (issue 8).

    python benchmarks/mlp_kernels.py [--points 8192 16384] [--compile]

One training step of the NDS shader (forward, backward to weights and inputs, the session's
fused Adam), bf16 on CPU, in three ways, each against a 2048^2 bf16 matmul measured in the
same run (GFLOP/s counted as 6 x parameters x points, as ``benchmarks/pipeline.py`` does):

- ``session``: what the session runs (``studio.nds.shader.shade``, autocast, chunks of 16k).
- ``onednn-fused``: a hand-written autograd Function per MLP whose forward is oneDNN's fused
  linear+bias+ReLU (``torch.ops.mkldnn._linear_pointwise``, one pass instead of three) and whose
  backward is threshold_backward, the two GEMMs and the bias sum, nothing else.
- ``inductor`` (``--compile``): ``torch.compile(mode="max-autotune")``, inductor's C++ GEMM
  templates with fused epilogues (compiles per point count, ~15 s each).

Also the GEMMs of one 256x256 layer at the given point count, in the layouts a backward pass
can use: the weight gradient ``G^T X`` (a long reduction over the points) is the slow one.

Measured 2026-12-16 on this 2-core machine (`--compile`; 2048^2 bf16 matmul 1968 GFLOP/s):

| points | session | onednn-fused | inductor max-autotune |
|---|---|---|---|
| 8192 | 26.8 ms, 3.35x of matmul | 25.0 ms, 3.12x (1.07x faster) | 27.1 ms, 3.38x |
| 16384 | 65.2 ms, 4.07x | 56.3 ms, 3.51x (1.16x) | 46.2 ms, 2.88x (1.41x) |

A second run without ``--compile`` (matmul 2005): session 37.5 / 66.8 ms, onednn-fused 31.0 /
69.7 ms (1.21x / 0.96x); the run-to-run spread on this machine is ~20%, so compare within a run.

One 256x256 layer at 8192 points (first run): forward ``X W^T`` 2524 GFLOP/s (with the bias: 2098; fused
linear+ReLU 2124), input gradient ``G W`` 1721, weight gradient ``G^T X`` 793 (with ``G^T`` made
contiguous first 1091, but the copy costs more than it saves; second run: 2302, 2431, 1067,
1529; feature-major activations [256, P]: forward 1573, input gradient 1226, weight gradient
1306, i.e. worse overall); ReLU forward 363 us, its backward
312 us, the bias-gradient sum 180 us per [8192, 256] bf16 tensor, i.e. each about half of a
forward GEMM. Per 256x256 layer, the three GEMMs at these rates take 1.52x (first run) / 1.21x
(second) of the time a 2048^2 matmul needs for the same FLOPs, and with the ReLU backward and the
bias sum, which PyTorch offers no way to fold into a GEMM, 1.82x / 1.55x, before the narrower
head layers, the encoding, casts and Adam: within 2x needs a hand-written fused MLP kernel (tiny-cuda-nn style), not a PyTorch
composition. Neither variant is used by the session: 0-21% on the MLP is 0-11% of a DTU
iteration, for a private oneDNN op; inductor recompiles per point count (~15 s each).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()

import argparse  # noqa: E402

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from pipeline import median_time  # noqa: E402  (benchmarks/pipeline.py, this script's folder)
from studio.nds.session import _adam  # noqa: E402
from studio.nds.shader import NeuralShader, bf16_supported, shade  # noqa: E402

BF16 = torch.bfloat16


class FusedReluMLP(torch.autograd.Function):
    """Linear layers (bf16 weights/biases as ``params`` = W0, b0, W1, b1, ...), ReLU after every
    layer but the last (and after the last too with ``last_relu``); forward by oneDNN's fused
    linear+ReLU, backward written out by hand."""

    @staticmethod
    def forward(ctx, last_relu: bool, x: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        lin = torch.ops.mkldnn._linear_pointwise
        n = len(params) // 2
        acts = [x]
        for i in range(n):
            relu = i < n - 1 or last_relu
            acts.append(lin(acts[-1], params[2 * i], params[2 * i + 1], "relu" if relu else "none", [None], ""))
        ctx.last_relu, ctx.n = last_relu, n
        ctx.save_for_backward(*acts, *params[0::2])
        return acts[-1]

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        n, saved = ctx.n, ctx.saved_tensors
        acts, weights = saved[: n + 1], saved[n + 1:]
        grads: list[torch.Tensor | None] = [None] * (2 * n)
        g = g.contiguous()
        for i in reversed(range(n)):
            if i < n - 1 or ctx.last_relu:
                g = torch.ops.aten.threshold_backward(g, acts[i + 1], 0)
            grads[2 * i] = g.t() @ acts[i]
            grads[2 * i + 1] = g.sum(0)
            if i > 0 or ctx.needs_input_grad[1]:
                g = g @ weights[i]
        return (None, g if ctx.needs_input_grad[1] else None, *grads)


def _fused_seq(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    lins = [m for m in seq if isinstance(m, nn.Linear)]
    params = [t for m in lins for t in (m.weight.to(BF16), m.bias.to(BF16))]
    y = FusedReluMLP.apply(isinstance(seq[-1], nn.ReLU), x.to(BF16), *params)
    return seq[-1](y) if not isinstance(seq[-1], (nn.Linear, nn.ReLU)) else y


def fused_shade(sh: NeuralShader, x: torch.Tensor, n: torch.Tensor, v: torch.Tensor, chunk: int = 16384) -> torch.Tensor:
    outs = []
    for s in range(0, x.shape[0], chunk):
        h = _fused_seq(sh.positional, sh.encoding(x[s : s + chunk]))
        outs.append(_fused_seq(sh.head, torch.cat([h, n[s : s + chunk].to(BF16), v[s : s + chunk].to(BF16)], -1)).float())
    return outs[0] if len(outs) == 1 else torch.cat(outs)


def layer_gemms(P: int) -> list[tuple[str, float]]:
    W = torch.randn(256, 256).to(BF16)
    b = torch.randn(256).to(BF16)
    X, G = torch.randn(P, 256).to(BF16), torch.randn(P, 256).to(BF16)
    Gt, Xt = G.t().contiguous(), X.t().contiguous()
    fl = 2 * P * 256 * 256
    rows = [
        ("forward X W^T", median_time(lambda: X @ W.t())),
        ("forward X W^T + b (addmm)", median_time(lambda: torch.addmm(b, X, W.t()))),
        ("forward fused linear+ReLU (oneDNN)", median_time(lambda: torch.ops.mkldnn._linear_pointwise(X, W, b, "relu", [None], ""))),
        ("input gradient G W", median_time(lambda: G @ W)),
        ("weight gradient G^T X", median_time(lambda: G.t() @ X)),
        ("weight gradient, G^T contiguous", median_time(lambda: Gt @ X)),
        # feature-major activations ([256, P]): the other layout a hand-written MLP could keep
        ("feature-major forward W X^T", median_time(lambda: W @ Xt)),
        ("feature-major input gradient W^T G^T", median_time(lambda: W.t() @ Gt)),
        ("feature-major weight gradient G^T X", median_time(lambda: Gt @ Xt.t())),
    ]
    out = [(name, fl / t / 1e9) for name, t in rows]
    out += [("ReLU forward (us)", median_time(lambda: torch.relu(X)) * 1e6),
            ("ReLU backward (us)", median_time(lambda: torch.ops.aten.threshold_backward(G, X, 0)) * 1e6),
            ("bias gradient sum (us)", median_time(lambda: G.sum(0)) * 1e6)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", nargs="+", type=int, default=[8192, 16384])
    ap.add_argument("--compile", action="store_true", help="also time torch.compile(mode='max-autotune') (slow to compile)")
    args = ap.parse_args()
    from studio.precision import cpu_description, resolve_precision

    print(f"machine: {cpu_description()}; 'auto' would choose: {resolve_precision('auto')} (this script times bf16 regardless)")
    if not bf16_supported("cpu") or not hasattr(torch.ops.mkldnn, "_linear_pointwise"):
        print("skipped: needs bf16 autocast and oneDNN's fused linear on this CPU")
        return
    torch.manual_seed(0)
    a, b = torch.randn(2048, 2048).to(BF16), torch.randn(2048, 2048).to(BF16)
    mm = 2 * 2048**3 / median_time(lambda: a @ b) / 1e9
    print(f"bf16 2048^2 matmul: {mm:.0f} GFLOP/s\n")
    print(f"{'points':>7} {'variant':>14} {'ms/step':>8} {'GFLOP/s':>8} {'matmul/MLP':>10} {'vs session':>10}")
    for P in args.points:
        sh = NeuralShader()
        n_params = sum(p.numel() for p in sh.parameters())
        opt = _adam(sh.parameters(), 1e-3)
        x = (torch.rand(P, 3) * 2 - 1).requires_grad_()  # positions get gradients in training
        nrm = torch.nn.functional.normalize(torch.randn(P, 3), dim=-1).requires_grad_()
        vd = torch.nn.functional.normalize(torch.randn(P, 3), dim=-1)

        def autocast_fwd(x, n, v):
            with torch.autocast("cpu", dtype=BF16):
                return sh(x, n, v).float()

        variants = {"session": lambda: shade(sh, x, nrm, vd, "bf16"), "onednn-fused": lambda: fused_shade(sh, x, nrm, vd)}
        if args.compile:
            compiled = torch.compile(autocast_fwd, mode="max-autotune", dynamic=False)
            variants["eager-autocast"] = lambda: autocast_fwd(x, nrm, vd)
            variants["inductor"] = lambda: compiled(x, nrm, vd)
        # the variants must agree before their speed means anything
        ref = shade(sh, x, nrm, vd, "fp32").detach()
        for name, fn in variants.items():
            err = float((fn().detach() - ref).abs().max())
            if err > 0.05:
                raise SystemExit(f"{name}: output differs from the fp32 shader by {err:.3f}")
        base = None
        for name, fn in variants.items():
            def step(fn=fn):
                opt.zero_grad(set_to_none=True)
                fn().mean().backward()
                opt.step()
            t = median_time(step)
            base = base or t
            gf = 6 * n_params * P / t / 1e9
            print(f"{P:>7} {name:>14} {t * 1e3:>8.1f} {gf:>8.0f} {mm / gf:>10.2f} {base / t:>9.2f}x", flush=True)
    print(f"\none 256x256 layer at {args.points[0]} points (GFLOP/s unless marked):")
    for name, val in layer_gemms(args.points[0]):
        print(f"  {name:<36} {val:>8.0f}")


if __name__ == "__main__":
    main()
