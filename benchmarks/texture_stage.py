"""The run's texture stage as the trainer runs it (``studio.texture.stage.TextureStage``), on a
finished run's final mesh: its time per part and the held-out PSNR inside the true mask.

    python benchmarks/texture_stage.py RUN_DIR [--steps N] [--views-per-step V] [--max-faces F] [--set KEY=VALUE ...]

Defaults are the stage's own (``TextureConfig``); the run folder's ``config.json`` names the
dataset, hold-out and pixel offset. Compare with the run's neural score (``studio evaluate``).
``--set`` changes any other ``TextureConfig`` field (``texels_per_pixel=2``, ``sh_degree=1``).
``psnr_base``: the exported base colour alone (``mesh.png``, what a plain viewer shows), rendered
unlit by the same rasterizer.
"""

from __future__ import annotations

import common  # noqa: I001  (first: the repository root on sys.path)
import studio

WAIT_POLICY = studio.spin_if_idle()

import json
import time
from pathlib import Path


def main() -> None:
    from studio.texture.stage import TextureConfig

    d = TextureConfig()
    ap = common.parser(__doc__)
    ap.add_argument("run", type=Path, help="run folder with mesh.ply and config.json")
    ap.add_argument("--steps", type=int, default=d.steps)
    ap.add_argument("--views-per-step", type=int, default=d.views_per_step)
    ap.add_argument("--max-faces", type=int, default=d.max_faces, help="0: the whole mesh")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="other TextureConfig fields")
    args = ap.parse_args()

    import numpy as np

    from studio.data import load_dataset
    from studio.geometry import load_init_mesh
    from studio.metrics import psnr
    from studio.texture.fit import Appearance, render_textured
    from studio.texture.stage import TextureStage

    machine = common.machine()
    print(common.machine_text(machine))
    run = json.loads((args.run / "config.json").read_text())["run"]
    if not Path(run["data"]).exists():
        print(f"skipped: dataset {run['data']} not found")
        return
    ds = load_dataset(run["data"], holdout=run["holdout"], pixel_offset=run["pixel_offset"])
    V, F = load_init_mesh(args.run / "mesh.ply")
    from studio.overrides import apply_overrides

    tc = apply_overrides(TextureConfig(steps=args.steps, views_per_step=args.views_per_step, max_faces=args.max_faces), args.set)
    t0 = time.perf_counter()
    stage = TextureStage(tc, V.float(), F.long(), ds.images, ds.masks, ds.cameras, ds.light_dirs)
    while not stage.finished:
        stage.step()
    wall = time.perf_counter() - t0
    mesh, app = stage.result()
    h = ds.heldout
    img, _ = render_textured(mesh, app, h.cameras, h.light_dirs)
    ps = [psnr(img[i], h.images[i] * (h.masks[i][..., None] > 0.5), h.masks[i] > 0.5) for i in range(len(h))]
    plain = Appearance(app.albedo if app.base is None else app.base, None, 0, None, app.max_anisotropy)
    img_b, _ = render_textured(mesh, plain, h.cameras)
    pb = [psnr(img_b[i], h.images[i] * (h.masks[i][..., None] > 0.5), h.masks[i] > 0.5) for i in range(len(h))]
    row = dict(run=str(args.run), steps=tc.steps, views_per_step=tc.views_per_step, max_faces=tc.max_faces,
               sets=" ".join(args.set), seconds=round(wall, 1), psnr_mean=float(np.mean(ps)),
               psnr_median=float(np.median(ps)), psnr_base=float(np.mean(pb)),
               **{f"s_{k}": round(v, 1) for k, v in stage.seconds.items()}, **stage.info)
    common.print_table([row], ["steps", "views_per_step", "max_faces", "sets", "size", "seconds", "psnr_mean", "psnr_median", "psnr_base", "faces"])
    common.write_result("texture_stage", [row], machine, args=args, wait_policy=WAIT_POLICY,
                        summary=[common.case(f"texture stage, {args.run.name}, held-out PSNR in the mask",
                                             f"{np.mean(ps):.2f} dB in {wall:.0f} s")])


if __name__ == "__main__":
    main()
