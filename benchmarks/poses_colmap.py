"""Cameras of real photos without their calibration, by ``studio poses`` (issue 34): COLMAP's path.

    python benchmarks/poses_colmap.py [--cases dtu65 dtu24 dtu37 lego] [--intrinsics calibrated refined]
                                      [--method sfm|auto] [--mapper incremental|global] [--no-mask-features] [--threads N]
                                      [--out runs/poses-colmap] [--json FILE]
                                      [--recon dtu65] [--recon-preset fast] [--recon-iterations N]

Each case is read from ``../shared/data`` (never copied: the input folder handed to ``studio
poses`` holds symbolic links to the images and masks): DTU scans 65, 24 and 37 at 400x300 (IDR
layout, ``pixel_offset=0.375``) and NeRF-synthetic lego at 400x400 (train split, 100 views). Their
cameras are withheld from the solver and used as the truth. ``studio poses`` (``--method auto``)
then decides (SfM or silhouettes) and its report gives, after the similarity alignment of
``studio.poses.evaluate_poses`` (the scoring of ``benchmarks/poses.py``), the rotation error
(degrees, geodesic), the camera-centre error in % of the mean camera distance to the object
centre (``pose_errors``) and in % of the camera spread (rms distance of the true centres from
their mean), on the views registered.

Intrinsics: ``calibrated`` gives the solver the calibration's K (extrinsics withheld, as
``views/*_k.txt`` would), ``refined`` gives nothing (a shared focal length refined by COLMAP, the
principal point at the image centre).

``--recon CASE``: reconstruct (``ReconstructionSession`` with ``--recon-preset``, holdout 8) from
the recovered cameras and from the calibrated ones, and report the held-out PSNR of both. Both
runs see the same views: where SfM left views out, the calibrated run is made from the views it
registered (an NDS-layout folder of links beside the recovered one, the calibration's cameras),
so that every 8th view is the same photo in both. ``--align`` scores both a second time after
the test-time pose optimization (``evaluate --align-poses``): each held-out camera fitted to its
photo through the frozen model, as methods that recover cameras are scored.

Goal (issue 34): <= 0.5 deg and <= 1 % against the calibration; held-out PSNR from the recovered
cameras within 0.5 dB of the calibrated run.
"""

from __future__ import annotations

import common  # noqa: I001  (first: the repository root on sys.path)

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # a shared machine: no spinning threads (torch loads later)

import dataclasses  # noqa: E402
import json
import time
from pathlib import Path

import numpy as np

from common import DATA

CASES = {  # name: (folder, pixel offset of the folder's calibration)
    "dtu65": ("dtu_scan65_400", 0.375),
    "dtu24": ("dtu_scan24_400", 0.375),
    "dtu37": ("dtu_scan37_400", 0.375),
    "lego": ("nerf_synthetic_lego_400", 0.0),
}
GOAL_DEG, GOAL_PCT = 0.5, 1.0


def prepare(case: str, out: Path):
    """(input folder of links, ImageSequence, truth Dataset) of a case, or None when absent."""
    from studio.data import load_dataset
    from studio.poses import load_views

    folder, offset = CASES[case]
    src = DATA / folder
    if not src.is_dir():
        return None
    inp = out / "inputs" / case
    inp.mkdir(parents=True, exist_ok=True)
    links = {"images": src / "image", "masks": src / "mask"} if case.startswith("dtu") else {"views": src / "train"}
    for name, target in links.items():
        link = inp / name
        if not link.is_symlink():
            link.symlink_to(target, target_is_directory=True)
    truth = load_dataset(src, pixel_offset=offset)
    seq = load_views(inp)
    if sorted(seq.names) != sorted(truth.names):
        raise SystemExit(f"{case}: the views of {inp} are not those of {src}")
    order = [truth.names.index(n) for n in seq.names]  # the truth in the order studio poses reads the views
    truth = truth.subset(order)
    cams = [{"name": n, "K": truth.cameras.K[i].tolist(), "R": truth.cameras.R[i].tolist(), "t": truth.cameras.t[i].tolist()}
            for i, n in enumerate(truth.names)]
    center = truth.bbox.double().mean(0).tolist()
    tfile = out / "inputs" / f"{case}_truth.json"
    tfile.write_text(json.dumps({"cameras": cams, "trajectory": {"center": center}, "source": str(src)}))
    seq = load_views(inp, tfile)
    return inp, seq, truth


