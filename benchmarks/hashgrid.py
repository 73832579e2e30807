"""The hash encoding's blocks: nested interpolations against weighted corner sums, in one process.

    python benchmarks/hashgrid.py [--points 60000] [--repeats 15]

Times, on the NeRF's default grid (16 levels, 2 features, 2^18 entries, 16..512 cells), what
every NeRF iteration computes per sample without autograd:

- the encoding (``hash_encode``: the marching's density lookups), and
- the field's density normal (``RadianceField.density_and_normal``: the encoding's Jacobian
  pushed through the density MLP),

each once with the code of the package (``studio.nerf.hashgrid``: trilinear interpolation as
nested linear interpolations whose differences are the derivatives; the normal by one
reverse-mode pass of the MLP per block of points) and once with the formulation it replaced
(below: the 8 corner weights and their 24 derivative products, and the [3, P, L*F] Jacobian
pushed forward through every layer), alternating the two every repeat so that a drifting machine
moves both alike. Both are checked to agree first. Prints the medians, their ratio, and what
it ran on.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the package, not benchmarks/studio.py

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from torch import nn  # noqa: E402

from studio.nerf.config import NerfConfig  # noqa: E402
from studio.nerf.field import RadianceField, trunc_exp  # noqa: E402
from studio.nerf.hashgrid import CHUNK, GridLayout, _corners, _gather, hash_encode  # noqa: E402
from studio.precision import cpu_description  # noqa: E402


# ------------------------------------------------------------------ the replaced formulation
def _weight_derivatives(frac: torch.Tensor, layout: GridLayout) -> torch.Tensor:
    """[3, L, 8, P] d w_c / d x_k: the weight of axis k replaced by its derivative."""
    L, P = layout.levels, frac.shape[-1]
    res = torch.tensor(layout.resolutions, dtype=frac.dtype)[:, None, None]
    wt = torch.stack([1 - frac, frac], 2)
    dt = torch.stack([-torch.ones_like(frac), torch.ones_like(frac)], 2)
    dwx = wt[:, 2, :, None, None] * wt[:, 1, None, :, None] * dt[:, 0, None, None, :]
    dwy = wt[:, 2, :, None, None] * dt[:, 1, None, :, None] * wt[:, 0, None, None, :]
    dwz = dt[:, 2, :, None, None] * wt[:, 1, None, :, None] * wt[:, 0, None, None, :]
    return torch.stack([dwx, dwy, dwz]).reshape(3, L, 8, P) * res


@torch.no_grad()
def encode_weighted(x: torch.Tensor, table: torch.Tensor, layout: GridLayout) -> torch.Tensor:
    E = layout.out_features
    out = x.new_empty(len(x), E)
    for s in range(0, len(x), CHUNK):
        idx, w, _ = _corners(x[s : s + CHUNK], layout)
        g = torch.view_as_complex(_gather(table, idx.reshape(-1)).view(*idx.shape, 2))
        out[s : s + CHUNK] = torch.view_as_real((g * w).sum(1)).transpose(0, 1).reshape(-1, E)
    return out


@torch.no_grad()
def jacobian_weighted(x: torch.Tensor, table: torch.Tensor, layout: GridLayout) -> tuple[torch.Tensor, torch.Tensor]:
    P, E = x.shape[0], layout.out_features
    enc_t, jac_t = x.new_empty(P, E), x.new_empty(3, P, E)
    for s in range(0, P, CHUNK):
        idx, w, frac = _corners(x[s : s + CHUNK], layout)
        dw = _weight_derivatives(frac, layout)
        g = _gather(table, idx.reshape(-1)).view(*idx.shape, -1)
        enc_t[s : s + CHUNK] = (g * w[..., None]).sum(1).transpose(0, 1).reshape(-1, E)
        jac_t[:, s : s + CHUNK] = (g[None] * dw[..., None]).sum(2).transpose(1, 2).reshape(3, -1, E)
    return enc_t, jac_t


@torch.no_grad()
def normal_forward_mode(field: RadianceField, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    enc, jac = jacobian_weighted(field._unit(x), field.encoding.table, field.encoding.layout)
    jac = jac * 0.5
    h = enc
    for m in field.density_net:
        if isinstance(m, nn.Linear):
            h, jac = m(h), jac @ m.weight.t()
        else:
            on = (h > 0).to(h.dtype)
            h, jac = h * on, jac * on
    normal = -torch.nn.functional.normalize(jac[:, :, 0].t(), dim=-1)
    return trunc_exp(h[:, 0] + field._bias), h[:, 1:], normal


# ------------------------------------------------------------------ timing
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=60000, help="samples per call (a NeRF iteration keeps ~50-150k)")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    print(cpu_description(), f"| wait policy {WAIT_POLICY}")
    torch.manual_seed(0)
    cfg = NerfConfig()
    field = RadianceField(cfg.grid, cfg.field)
    torch.nn.init.normal_(field.encoding.table, std=0.1)
    layout, table = field.encoding.layout, field.encoding.table.detach()
    x = torch.rand(args.points, 3) * 1.8 - 0.9  # normalized space
    u = field._unit(x)
    with torch.no_grad():
        torch.testing.assert_close(hash_encode(u, table, layout), encode_weighted(u, table, layout), rtol=1e-5, atol=1e-6)
        new, old = field.density_and_normal(x), normal_forward_mode(field, x)
        torch.testing.assert_close(new[:2], old[:2], rtol=1e-4, atol=1e-5)
        agree = ((new[2] - old[2]).norm(dim=-1) < 1e-3).float().mean().item()
    cases = [
        ("encoding (marching lookups)", lambda: hash_encode(u, table, layout), lambda: encode_weighted(u, table, layout)),
        ("density + normal", lambda: field.density_and_normal(x), lambda: normal_forward_mode(field, x)),
    ]
    times: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name, _, _ in cases}
    with torch.no_grad():
        for _ in range(args.repeats):
            for name, f_new, f_old in cases:
                for fn, acc in ((f_old, times[name][0]), (f_new, times[name][1])):
                    t = time.perf_counter()
                    fn()
                    acc.append(time.perf_counter() - t)
    print(f"{args.points} points, {layout.levels} levels x 2^{layout.log2_table_size}, medians of {args.repeats}; "
          f"normals agreeing within 1e-3: {agree:.4f}")
    print(f"| {'':30s} | {'weighted corners':>16s} | {'nested lerps':>12s} | ratio |")
    print(f"|{'-' * 32}|{'-' * 18}|{'-' * 14}|-------|")
    for name, _, _ in cases:
        a, b = (statistics.median(v) * 1e3 for v in times[name])
        print(f"| {name:30s} | {a:13.1f} ms | {b:9.1f} ms | {a / b:5.2f} |")


if __name__ == "__main__":
    main()
