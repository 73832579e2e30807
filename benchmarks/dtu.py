"""Reconstruction quality and time on the DTU scans in ../shared/data (issue 3).

    python benchmarks/dtu.py [--scans 65 24 37 lego] [--presets default fast] [--iterations N]
                             [--methods mesh nerf] [--nerf-presets default] [--nerf-set K=V ...]
                             [--set KEY=VALUE ...]   # e.g. shader.encoding=gaussian
                             [--pixel-offset 0.375]  # the folders' pixel convention (see below)

``lego`` is ``../shared/data/nerf_synthetic_lego_400`` (100 views, 400x400, its alpha the
mask; no pixel offset). Every 8th view held out; 400x300 images (DTU); prints held-out mask
IoU, PSNR and SSIM inside the true mask, the wall time of the whole run (loading, training, polish, scoring), iterations per
second of it and the final face count per scan and preset. Each run is ``studio.recipe.fit_run``,
what a ``studio batch`` task runs. ``--methods mesh nerf`` adds the volumetric baseline
(``studio.nerf``) on the same split with the same scoring code (rows ``nerf``, ``nerf-fast``).
Goals: IoU >= 0.97 and PSNR >= 25 dB (default preset); 2000 iterations <= 10 min on 2 cores;
`fast` within 0.01 IoU of `default` in a third of the time.
"""

from __future__ import annotations

import common  # noqa: I001  (first: the repository root on sys.path)
import studio

# spinning OpenMP threads when the machine is idle, as `python -m studio reconstruct` does
WAIT_POLICY = studio.spin_if_idle()

import tempfile
from pathlib import Path

from common import DATA
# The 400x300 folders were resized from 1600x1200 originals with PIL's centre-aligned filters
# while world_mat was only multiplied by s = 1/4 (the data README), so the centre of the top-left
# pixel lies at 0.5 - 0.5 s = 0.375 in the cameras' pixel coordinates (checked: the 400 px
# images equal a PIL Lanczos resize of the 800 px ones to 55 dB). Scan 65, default preset with
# the L1 polish: IoU 0.9907 uncorrected, 0.9908 and 0.9912 in two corrected runs; their PSNR
# (24.97 vs 24.68 and 25.14) differed by less than two seeds do (~0.5 dB).
PIXEL_OFFSET = 0.5 - 0.5 * 400 / 1600


def run(scan: str, preset_name: str, iterations: int | None, holdout: int, out: Path | None,
        assignments: list[str] | None = None, pixel_offset: float = PIXEL_OFFSET, method: str = "mesh") -> dict:
    """One scan with ``studio.recipe.fit_run``, the function a batch task runs (reconstruct into a
    run folder, then ``evaluate``): the same code path and scoring as ``studio batch``."""
    from studio.recipe import RunSpec, build_config, build_nerf_config, fit_run

    try:
        (build_nerf_config if method == "nerf" else build_config)(preset_name, iterations, assignments or [])
    except ValueError as e:
        raise SystemExit(str(e)) from None
    data, label = (DATA / "nerf_synthetic_lego_400", scan) if scan == "lego" else (DATA / f"dtu_scan{scan}_400", f"scan{scan}")
    if scan == "lego":
        pixel_offset = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        name = f"{label}_{preset_name}" if method == "mesh" else f"{label}_nerf_{preset_name}"
        folder = (out if out is not None else Path(tmp)) / name
        spec = RunSpec(name, str(data), str(folder), preset_name, iterations,
                       tuple(assignments or ()), holdout=holdout, pixel_offset=pixel_offset, checkpoint_seconds=0.0,
                       method=method)
        res = fit_run(spec)
    res.update(scan=scan, preset=preset_name, method=method, its=res["iterations"] / res["seconds"])
    return res


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--scans", nargs="+", default=["65", "24", "37"])
    ap.add_argument("--presets", nargs="+", default=["default"])
    ap.add_argument("--methods", nargs="+", default=["mesh"], choices=["mesh", "nerf"],
                    help="mesh: the --presets of the mesh method; nerf: also the volumetric baseline's --nerf-presets")
    ap.add_argument("--nerf-presets", nargs="+", default=["default"], help="presets of studio.nerf (with --methods nerf)")
    ap.add_argument("--nerf-set", nargs="+", default=[], metavar="KEY=VALUE", help="override config fields of every NeRF run")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--holdout", type=int, default=8)
    ap.add_argument("--out", type=Path, default=None, help="also save each run folder here")
    ap.add_argument("--pixel-offset", type=float, default=PIXEL_OFFSET,
                    help=f"centre of the top-left pixel in the cameras' pixel coordinates (default {PIXEL_OFFSET}, see above; 0: as stored)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="override settings of every preset, e.g. shader.encoding=gaussian optim.precision=fp32")
    args = ap.parse_args()
    if not DATA.exists():
        print(f"skipped: {DATA} not found")
        return
    machine = common.machine()
    print(f"{common.machine_text(machine)}, pixel offset {args.pixel_offset}")
    print("IoU: the rendered silhouettes (a NeRF's opacity > 1/2); meshIoU: a NeRF's mesh.ply; fit s: load, train, write"
          " the run folder (the reconstruct command); time s: with the scoring; it/s: iterations / time s")
    print(f"{'scan':>5} {'preset':>16} {'IoU':>7} {'meshIoU':>7} {'PSNR':>7} {'SSIM':>6} {'fit s':>7} {'time s':>8} {'it/s':>6} {'faces':>8}")
    rows = []
    for scan in args.scans:
        if not (DATA / ("nerf_synthetic_lego_400" if scan == "lego" else f"dtu_scan{scan}_400")).exists():
            print(f"{scan:>5}: skipped (not in {DATA})")
            continue
        jobs = [("mesh", p) for p in args.presets] if "mesh" in args.methods else []
        jobs += [("nerf", p) for p in args.nerf_presets] if "nerf" in args.methods else []
        for method, p in jobs:
            r = run(scan, p, args.iterations, args.holdout, args.out, args.nerf_set if method == "nerf" else args.set,
                    args.pixel_offset, method)
            rows.append(r)
            label = p if method == "mesh" else "nerf" + ("" if p == "default" else f"-{p}")
            print(
                f"{scan:>5} {label:>16} {r['iou']:>7.4f} {r.get('mesh_iou', r['iou']):>7.4f} {r['psnr']:>7.2f} {r['ssim']:>6.3f} "
                f"{r['fit_seconds']:>7.1f} {r['seconds']:>8.1f} "
                f"{r['its']:>6.2f} {r['faces']:>8d}",
                flush=True,
            )
    summary = []
    for r in rows:
        label = r["preset"] if r["method"] == "mesh" else "nerf " + r["preset"]
        what = f"{'lego' if r['scan'] == 'lego' else 'dtu_scan' + r['scan']}_400, {label}, held-out IoU / PSNR / SSIM in mask (`fit_run`)"
        goal = ">= 0.97 / >= 25 dB" if r["scan"] == "65" and r["method"] == "mesh" and r["preset"] == "default" else ""
        summary.append(common.case(what, f"{r['iou']:.4f} / {r['psnr']:.2f} dB / {r['ssim']:.3f}, {r['seconds']:.0f} s", goal))
    common.write_result("dtu", rows, machine, summary, args=args)


if __name__ == "__main__":
    main()