def recover(case: str, intrinsics: str, seq, truth, args, out: Path) -> dict:
    from studio.poses import PosesConfig
    from studio.poses.colmap import SfMConfig

    sfm = SfMConfig(mapper=args.mapper, mask_features=not args.no_mask_features, threads=args.threads or -1)
    seq = dataclasses.replace(seq, K=truth.cameras.K.double().numpy() if intrinsics == "calibrated" else None)
    cfg = PosesConfig(seq.root, out=out, method=args.method, sfm=sfm, threads=args.threads, truth=Path(seq.truth.source))
    t0 = time.perf_counter()
    try:
        cfg.run(seq=seq)
    except ValueError as e:  # --method sfm: not accepted
        print(f"{case} / {intrinsics}: {e}", flush=True)
        return {"method": "rejected", "summary": str(e), "wall_seconds": time.perf_counter() - t0}
    rep = json.loads((out / "pose_report.json").read_text())
    rep["wall_seconds"] = time.perf_counter() - t0
    return rep


def spread_pct(rep: dict, truth_cams, kept: list[int]) -> float:
    """Mean camera-centre error in % of the spread of the true centres (rms distance from their mean)."""
    from studio.poses.rotations import centers

    C = centers(truth_cams.R.double().numpy()[kept], truth_cams.t.double().numpy()[kept])
    spread = float(np.sqrt(((C - C.mean(0)) ** 2).sum(1).mean()))
    e = rep["errors"]
    err = np.asarray(e["per_view_translation_pct"]) / 100 * e["mean_camera_distance"]
    return float(100 * err.mean() / spread)


def heldout_psnr(data: Path, args, pixel_offset: float, name: str) -> dict:
    """Held-out PSNR of a reconstruction of ``data`` (``studio.recipe.fit_run``, what a batch task
    and benchmarks/dtu.py run: preset ``args.recon_preset``, every 8th view held out), and with
    ``--align`` the aligned PSNR and the alignment's corrections."""
    from studio.recipe import RunSpec, fit_run

    spec = RunSpec(name, str(Path(data).resolve()), str((args.out / "recon" / name).resolve()), args.recon_preset,
                   args.recon_iterations, holdout=8, pixel_offset=pixel_offset, checkpoint_seconds=0.0,
                   align_poses=args.align)
    m = fit_run(spec)
    from studio.evaluation import cameras_refined

    config = json.loads((Path(spec.out) / "config.json").read_text())
    out = {"psnr": float(m["psnr"]), "seconds": float(m["seconds"]), "cameras_refined": cameras_refined(config)}
    if args.align:
        out |= {"psnr_aligned": float(m["psnr_aligned"]), "pose_alignment": m["pose_alignment"]}
    return out


