"""Is the held-out PSNR limited by the shader's capacity, or by what unseen views demand? (issue 3)

    python benchmarks/dtu.py --scans 37 --out /tmp/dtu          # a finished run with session.pt
    python benchmarks/shader_capacity.py /tmp/dtu/scan37_default [more run folders] [--steps 1000]

For each run folder (written by ``benchmarks/dtu.py --out`` or ``python -m studio reconstruct``,
with its ``session.pt`` and the dataset it names), on the run's frozen final mesh:

1. *detail reference*: PSNR inside the true mask of each held-out photo against itself blurred by
   a 3x3 and a 5x5 box filter: what a renderer scores that is right everywhere but one or two
   pixels soft. A held-out PSNR above it needs pixel-exact texture on views never trained on.
2. the run's own shader: PSNR on the training views (200k random G-buffer samples) and on the
   held-out views (rendered as ``evaluate`` does).
3. a far larger shader fitted to the same training samples: the run's shader with a
   multi-resolution hash-grid texture (Mueller et al. 2022: ``--levels`` grids from 16^3 to
   ``--max-res``^3, 2 features each, 2^``--log2-table`` entries per level; its features join the
   positional encoding through zero-initialized weights, so it starts as the run's shader),
   L2 loss, ``--steps`` Adam steps of 16k samples (cosine decay), bf16 as in training.

If (3) raises the training PSNR but not the held-out one, the shader's capacity is not what
holds the held-out score down: the texture it learns does not land on the same pixels in
unseen views (geometry or calibration off by a pixel or so), and view-dependent effects the
training views do not cover remain.

Measured 2026-12-16 (2 cores; L2-polished default runs of ``benchmarks/dtu.py --out``; one run
each; defaults above):

| scan | blur 3x3 | blur 5x5 | own shader: train / held-out PSNR, SSIM | + hash grid: train / held-out PSNR, SSIM | time |
|---|---|---|---|---|---|
| 65 | 29.11-30.62 | 24.70-26.65 | 27.42 / 25.66, 0.897 | 32.34 / 25.74, 0.897 | 326 s |
| 24 | 24.72-27.07 | 21.79-24.20 | 21.29 / 19.79, 0.559 | 23.47 / 19.84, 0.569 | 324 s |
| 37 | 24.07-24.97 | 20.47-21.58 | 20.70 / 17.19, 0.491 | 23.62 / 17.07, 0.563 | 327 s |

Share of the run's held-out squared error in pixels off by more than 0.3: scan 65 18% (in 0.3%
of the pixels), 24 46% (2.6%), 37 51% (4.6%). The grid fits the training views 2-5 dB better
and the held-out views within 0.1 dB of the run's own shader on all three.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
from torch import Tensor  # noqa: E402

from studio.data import load_dataset  # noqa: E402
from studio.evaluation import scored_views  # noqa: E402
from studio.metrics import psnr  # noqa: E402
from studio.nds.polish import cosine_lr, gbuffer_samples  # noqa: E402
from studio.nds.config import config_from_dict  # noqa: E402
from studio.nds.session import ReconstructionSession
from studio.nds.shader import NeuralShader, shade  # noqa: E402


class HashGrid(nn.Module):
    """Multi-resolution hash-grid features of points in [-1, 1]^3: [P, 3] -> [P, levels * 2].

    Trilinear interpolation of the 8 grid corners per level; levels whose (res + 1)^3 corners
    fit the table are indexed densely, finer ones by the spatial hash of Instant-NGP."""

    PRIMES = (1, 2654435761, 805459861)

    def __init__(self, levels: int = 16, log2_table: int = 19, min_res: int = 16, max_res: int = 1024, features: int = 2):
        super().__init__()
        self.levels, self.features, self.table_size = levels, features, 2**log2_table
        growth = math.exp((math.log(max_res) - math.log(min_res)) / max(levels - 1, 1))
        self.register_buffer("res", torch.tensor([int(min_res * growth**i) for i in range(levels)]))
        self.register_buffer("corners", torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)]))
        self.table = nn.Parameter(torch.empty(levels * self.table_size, features).uniform_(-1e-4, 1e-4))
        self.out_features = levels * features

    def forward(self, x: Tensor) -> Tensor:  # [P, 3] -> [P, levels * features]
        P = x.shape[0]
        u = (x.float().clamp(-1, 1) + 1)[:, None, :] * (0.5 * self.res)[None, :, None]  # [P, L, 3]
        i0 = u.floor().long()
        frac = u - i0
        c = i0[:, :, None, :] + self.corners  # [P, L, 8, 3]
        r1 = (self.res + 1)[None, :, None]
        dense = c[..., 0] + r1 * (c[..., 1] + r1 * c[..., 2])
        hashed = (c[..., 0] * self.PRIMES[0] ^ c[..., 1] * self.PRIMES[1] ^ c[..., 2] * self.PRIMES[2]) & (self.table_size - 1)
        idx = torch.where((r1**3 <= self.table_size), dense, hashed)
        idx = idx + (torch.arange(self.levels, device=x.device) * self.table_size)[None, :, None]
        w = torch.where(self.corners.bool()[None, None], frac[:, :, None, :], 1 - frac[:, :, None, :]).prod(-1)  # [P, L, 8]
        feats = self.table[idx.reshape(-1)].reshape(P, self.levels, 8, self.features)
        return (feats * w[..., None]).sum(2).reshape(P, -1)


class GridShader(nn.Module):
    """``base`` (a ReLU NeuralShader without light input) with hash-grid features appended to its
    position encoding; the new input weights start at zero, so it starts as ``base``."""

    def __init__(self, base: NeuralShader, grid: HashGrid):
        super().__init__()
        if base.config.light_input or base.config.activation != "relu":
            raise SystemExit("shader_capacity.py handles ReLU shaders without light input (the DTU runs)")
        self.config = base.config
        self.encoding, self.grid, self.head = base.encoding, grid, base.head
        first = base.positional[0]
        self.first = nn.Linear(first.in_features + grid.out_features, first.out_features)
        with torch.no_grad():
            self.first.weight.zero_()
            self.first.weight[:, : first.in_features] = first.weight
            self.first.bias.copy_(first.bias)
        self.rest = base.positional[1:]

    def forward(self, position: Tensor, normal: Tensor, view_dir: Tensor, light_dir: Tensor | None = None) -> Tensor:
        enc = torch.cat([self.encoding(position), self.grid(position).to(position.dtype)], -1)
        h = self.rest(self.first(enc))
        return self.head(torch.cat([h, normal.to(h.dtype), view_dir.to(h.dtype)], -1))


def box_blur(img: Tensor, k: int) -> Tensor:  # [H, W, 3] -> [H, W, 3], mean over the k x k window inside the image
    x = img.permute(2, 0, 1)[None]
    return torch.nn.functional.avg_pool2d(x, k, stride=1, padding=k // 2, count_include_pad=False)[0].permute(1, 2, 0)


def heldout_scores(session: ReconstructionSession, shader: nn.Module, ho, gross: float = 0.3) -> dict:
    """Mean held-out PSNR and SSIM inside the true mask, and which share of the pooled squared
    error sits in pixels off by more than ``gross`` (RMS over the channels), and how many those are."""
    snap = session.snapshot()
    snap.shader = shader.eval()
    per, se_all = [], []
    for i, (pred, view_scores) in enumerate(scored_views(snap, ho)):
        per.append(view_scores)
        se_all.append(((pred["image"] - ho.images[i].numpy()) ** 2).mean(-1)[ho.masks[i].numpy() > 0.5])
    shader.train()
    se = np.concatenate(se_all)
    big = se > gross**2
    out = {k: float(np.mean([p[k] for p in per])) for k in ("psnr", "ssim")}
    out.update(gross_share=float(se[big].sum() / max(se.sum(), 1e-12)), gross_pixels=float(big.mean()))
    return out


@torch.no_grad()
def train_psnr(shader: nn.Module, S: dict, idx: Tensor, precision: str) -> float:
    rgb = shade(shader, S["position"][idx], S["normal"][idx], S["view_dir"][idx], precision)
    return float(-10 * torch.log10(((rgb - S["color"][idx]) ** 2).mean()))


def fit(shader: GridShader, S: dict, steps: int, precision: str, g: torch.Generator, lr: float = 1e-3, lr_grid: float = 3e-2,
        batch: int = 16384) -> float:
    grid_params = list(shader.grid.parameters())
    ids = {id(p) for p in grid_params}
    groups = [{"params": [p for p in shader.parameters() if id(p) not in ids], "lr": lr, "initial": lr},
              {"params": grid_params, "lr": lr_grid, "initial": lr_grid, "eps": 1e-15}]
    opt = torch.optim.Adam(groups, betas=(0.9, 0.99))
    N = S["position"].shape[0]
    t0 = time.perf_counter()
    for k in range(steps):
        for group in opt.param_groups:
            group["lr"] = cosine_lr(group["initial"], k, steps)
        idx = torch.randint(N, (min(batch, N),), generator=g)
        opt.zero_grad(set_to_none=True)
        rgb = shade(shader, S["position"][idx], S["normal"][idx], S["view_dir"][idx], precision)
        ((rgb - S["color"][idx]) ** 2).mean().backward()
        opt.step()
        if (k + 1) % max(1, steps // 5) == 0:
            print(f"    step {k + 1}/{steps}, {time.perf_counter() - t0:.0f} s", flush=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders with session.pt and config.json")
    ap.add_argument("--steps", type=int, default=1000, help="hash-grid shader steps (0: only the reference and the run's shader)")
    ap.add_argument("--levels", type=int, default=16)
    ap.add_argument("--log2-table", type=int, default=19)
    ap.add_argument("--max-res", type=int, default=1024)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, OMP_WAIT_POLICY={WAIT_POLICY}")
    rows = []
    for root in args.runs:
        cfg_path, state_path = root / "config.json", root / "session.pt"
        for p in (cfg_path, state_path):
            if not p.exists():
                raise SystemExit(f"{p}: missing (is {root} a run folder of benchmarks/dtu.py --out or python -m studio reconstruct?)")
        info = json.loads(cfg_path.read_text())
        run = info.get("run", {})
        if not run.get("data") or not Path(run["data"]).exists():
            print(f"{root}: skipped, its dataset {run.get('data')!r} is not here")
            continue
        ds = load_dataset(Path(run["data"]), downscale=float(run.get("downscale") or 1.0), holdout=int(run.get("holdout") or 0),
                          pixel_offset=float(run.get("pixel_offset") or 0.0))
        ho = ds.heldout
        if ho is None or len(ho) == 0:
            raise SystemExit(f"{root}: the run held no views out (--holdout), nothing unseen to score")
        cfg = config_from_dict(info["recon"])
        cfg.polish.steps = 0
        session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
        session.load_state_dict(torch.load(state_path, weights_only=False))
        precision = session.precision  # what training chose ('auto' resolved for this machine)

        ref = {k: [] for k in (3, 5)}
        for i in range(len(ho)):
            img, m = ho.images[i], ho.masks[i].numpy() > 0.5
            for k in ref:
                ref[k].append(psnr(box_blur(img, k).numpy(), img.numpy(), m))
        g = torch.Generator().manual_seed(0)
        S = gbuffer_samples(session.vertices, session.faces, session.cameras, session.images, session.masks, session.near,
                            session.far, None, cfg.optim.cull_backfaces, 4_000_000, g)
        probe = torch.randint(S["position"].shape[0], (200_000,), generator=g)
        base = copy.deepcopy(session.shader)
        r = {"run": str(root), "blur3": ref[3], "blur5": ref[5], "train_psnr": train_psnr(base, S, probe, precision)}
        r.update({f"heldout_{k}": v for k, v in heldout_scores(session, base, ho).items()})
        if args.steps:
            print(f"{root}: {S['position'].shape[0]} training samples; fitting the hash-grid shader ({args.steps} steps)", flush=True)
            big = GridShader(copy.deepcopy(session.shader), HashGrid(args.levels, args.log2_table, 16, args.max_res))
            r["grid_seconds"] = fit(big, S, args.steps, precision, g)
            r["grid_train_psnr"] = train_psnr(big, S, probe, precision)
            r.update({f"grid_heldout_{k}": v for k, v in heldout_scores(session, big, ho).items()})
        rows.append(r)
        print(f"\n{root}")
        print(f"  detail reference, held-out photos vs themselves blurred: 3x3 {min(ref[3]):.2f}-{max(ref[3]):.2f} dB, "
              f"5x5 {min(ref[5]):.2f}-{max(ref[5]):.2f} dB")
        print(f"  {'shader':<34} {'train PSNR':>10} {'held-out PSNR':>13} {'held-out SSIM':>13}")
        own = "the run's own"
        print(f"  {own:<34} {r['train_psnr']:>10.2f} {r['heldout_psnr']:>13.2f} {r['heldout_ssim']:>13.3f}")
        if args.steps:
            name = f"+ hash grid ({args.levels}x2^{args.log2_table}, {r['grid_seconds']:.0f} s)"
            print(f"  {name:<34} {r['grid_train_psnr']:>10.2f} {r['grid_heldout_psnr']:>13.2f} {r['grid_heldout_ssim']:>13.3f}")
        print(f"  held-out squared error of the run's shader in pixels off by > 0.3: {100 * r['heldout_gross_share']:.0f}% "
              f"of it, in {100 * r['heldout_gross_pixels']:.1f}% of the pixels", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
