"""The DTU goal as a user meets it: the plain CLI command, timed, scored on the PNGs it renders.

    python benchmarks/dtu_cli.py [--scan 65] [--preset default] [--out DIR] [--set KEY=VALUE ...]

1. ``python -m studio reconstruct ../shared/data/dtu_scanNN_400 --out DIR --holdout 8
   --pixel-offset 0.375`` (default preset: all iterations and the shader polish, start-up and
   snapshots included), wall time of the whole process;
2. ``python -m studio render DIR --data DATA --mode shaded`` and ``--mode mask`` (every camera,
   as PNG files);
3. the held-out views' PNGs scored here against the photos and masks, with scikit-image's PSNR
   on the pixels inside the true mask and mask IoU of the rendered silhouette (independent of
   the studio's own metrics code).

Goals (issue 19, 2 cores, AVX2 and AMX machines alike): <= 600 s, IoU >= 0.97, PSNR >= 25 dB.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import common
from common import DATA, ROOT


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--scan", default="65")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE")
    ap.add_argument("--skip-run", action="store_true", help="score an existing --out run folder only")
    args = ap.parse_args()
    data = DATA / f"dtu_scan{args.scan}_400"
    if not data.exists():
        print(f"skipped: {data} not found")
        return
    tmp = tempfile.TemporaryDirectory()
    out = args.out or Path(tmp.name) / "run"
    machine = common.machine()  # from a child: torch stays unloaded here until the run is timed
    print(common.machine_text(machine), flush=True)
    cmd = [sys.executable, "-m", "studio", "reconstruct", str(data), "--out", str(out), "--holdout", "8",
           "--pixel-offset", "0.375", "--preset", args.preset] + (["--set", *args.set] if args.set else [])
    wall = float("nan")
    if not args.skip_run:
        print(" ".join(cmd), flush=True)
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode:
            raise SystemExit(p.stderr[-3000:])
        print(p.stdout.splitlines()[0])
    for mode in ("shaded", "mask"):
        subprocess.run([sys.executable, "-m", "studio", "render", str(out), "--data", str(data), "--mode", mode,
                        "--out", str(out / f"render_{mode}")], cwd=ROOT, check=True, capture_output=True)

    import imageio.v3 as iio
    from skimage.metrics import peak_signal_noise_ratio

    from studio.data import load_dataset

    ds = load_dataset(data, holdout=8, pixel_offset=0.375)
    ho = ds.heldout
    rows = []
    for i, name in enumerate(ho.names):
        photo = ho.images[i].numpy()
        true = ho.masks[i].numpy() > 0.5
        shaded = iio.imread(out / "render_shaded" / f"{name}.png")[..., :3].astype(np.float64) / 255
        mask = iio.imread(out / "render_mask" / f"{name}.png") > 127
        psnr = peak_signal_noise_ratio(photo[true].astype(np.float64), shaded[true], data_range=1.0)
        iou = (mask & true).sum() / (mask | true).sum()
        rows.append({"view": name, "iou": float(iou), "psnr": float(psnr)})
        print(f"  view {name}: IoU {iou:.4f}, PSNR in mask {psnr:.2f} dB")
    iou, psnr = float(np.mean([r["iou"] for r in rows])), float(np.mean([r["psnr"] for r in rows]))
    total = {"scan": args.scan, "preset": args.preset, "wall_s": wall, "iou": iou, "psnr": psnr}
    common.print_table([total], ["scan", "preset", "wall_s", "iou", "psnr"], ["scan", "preset", "wall s", "IoU", "PSNR in mask"], digits=4)
    print("goals: <= 600 s, IoU >= 0.97, PSNR >= 25 dB")
    default = args.preset == "default" and not args.set
    summary = [common.case(f"dtu_scan{args.scan}_400, whole `reconstruct` command (`--preset {args.preset}`"
                           + (f" `--set {' '.join(args.set)}`" if args.set else "") + "), wall",
                           f"{wall:.0f} s", "<= 600 s" if default else "")] * (not args.skip_run)
    summary += [common.case(f"dtu_scan{args.scan}_400 held-out mask IoU / PSNR in mask (PNGs)",
                            f"{iou:.4f} / {psnr:.2f} dB", ">= 0.97 / >= 25 dB" if default else "")]
    common.write_result("dtu_cli", [total, *rows], machine, summary, args=args)


if __name__ == "__main__":
    main()
