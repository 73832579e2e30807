"""The LEO study, reproduced and surpassed (issue 4).

    python benchmarks/leo.py [--scenes satellite hubble] [--presets default silhouette-only]
                             [--lighting auto object] [--iterations N] [--holdout 6]
                             [--methods mesh nerf] [--nerf-presets default]
                             [--set KEY=VALUE ...]   # e.g. seed=1 shader.light_cosines=True

Scenes: the procedural satellite (the embedded default scene) and the Hubble model from
../shared/data (skipped when absent), 60 views at 256x256 in a tumble. For each preset the
script reconstructs on the training views and reports, over the held-out poses, LEO's metrics
(silhouette IoU, whole-image SSIM) and PSNR, SSIM inside the true mask, plus Chamfer / F-score against ``gt_mesh.ply``.
``silhouette-only`` is LEO's baseline: a sphere deformed by a silhouette loss with
smoothness regularizers only. ``--lighting auto`` (the default) gives the shader each view's
sun direction, which ``synth`` records (rows "+sun"); ``object`` is NDS's object-fixed lighting.
``--methods mesh nerf`` adds the volumetric baseline (``studio.nerf``, LEO's NeRF comparison;
rows ``nerf``, ``nerf-fast``...) on the same split, scored by the same code (``evaluate``: IoU
of the opacity > 1/2, the surface metrics from its marching-cubes ``mesh.ply``). Goal for ``default`` on the satellite: IoU >= 0.97,
SSIM >= 0.9, Chamfer <= 0.5% of the bounding-box diagonal.
"""

from __future__ import annotations

import common  # noqa: I001  (first: the repository root on sys.path)
import studio

# spinning OpenMP threads when the machine is idle, as `python -m studio reconstruct` does
WAIT_POLICY = studio.spin_if_idle()

import json
import tempfile
from pathlib import Path

from common import DATA


def scene_dir(name: str) -> Path | None:
    from studio.data.synth import SynthConfig, synthesize
    from studio.data.default_scene import default_cache_dir, default_scene

    if name == "satellite":
        return default_scene()
    if name == "hubble":
        glb = DATA / "hubble" / "hubble.glb"
        if not glb.exists():
            return None
        out = default_cache_dir().parent / "hubble-60-256"
        if not (out / "poses.json").exists():
            synthesize(SynthConfig(mesh=glb, out=out, views=60, resolution=256, trajectory="tumble", seed=0))
        return out
    return Path(name)