def calibrated_views(recovered: Path, truth, out: Path) -> Path:
    """An NDS-layout folder of the views that ``recovered`` (``studio poses``' output) holds, with
    the calibration's cameras (K already in the pixel-centre convention) and box: links to the
    recovered folder's RGBA views, so that both runs see the same photos in the same order."""
    names = sorted(p.stem for p in (recovered / "views").glob("*.png"))
    vdir = out / "views"
    vdir.mkdir(parents=True, exist_ok=True)
    for n in names:
        i = truth.names.index(n)
        link = vdir / f"{n}.png"
        if not link.is_symlink():
            link.symlink_to((recovered / "views" / f"{n}.png").resolve())
        for key, arr in (("k", truth.cameras.K[i]), ("r", truth.cameras.R[i]), ("t", truth.cameras.t[i])):
            np.savetxt(vdir / f"{n}_{key}.txt", arr.double().numpy())
    np.savetxt(out / "bbox.txt", truth.bbox.double().numpy())
    return out


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--intrinsics", nargs="+", default=["calibrated", "refined"], choices=["calibrated", "refined"])
    ap.add_argument("--method", default="sfm", choices=["sfm", "auto"],
                    help="sfm: a case SfM does not register is a 'rejected' row; auto: it falls back to the silhouettes (minutes)")
    ap.add_argument("--mapper", default="incremental", choices=["incremental", "global"])
    ap.add_argument("--no-mask-features", action="store_true", help="SIFT keypoints on the background too")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("runs/poses-colmap"))
    ap.add_argument("--recon", nargs="*", default=[], choices=list(CASES), help="cases to reconstruct from recovered vs calibrated cameras")
    ap.add_argument("--recon-preset", default="fast")
    ap.add_argument("--recon-iterations", type=int, default=None)
    ap.add_argument("--align", action="store_true", help="score the reconstructions again after test-time pose alignment")
    args = ap.parse_args()
    machine = common.machine()
    print(common.machine_text(machine), flush=True)
    import torch

    from studio.poses.colmap import import_pycolmap

    pycolmap = import_pycolmap()
    print(f"pycolmap {pycolmap.__version__}, mapper {args.mapper}, features {'everywhere' if args.no_mask_features else 'inside the masks'}",
          flush=True)
    if args.threads:
        torch.set_num_threads(args.threads)

    rows = []
    for case in args.cases:
        prep = prepare(case, args.out)
        if prep is None:
            print(f"{case}: skipped ({DATA / CASES[case][0]} not found)")
            continue
        inp, seq, truth = prep
        for intr in args.intrinsics:
            out = args.out / f"{case}-{intr}"
            rep = recover(case, intr, seq, truth, args, out)
            if rep["method"] == "rejected":
                rows.append(dict(case=case, intrinsics=intr, method="rejected", views=len(seq), registered=0,
                                 seconds=rep["wall_seconds"], summary=rep["summary"]))
                continue
            kept = [seq.names.index(n) for n in rep.get("written_views", seq.names)]
            e = rep["errors"]
            sfm = rep.get("sfm", {})
            row = dict(case=case, intrinsics=intr, method=rep["method"], views=len(seq), registered=len(kept) if rep["method"] == "sfm" else 0,
                       rot_mean=e["rotation_error_deg"]["mean_geodesic"], rot_max=e["rotation_error_deg"]["max_geodesic"],
                       trans_dist_pct=e["translation_error_pct"]["mean"], trans_spread_pct=spread_pct(rep, truth.cameras, kept),
                       reprojection_px=sfm.get("mean_reprojection_px"), mask_dice=rep["dice_loss"]["mean"],
                       seconds=rep["wall_seconds"], sfm_seconds=sfm.get("seconds"), summary=rep["summary"])
            rows.append(row)
            print(f"{case} / {intr}: {row['summary']}", flush=True)
            if case in args.recon and intr == args.intrinsics[0]:
                t0 = time.perf_counter()
                same = calibrated_views(out, truth, args.out / f"{case}-calibrated-views")
                cal = heldout_psnr(same, args, 0.0, f"{case}-calibrated")
                rec = heldout_psnr(out, args, 0.0, f"{case}-recovered-{intr}")
                row["psnr_calibrated"], row["psnr_recovered"] = cal["psnr"], rec["psnr"]
                row["recon_seconds"] = {"calibrated": cal["seconds"], "recovered": rec["seconds"]}
                row["cameras_refined"] = {"calibrated": cal["cameras_refined"], "recovered": rec["cameras_refined"]}
                if args.align:
                    row["psnr_calibrated_aligned"], row["psnr_recovered_aligned"] = cal["psnr_aligned"], rec["psnr_aligned"]
                    row["pose_alignment"] = {"calibrated": cal["pose_alignment"], "recovered": rec["pose_alignment"]}
                print(f"{case}: held-out PSNR ({args.recon_preset}) calibrated {cal['psnr']:.2f} dB, recovered {rec['psnr']:.2f} dB"
                      + (f"; aligned: {cal['psnr_aligned']:.2f} / {rec['psnr_aligned']:.2f} dB" if args.align else "")
                      + f" ({time.perf_counter() - t0:.0f} s)", flush=True)

    print()
    print(f"{'case':>6} {'intrinsics':>10} {'method':>11} {'registered':>10} {'rot mean':>8} {'rot max':>7} "
          f"{'trans % dist':>12} {'trans % spread':>14} {'reproj px':>9} {'mask Dice':>9} {'time s':>6}  goal ({GOAL_DEG} deg / {GOAL_PCT:g} %)")
    for r in rows:
        if r["method"] == "rejected":
            print(f"{r['case']:>6} {r['intrinsics']:>10} {'rejected':>11} {'':>10} {r['summary']}")
            continue
        goal = r["method"] == "sfm" and r["rot_mean"] <= GOAL_DEG and r["trans_spread_pct"] <= GOAL_PCT
        rp = "" if r["reprojection_px"] is None else f"{r['reprojection_px']:.3f}"
        print(f"{r['case']:>6} {r['intrinsics']:>10} {r['method']:>11} {str(r['registered']) + '/' + str(r['views']):>10} {r['rot_mean']:>8.3f} "
              f"{r['rot_max']:>7.3f} {r['trans_dist_pct']:>12.3f} {r['trans_spread_pct']:>14.3f} {rp:>9} {r['mask_dice']:>9.4f} "
              f"{r['seconds']:>6.1f}  {'yes' if goal else 'no'}")
    recon = [r for r in rows if "psnr_recovered" in r]
    if recon:
        print()
        print(f"held-out PSNR, NDS preset {args.recon_preset}, holdout 8, the same views and held-out photos in both:")
        for r in recon:
            d = r["psnr_recovered"] - r["psnr_calibrated"]
            refined = [k for k, v in r.get("cameras_refined", {}).items() if v]
            print(f"{r['case']:>6}: cameras refined with the mesh: {', '.join(refined) or 'neither'}")
            print(f"{r['case']:>6}: calibrated {r['psnr_calibrated']:.2f} dB, recovered ({r['intrinsics']} K) {r['psnr_recovered']:.2f} dB, "
                  f"difference {d:+.2f} dB ({'within' if abs(d) <= 0.5 else 'outside'} 0.5 dB)")
            if "psnr_recovered_aligned" in r:
                da = r["psnr_recovered_aligned"] - r["psnr_calibrated_aligned"]
                print(f"{'':>6}  held-out cameras aligned: calibrated {r['psnr_calibrated_aligned']:.2f} dB, recovered "
                      f"{r['psnr_recovered_aligned']:.2f} dB, difference {da:+.2f} dB ({'within' if abs(da) <= 0.5 else 'outside'} 0.5 dB)")
    common.write_result("poses_colmap", rows, machine, summaries(rows), args=args)


