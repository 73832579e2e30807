"""The take-away file scored by an independent renderer: a run's ``mesh.glb`` ray cast by trimesh
(Embree when ``embreex`` is installed: ``pip install -e ".[bench]"``), its base-colour texture sampled the way a glTF viewer
does (bilinear, texel centres at (i + 0.5) / W), unlit and with no shader, on the held-out
views; beside the neural renders and the project's own textured render (``metrics.json``).

    python benchmarks/textured_raycast.py RUN [RUN ...] [--white CASE ...] [--stride 1]

Issue 33's goal: the textured GLB by a plain ray caster within 1.5 dB of the neural renders
(lego over the whole frame on white, DTU 65 in the mask). Per run folder, medians and means
over the held-out views of

* ``raycast``: PSNR inside the true mask of the ray-cast base colour against the photo (the
  photo over black, as ``evaluate`` scores), and ``raycast_white`` (with ``--white``, for
  lego): the whole frame, the truth composited on white by its mask (alpha) and the ray cast
  composited on white by its own coverage;
* ``neural`` / ``neural_white``: the same for the run's neural renders (``RenderSnapshot``);
* ``textured``: ``psnr_textured`` of ``metrics.json`` (our rasterizer, base colour plus the
  view-dependent term of ``appearance.pt``), when the run was evaluated.

Nothing of the project's renderer is used on the ray-cast side: rays from K, R, t in numpy
(integer pixel coordinates are pixel centres: ``load_dataset`` folds ``pixel_offset`` into K),
hits and barycentrics from trimesh, the texture lookup written here. ``--stride S`` casts every
S-th pixel in each direction (a faster estimate; 1: every pixel). Writes
``benchmarks/results/textured_raycast.json``.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import common
import numpy as np


def camera_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, H: int, W: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World rays of the pixel centres (every ``stride``-th): origins [N, 3], unit directions
    [N, 3] and the pixels [N, 2] (row, column), for x_cam = R x_world + t."""
    rows, cols = np.meshgrid(np.arange(0, H, stride), np.arange(0, W, stride), indexing="ij")
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(rows.size)], -1).astype(np.float64)
    d = (np.linalg.inv(K) @ pix.T).T @ R  # R^T K^-1 [u, v, 1]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(-R.T @ t, d.shape)
    return o, d, np.stack([rows.ravel(), cols.ravel()], -1)


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``image`` [h, w, 3] in [0, 1] at OpenGL-convention ``uv`` [N, 2] (v up,
    as trimesh loads glTF), texel centres at (i + 0.5) / w, clamped at the border: [N, 3]."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def load_glb(path: Path):
    """(trimesh.Trimesh with TextureVisuals, base-colour texture [h, w, 3] float in [0, 1])."""
    import trimesh

    scene = trimesh.load(path)
    mesh = scene.to_geometry() if hasattr(scene, "to_geometry") else scene.dump(concatenate=True)
    mat = mesh.visual.material
    tex = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
    if tex is None:
        raise SystemExit(f"{path}: no base-colour texture")
    return mesh, np.asarray(tex.convert("RGB"), np.float64) / 255.0


