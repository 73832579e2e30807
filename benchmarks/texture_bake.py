"""The texture stage on a finished run (issue 33, items 2 and 4): atlas, bake, fit, held-out scores.

    python benchmarks/texture_bake.py RUN_DIR [--data DATA] [--pixel-offset P] [--holdout 8]
                                      [--steps 600] [--views-per-step 2] [--sh-degree 2] [--view-weight 0.1]
                                      [--texels-per-pixel 1] [--out DIR]

Takes the run folder's ``mesh.ply`` (world units) and its dataset (``config.json``'s ``run``
section unless ``--data`` / ``--pixel-offset`` say otherwise), holds out every ``--holdout``-th
view in file order (views 0, 8, 16, ... for 8), builds the UV atlas (xatlas), bakes the
training photos into it (visibility-aware projection), fits the texture through the
rasterizer, and prints held-out PSNR / SSIM inside the true mask for the bake alone and after
the fit, plus the wall time of each stage and the machine. ``--out`` also writes the textured
mesh there (``mesh.glb``, ``mesh.obj`` + ``.mtl`` + ``.png``, ``appearance.pt``).
"""

from __future__ import annotations

import common  # noqa: I001  (first: the repository root on sys.path)
import studio

WAIT_POLICY = studio.spin_if_idle()

import json
import time
from pathlib import Path


def score(mesh, app, held) -> dict:
    """Mean held-out PSNR / SSIM in the true mask (and coverage IoU) of a textured render."""
    from studio.metrics import mask_iou, psnr, ssim
    from studio.texture import render_textured

    img, cov = render_textured(mesh, app, held.cameras, held.light_dirs)
    ps = [psnr(img[i], held.images[i], held.masks[i]) for i in range(len(held))]
    ss = [ssim(img[i], held.images[i], held.masks[i]) for i in range(len(held))]
    return dict(psnr=sum(ps) / len(ps), ssim=sum(ss) / len(ss), iou=mask_iou(cov, held.masks),
                psnr_views=[round(p, 2) for p in ps])


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("run", type=Path, help="run folder with mesh.ply (and config.json)")
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: config.json's run.data)")
    ap.add_argument("--pixel-offset", type=float, default=None, help="default: config.json's run.pixel_offset, else 0")
    ap.add_argument("--holdout", type=int, default=8)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--views-per-step", type=int, default=2)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--sh-degree", type=int, default=2, choices=[0, 1, 2])
    ap.add_argument("--view-weight", type=float, default=0.1, help="weight of the view term's mean square")
    ap.add_argument("--texels-per-pixel", type=float, default=1.0)
    ap.add_argument("--sharpness", type=float, default=2.0, help="exponent of the bake's view weights")
    ap.add_argument("--out", type=Path, default=None, help="write the textured mesh here")
    args = ap.parse_args()

    import torch

    from studio.data import load_dataset
    from studio.geometry import load_init_mesh
    from studio.texture import (
        Appearance,
        TexturedMesh,
        bake_texture,
        fit_texture,
        prepare_views,
        texel_surface,
        texture_size,
        uv_atlas,
        write_textured_mesh,
    )

    machine = common.machine()
    print(common.machine_text(machine))
    cfg = json.loads((args.run / "config.json").read_text()).get("run", {}) if (args.run / "config.json").exists() else {}
    data = args.data or Path(cfg.get("data", ""))
    offset = args.pixel_offset if args.pixel_offset is not None else float(cfg.get("pixel_offset", 0.0))
    if not data.exists():
        print(f"skipped: dataset {data} not found")
        return
    times = {}
    t = time.perf_counter()
    ds = load_dataset(data, holdout=args.holdout, pixel_offset=offset)
    held = ds.heldout
    V, F = load_init_mesh(args.run / "mesh.ply")
    V, F = V.float(), F.long()
    times["load"] = time.perf_counter() - t
    print(f"{data}: {len(ds)} training views, {len(held)} held out ({held.view_ids}), {ds.width}x{ds.height}; "
          f"mesh {V.shape[0]} vertices, {F.shape[0]} faces; lights: {ds.light_source or 'none'}")

    t = time.perf_counter()
    S = texture_size(V, F, ds.cameras, texels_per_pixel=args.texels_per_pixel)
    atlas = uv_atlas(V, F, S)
    times["atlas"] = time.perf_counter() - t
    print(f"atlas: {S}x{S}, {atlas.charts} charts, {atlas.utilization:.0%} used, padding {atlas.padding} "
          f"({times['atlas']:.1f} s)")

    t = time.perf_counter()
    mesh = TexturedMesh.from_atlas(V, F, atlas)
    surf = texel_surface(mesh.vertices, mesh.normals, atlas)
    lit = ds.light_dirs is not None
    app0 = Appearance.initial(torch.zeros(S, S, 3), sh_degree=args.sh_degree, lit=lit)
    tex, w = bake_texture(V, F, surf, ds.images, ds.masks, ds.cameras, ds.light_dirs,
                          shading=app0.shading or (0.3, 0.7), sharpness=args.sharpness)
    app0.albedo = tex
    times["bake"] = time.perf_counter() - t
    seen = float((w > 0).sum()) / max(1, surf.texel.shape[0])
    baked = score(mesh, app0, held)
    print(f"bake: {seen:.1%} of chart texels seen; held-out PSNR {baked['psnr']:.2f} dB, SSIM {baked['ssim']:.4f} "
          f"({times['bake']:.1f} s)")

    t = time.perf_counter()
    views = prepare_views(mesh, app0, ds.images, ds.masks, ds.cameras, ds.light_dirs)
    times["prepare"] = time.perf_counter() - t
    app, stats = fit_texture(views, app0, steps=args.steps, lr=args.lr, views_per_step=args.views_per_step,
                             view_weight=args.view_weight)
    times["fit"] = stats["seconds"]
    fitted = score(mesh, app, held)
    print(f"fit: {args.steps} steps x {args.views_per_step} views in {stats['seconds']:.1f} s "
          f"({1000 * stats['seconds'] / args.steps:.0f} ms/step), final loss {stats['loss']:.5f}; "
          f"held-out PSNR {fitted['psnr']:.2f} dB, SSIM {fitted['ssim']:.4f}, IoU {fitted['iou']:.4f}")
    print(f"  per view: {fitted['psnr_views']}")
    if args.out is not None:
        t = time.perf_counter()
        write_textured_mesh(args.out, mesh, app)
        times["export"] = time.perf_counter() - t
        print(f"wrote {args.out} ({times['export']:.1f} s)")
    print("wall times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    rows = [dict(run=str(args.run), data=str(data), stage="bake", **{k: baked[k] for k in ("psnr", "ssim", "iou")}),
            dict(run=str(args.run), data=str(data), stage="fit", **{k: fitted[k] for k in ("psnr", "ssim", "iou")})]
    common.print_table(rows, ["stage", "psnr", "ssim", "iou"])
    common.write_result("texture_bake", rows, machine, args=args, times=times, size=S, steps=args.steps,
                        views_per_step=args.views_per_step, sh_degree=args.sh_degree, wait_policy=WAIT_POLICY,
                        summary=[common.case(f"texture, {data.name}, held-out PSNR in the mask",
                                             f"{fitted['psnr']:.2f} dB (bake {baked['psnr']:.2f})")])


if __name__ == "__main__":
    main()