def summaries(rows: list[dict]) -> list[dict]:
    """The README's rows: each case's pose error, and where it was reconstructed, the held-out
    PSNR from the recovered cameras against the calibrated ones (aligned where measured)."""
    out = [common.case(f"poses, {r['case']} ({r['intrinsics']} K)",
                       f"{r['rot_mean']:.2f} deg / {r['trans_spread_pct']:.2f} %, {r['registered']}/{r['views']} by {r['method']}, "
                       f"{r['seconds']:.0f} s", f"<= {GOAL_DEG} deg / {GOAL_PCT:g} %") for r in rows if r["method"] != "rejected"]
    for r in rows:
        if "psnr_recovered" not in r:
            continue
        refined = " (refined with the mesh)" if r.get("cameras_refined", {}).get("recovered") else ""
        res = f"{r['psnr_recovered']:.2f}{refined} vs calibrated {r['psnr_calibrated']:.2f} dB"
        if "psnr_recovered_aligned" in r:
            res += (f"; held-out cameras aligned {r['psnr_recovered_aligned']:.2f} vs "
                    f"{r['psnr_calibrated_aligned']:.2f} dB")
        out.append(common.case(f"held-out PSNR from COLMAP's cameras, {r['case']} (same views)", res,
                               "within 0.5 dB of calibrated"))
    return out


if __name__ == "__main__":
    main()