def raycast(mesh, texture: np.ndarray, K, R, t, H: int, W: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """The unlit base colour [H, W, 3] and the coverage [H, W] (bool) of the first hits."""
    import trimesh

    o, d, pix = camera_rays(K, R, t, H, W, stride)
    loc, ray, tri = mesh.ray.intersects_location(o, d, multiple_hits=False)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
    uv = np.einsum("nk,nkj->nj", bary, mesh.visual.uv[mesh.faces[tri]])
    img, cov = np.zeros((H, W, 3)), np.zeros((H, W), bool)
    r, c = pix[ray, 0], pix[ray, 1]
    img[r, c], cov[r, c] = sample_texture(texture, uv), True
    return img, cov


def score_run(run: Path, white: bool, stride: int) -> dict:
    """Per-view and summary scores of one run folder (see the module docstring)."""
    import torch

    from studio.data import load_dataset
    from studio.evaluation import run_and_snapshot
    from studio.metrics import psnr

    cfg = json.loads((run / "config.json").read_text())
    info = cfg["run"]
    ds = load_dataset(info["data"], downscale=info.get("downscale", 1.0), holdout=info.get("holdout", 0),
                      pixel_offset=info.get("pixel_offset", 0.0))
    views = ds.heldout if ds.heldout is not None else ds
    mesh, texture = load_glb(run / "mesh.glb")
    _, snap = run_and_snapshot(run)
    per_view = []
    t0 = time.perf_counter()
    for i in range(len(views)):
        cam = views.cameras[i]
        K, R, t = (cam.K[0].double().numpy(), cam.R[0].double().numpy(), cam.t[0].double().numpy())
        H, W = views.images.shape[1:3]
        photo, m = views.images[i].numpy().astype(np.float64), views.masks[i].numpy() > 0.5
        img, cov = raycast(mesh, texture, K, R, t, H, W, stride)
        with torch.no_grad():
            pred = snap.render(cam, "shaded", light_dir=views.light_dir(i))
        neural, ncov = pred["image"].astype(np.float64), pred["mask"].astype(np.float64)
        sub = np.zeros((H, W), bool)
        sub[::stride, ::stride] = True  # the pixels the ray cast covered
        row = {"view": i, "raycast": psnr(img, photo * m[..., None], m & sub), "neural": psnr(neural, photo * m[..., None], m & sub),
               "coverage": float((cov & m).sum() / max(1, (m & sub).sum()))}
        if white:
            truth_w = photo * m[..., None] + (1 - m[..., None])
            ray_w = img + (1 - cov[..., None])
            neural_w = neural + (1 - ncov[..., None])  # the render over black, composited by its own coverage
            row.update(raycast_white=psnr(ray_w, truth_w, sub), neural_white=psnr(neural_w, truth_w, sub))
        per_view.append(row)
        print(f"  {run.name} view {i}: ray cast {row['raycast']:.2f} dB, neural {row['neural']:.2f} dB"
              + (f"; on white {row['raycast_white']:.2f} / {row['neural_white']:.2f}" if white else ""), flush=True)
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").exists() else {}
    out = {"run": str(run), "data": str(info["data"]), "holdout": int(info.get("holdout", 0)), "pixel_offset": float(info.get("pixel_offset", 0.0)), "white": white, "views": len(per_view), "faces": int(len(mesh.faces)), "texture": f"{texture.shape[1]}x{texture.shape[0]}",
           "seconds": time.perf_counter() - t0, "textured": metrics.get("psnr_textured"), "per_view": per_view}
    for k in ("raycast", "neural", "raycast_white", "neural_white", "coverage"):
        vals = [r[k] for r in per_view if k in r]
        if vals:
            out[k] = statistics.mean(vals)
            out[k + "_median"] = statistics.median(vals)
    return out


def summary_of(rows: list[dict]) -> list[dict]:
    """The README's rows: per run, the ray cast against the neural renders (on white for lego)."""
    out = []
    for r in rows:
        name = Path(r["data"]).name
        ray, neural = (r["raycast_white"], r["neural_white"]) if r.get("white") else (r["raycast"], r["neural"])
        where = "whole frame on white" if r.get("white") else "in the mask"
        data = str(r["data"]).replace(str(common.DATA.resolve()), "../shared/data")
        offset = f" --pixel-offset {r['pixel_offset']:g}" if r.get("pixel_offset") else ""
        cmd = (f"python -m studio reconstruct {data} --out RUN --holdout {r['holdout']}{offset}; "
               f"python benchmarks/textured_raycast.py RUN" + (" --white RUN" if r.get("white") else ""))
        out.append(common.case(f"textured mesh.glb by a plain ray caster (trimesh), {name}, held out, {where}",
                               f"{ray:.2f} dB vs neural {neural:.2f} dB ({ray - neural:+.2f})",
                               "within 1.5 dB of the neural renders", command=cmd))
    return out


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("runs", nargs="+", type=Path, help="run folders with mesh.glb (reconstruct --out)")
    ap.add_argument("--white", nargs="*", default=[], metavar="RUN", help="runs scored over the whole frame on white too (lego)")
    ap.add_argument("--stride", type=int, default=1, help="cast every S-th pixel in each direction")
    args = ap.parse_args()
    import trimesh.ray

    machine = common.machine()
    print(common.machine_text(machine), flush=True)
    if not trimesh.ray.has_embree:
        print("note: embreex is not installed; trimesh's pure-Python ray caster is slow (pip install -e \".[bench]\")")
    white = {Path(p).resolve() for p in args.white}
    rows = []
    for run in args.runs:
        if not (run / "mesh.glb").exists():
            print(f"skipped {run}: no mesh.glb")
            continue
        r = score_run(run, run.resolve() in white, args.stride)
        r["case"] = run.name
        rows.append(r)
    common.print_table(rows, ["case", "views", "faces", "texture", "raycast", "raycast_white", "neural", "neural_white", "textured", "coverage", "seconds"],
                       ["run", "views", "faces", "texture", "ray cast dB (mask)", "ray cast, frame on white", "neural dB (mask)",
                        "neural, frame on white", "our textured render (metrics.json)", "coverage of the mask", "s"], digits=2)
    common.write_result("textured_raycast", rows, machine, summary=summary_of(rows), args=args)


if __name__ == "__main__":
    main()