def run(root: Path, preset_name: str, iterations: int | None, holdout: int, save: Path | None, lighting: str = "auto",
        assignments: list[str] | None = None, method: str = "mesh") -> dict:
    """One scene with ``studio.recipe.fit_run``, the function a ``studio batch`` task runs:
    reconstruct into a run folder, then ``evaluate`` (held-out views, and the surface metrics
    against the scene's gt_mesh.ply)."""
    from studio.recipe import RunSpec, build_config, build_nerf_config, fit_run

    sets = [f"lighting={lighting}", *(assignments or [])]
    try:
        (build_nerf_config if method == "nerf" else build_config)(preset_name, iterations, sets)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    with tempfile.TemporaryDirectory() as tmp:
        folder = (save if save is not None else Path(tmp)) / f"{root.name}_{method}_{preset_name}_{lighting}"
        spec = RunSpec(folder.name, str(root), str(folder), preset_name, iterations, tuple(sets), holdout=holdout,
                       gt_mesh=str(root / "gt_mesh.ply"), checkpoint_seconds=0.0, method=method)
        res = fit_run(spec)
        recon = json.loads((folder / "config.json").read_text())["recon"]
        light_input = (recon["field"] if method == "nerf" else recon["shader"])["light_input"]
    res.update(preset=preset_name, lighting=lighting, light_input=light_input, method=method)
    return res


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--scenes", nargs="+", default=["satellite", "hubble"])
    ap.add_argument("--presets", nargs="+", default=["default", "silhouette-only"])
    ap.add_argument("--lighting", nargs="+", default=["auto", "object"], choices=["auto", "object"],
                    help="auto: the shader sees each view's sun direction (recorded by synth); object: NDS's object-fixed lighting")
    ap.add_argument("--methods", nargs="+", default=["mesh"], choices=["mesh", "nerf"],
                    help="mesh: the --presets of the mesh method; nerf: also the volumetric baseline's --nerf-presets")
    ap.add_argument("--nerf-presets", nargs="+", default=["default"], help="presets of studio.nerf (with --methods nerf)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="override config fields of every mesh run, e.g. shader.light_cosines=True seed=1")
    ap.add_argument("--nerf-set", nargs="+", default=[], metavar="KEY=VALUE", help="override config fields of every NeRF run")
    ap.add_argument("--holdout", type=int, default=6, help="every k-th pose held out (60 views: 10 held out)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    machine = common.machine()
    print(common.machine_text(machine))
    print("SSIM: LEO's image SSIM (whole frame, black background); SSIMm: inside the true mask only")
    print("IoU: the rendered silhouettes (a NeRF's opacity > 1/2); meshIoU: its mesh.ply's (the mesh method: the same);"
          " fit s: the reconstruct command's part (load, train, write the run folder); time s: with the scoring")
    print(f"{'scene':>10} {'preset':>16} {'IoU':>7} {'meshIoU':>7} {'SSIM':>6} {'SSIMm':>6} {'PSNR':>6} {'Chamfer%':>9} {'F@0.5%':>7} "
          f"{'F@1%':>6} {'NC':>6} {'fit s':>6} {'time s':>7}")
    rows = []
    for name in args.scenes:
        root = scene_dir(name)
        if root is None:
            print(f"{name:>10}: skipped ({DATA / 'hubble'} not found)")
            continue
        jobs = [("mesh", p, li) for p in args.presets for li in (args.lighting if p != "silhouette-only" else ["object"])] \
            if "mesh" in args.methods else []
        if "nerf" in args.methods:
            jobs += [("nerf", p, li) for p in args.nerf_presets for li in args.lighting]
        for method, p, lighting in jobs:
            sets = args.nerf_set if method == "nerf" else args.set
            r = run(root, p, args.iterations, args.holdout, args.out, lighting, sets, method)
            r["scene"] = name
            rows.append(r)
            label = ("nerf" + ("" if p == "default" else f"-{p}") if method == "nerf" else p) + ("+sun" if r["light_input"] else "")
            print(
                f"{name:>10} {label:>16} {r['iou']:>7.4f} {r.get('mesh_iou', r['iou']):>7.4f} {r['ssim_full']:>6.3f} {r['ssim']:>6.3f} "
                f"{r['psnr']:>6.2f} {100 * r['chamfer_rel']:>9.3f} {r['fscore_0.5']:>7.3f} {r['fscore_1']:>6.3f} {r['normal_consistency']:>6.3f} "
                f"{r['fit_seconds']:>6.0f} {r['seconds']:>7.0f}",
                flush=True,
            )
    summary = []
    for r in rows:
        label = ("nerf " if r["method"] == "nerf" else "") + r["preset"] + (" +sun" if r["light_input"] else "")
        goal = "IoU >= 0.97, SSIM >= 0.9, Chamfer <= 0.5 %" if r["scene"] == "satellite" and r["preset"] == "default" else ""
        summary.append(common.case(
            f"{r['scene']}, LEO split, {label}: IoU, SSIM, SSIMm, PSNR, Chamfer, fit",
            f"{r['iou']:.4f}, {r['ssim_full']:.3f}, {r['ssim']:.3f}, {r['psnr']:.2f} dB, {100 * r['chamfer_rel']:.2f} %, {r['fit_seconds']:.0f} s",
            goal))
    common.write_result("leo", rows, machine, summary, args=args)


if __name__ == "__main__":
    main()
