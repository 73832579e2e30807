"""Where novel views lose detail: appearance or geometry (issue 33, item 1).

    python benchmarks/appearance.py [--cases satellite dtu_scan65 ...] [--runs /tmp/appearance/runs]
                                    [--train] [--run CASE=DIR ...] [--neighbours 2] [--depth-tol 0.01]

One row per case, each a default-preset run folder (``python -m studio reconstruct DATA --out
RUNS/<case>_default --holdout K``), trained with ``--train`` when missing, read from disk when
present (``metrics.json`` marks a finished run). Columns, medians over the views:

* ``train`` / ``held-out``: PSNR inside the true mask of the default model's renders
  (``studio render --mode shaded``, every camera, 8-bit PNGs) on training and held-out views;
  for lego also over the whole frame on white (the truth composited on white by its alpha, the
  render over black composited on white with its own coverage, ``render --mode mask``).
* ``true-mesh train / held-out``: the same appearance (the default preset's shader, its
  training and polish) fitted on the ground-truth mesh with the vertices frozen
  (``--init mesh --init-mesh GT --set optim.lr_vertices=0.0 remesh.iterations=()
  optim.cull_backfaces=False``), where the data has one (the synthetic satellite and Hubble).
  The truth is subdivided first (``_fine_truth``): the initial-mesh loader merges the
  vertices along creases, and on the satellite's 800-face boxes the interpolated vertex normals
  would then bend across whole faces; subdivided, the blend is one short edge wide.
* ``warp``: no appearance model. Each held-out photo's pixels are carried through a mesh (the
  final one, and the truth where there is one) into its nearest training views by camera
  direction (from the box centre): a pixel's surface point, projected into the training
  view, is visible there when its depth matches that view's z-buffer within ``--depth-tol``
  (relative). PSNR between the held-out colours and the training photo's colours sampled
  (bilinearly) where they land, inside both true masks; ``warped`` is the fraction of the
  held-out mask that lands visibly in a training mask. ``warp1``: the nearest view alone;
  ``warp2``: the squared errors of the ``--neighbours`` nearest pooled. It bounds what a
  surface texture could reach on that mesh under the data's lighting: under a sun that moves
  with the views (the synthetic cases) the same point is lit differently in two views, and
  ``light_deg`` (median angle between the pair's sun directions, object axes) says by how much.

Writes ``benchmarks/results/appearance.json`` (machine, date, every per-view figure).
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import common
import numpy as np
from common import DATA, ROOT

SYNTH = Path("/tmp/appearance/data")
CASES: dict[str, dict] = {
    # name: data folder, how to make it when synthetic, hold-out, pixel offset, lego's white frame
    "satellite": {"data": SYNTH / "satellite", "synth": ["--procedural", "satellite"], "holdout": 6},
    "dtu_scan65": {"data": DATA / "dtu_scan65_400", "holdout": 8, "offset": 0.375},
    "lego": {"data": DATA / "nerf_synthetic_lego_400", "holdout": 8, "white": True},
    "hubble": {"data": SYNTH / "hubble", "synth": [str(DATA / "hubble" / "hubble.glb")], "holdout": 6},
    "dtu_scan24": {"data": DATA / "dtu_scan24_400", "holdout": 8, "offset": 0.375},
    "dtu_scan37": {"data": DATA / "dtu_scan37_400", "holdout": 8, "offset": 0.375},
}
# Longest edge of the subdivided truth, as a fraction of its box diagonal: 76k faces on the
# satellite (the default's final mesh: 54k), 95k on Hubble (its long slivers split many times).
TRUTH_EDGE = {"satellite": 1 / 150, "hubble": 1 / 40}
# 500 iterations (the shader's own, one view each) before the default's polish: with the vertices
# frozen nothing else moves, and at 76-95k faces from the first iteration the default's 2000 run at
# ~2 it/s on 2 shared cores (15 min) where the polish, 10 passes over every training pixel, sets
# the final shader.
TRUE_MESH_SET = ["optim.iterations=500", "optim.lr_vertices=0.0", "remesh.iterations=()", "optim.cull_backfaces=False"]


def _studio(*args: str, log: Path | None = None, retries: int = 6) -> None:
    """``python -m studio ARGS``; an ImportError (the tree is being reorganized) waits and retries."""
    cmd = [sys.executable, "-m", "studio", *args]
    print("  $ " + " ".join(["python", "-m", "studio", *args]), flush=True)
    for attempt in range(retries):
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
        if log is not None:
            with open(log, "a") as f:
                f.write(p.stdout + p.stderr)
        if p.returncode == 0:
            return
        if "ImportError" not in p.stderr and "ModuleNotFoundError" not in p.stderr or attempt == retries - 1:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
        time.sleep(120)


def _fine_truth(case: str, gt: Path, out: Path) -> Path:
    import trimesh

    if not out.exists():
        m = trimesh.load(gt, force="mesh", process=True)
        diag = float(np.linalg.norm(m.bounds[1] - m.bounds[0]))
        V, F = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=diag * TRUTH_EDGE[case], max_iter=20)
        trimesh.Trimesh(V, F, process=False).export(out)
    return out


def _train(case: str, spec: dict, runs: Path, kind: str) -> Path:
    """The case's run folder of ``kind`` ("default" or "truemesh"), trained and evaluated if missing."""
    run = runs / f"{case}_{kind}"
    if (run / "metrics.json").exists():
        return run
    data = spec["data"]
    if "synth" in spec and not (data / "poses.json").exists():
        _studio("synth", *spec["synth"], "--out", str(data), "--views", "60", "--resolution", "256")
    args = ["reconstruct", str(data), "--out", str(run), "--holdout", str(spec["holdout"])]
    if spec.get("offset"):
        args += ["--pixel-offset", str(spec["offset"])]
    if kind == "truemesh":
        fine = _fine_truth(case, data / "gt_mesh.ply", runs / f"{case}_truemesh_fine.ply")
        args += ["--init", "mesh", "--init-mesh", str(fine), "--set", *TRUE_MESH_SET]
    runs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _studio(*args, log=runs / f"{case}_{kind}.log")
    print(f"  trained in {time.perf_counter() - t0:.0f} s", flush=True)
    _studio("evaluate", str(run), log=runs / f"{case}_{kind}.log")
    return run


# ----------------------------------------------------------------------------- render scores
def _renders(run: Path, data: Path) -> Path:
    """Every camera of the data rendered shaded and as a coverage mask (cached in the run folder)."""
    out = run / "appearance_renders"
    for mode in ("shaded", "mask"):
        if not (out / mode / ".done").exists():
            _studio("render", str(run), "--data", str(data), "--mode", mode, "--out", str(out / mode))
            (out / mode / ".done").touch()
    return out


def render_scores(run: Path, data: Path, ds, white: bool) -> dict:
    """PSNR in the true mask (and, with ``white``, over the whole frame on white) of the run's
    renders, per training and held-out view."""
    import imageio.v3 as iio

    from studio.metrics import psnr

    out = _renders(run, data)
    res: dict = {}
    for split, views in (("train", ds), ("heldout", ds.heldout)):
        per = []
        for i, name in enumerate(views.names):
            photo, alpha = views.images[i].numpy().astype(np.float64), views.masks[i].numpy().astype(np.float64)
            shaded = iio.imread(out / "shaded" / f"{name}.png")[..., :3].astype(np.float64) / 255
            row = {"name": name, "psnr": psnr(shaded, photo * (alpha > 0.5)[..., None], alpha > 0.5)}
            if white:
                cover = (iio.imread(out / "mask" / f"{name}.png") > 127).astype(np.float64)
                row["psnr_white"] = psnr(shaded + (1 - cover)[..., None], photo + (1 - alpha)[..., None])
            per.append(row)
        res[split] = per
    return res


# ----------------------------------------------------------------------------- cross-view warp
def _zbuffer(V, F, cam, bbox):
    """Rasterize the mesh (world units) from one camera: (tri_id [H, W], depth [H, W], fragments)."""
    from studio.render import rasterize

    near, far = cam.near_far(bbox)
    frags = rasterize(cam.project_clip(V, near, far), F, (cam.height, cam.width), cull_backfaces=False)
    return frags.tri_id[0], frags.depth[0], frags


def _bilinear(img, uv):
    """img [H, W, C], uv [P, 2] OpenCV pixel coordinates -> [P, C]."""
    import torch

    H, W = img.shape[:2]
    g = torch.stack([uv[:, 0] / (W - 1) * 2 - 1, uv[:, 1] / (H - 1) * 2 - 1], -1)[None, None]
    out = torch.nn.functional.grid_sample(img.permute(2, 0, 1)[None], g, mode="bilinear", align_corners=True)
    return out[0, :, 0].T


def _directions(cams, centre):
    d = cams.centers - centre
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def warp_scores(vertices: np.ndarray, faces: np.ndarray, ds, neighbours: int, depth_tol: float) -> list[dict]:
    """Per held-out view: its pixels carried through the mesh into its ``neighbours`` nearest training
    views (z-buffer visibility), scored against those photos inside both true masks."""
    import torch

    V = torch.as_tensor(vertices, dtype=torch.float32)
    F = torch.as_tensor(faces, dtype=torch.int64)
    ho, bbox = ds.heldout, ds.bbox
    centre = bbox.mean(0)
    d_train, d_held = _directions(ds.cameras, centre), _directions(ho.cameras, centre)
    cache: dict[int, tuple] = {}
    rows = []
    with torch.no_grad():
        for h in range(len(ho)):
            cam_h = ho.cameras[h]
            _, _, fr = _zbuffer(V, F, cam_h, bbox)
            H, W = cam_h.height, cam_h.width
            m_h = ho.masks[h].reshape(-1) > 0.5
            keep = m_h[fr.pix]
            pix, face, bary = fr.pix[keep], fr.pix_face[keep], fr.pix_bary[keep]
            X = (V[F[face]] * bary[..., None]).sum(1)  # [P, 3] surface points of the held-out pixels
            colour_h = ho.images[h].reshape(-1, 3)[pix]
            n_mask = int(m_h.sum())
            order = torch.argsort(-(d_train @ d_held[h]))[:neighbours].tolist()
            pair_se, pair_n, pairs = 0.0, 0, []
            for t in order:
                if t not in cache:
                    cache[t] = _zbuffer(V, F, ds.cameras[t], bbox)[:2]
                tri_t, depth_t = cache[t]
                uv, z = ds.cameras[t].project(X)
                uv, z = uv[0], z[0]
                c = torch.round(uv[:, 0]).long()
                r = torch.round(uv[:, 1]).long()
                inside = (c >= 0) & (c < W) & (r >= 0) & (r < H) & (z > 0)
                c, r = c.clamp(0, W - 1), r.clamp(0, H - 1)
                vis = inside & (tri_t[r, c] >= 0) & ((z - depth_t[r, c]).abs() < depth_tol * z)
                vis &= ds.masks[t][r, c] > 0.5
                got = _bilinear(ds.images[t], uv[vis])
                se = float(((got - colour_h[vis]) ** 2).sum())
                n = int(vis.sum())
                pair_se, pair_n = pair_se + se, pair_n + n
                light = float("nan")
                if ds.light_dirs is not None:
                    cosang = float((ds.light_dirs[t] @ ho.light_dirs[h]).clamp(-1, 1))
                    light = math.degrees(math.acos(cosang))
                view = math.degrees(math.acos(float((d_train[t] @ d_held[h]).clamp(-1, 1))))
                pair = {"train": ds.names[t], "psnr": _db(se, n), "warped": n / max(n_mask, 1),
                        "view_deg": view, "light_deg": light}
                if not pairs and n:  # registration: the best constant image shift of the nearest pair
                    best = max((_db(float(((_bilinear(ds.images[t], uv[vis] + torch.tensor([dx, dy])) - colour_h[vis]) ** 2).sum()), n), dx, dy)
                                for dx in SHIFTS for dy in SHIFTS)
                    pair.update(psnr_shifted=best[0], shift_px=[best[1], best[2]])
                pairs.append(pair)
            rows.append({"name": ho.names[h], "warp1": pairs[0]["psnr"], "warped1": pairs[0]["warped"],
                         "warp1_shifted": pairs[0].get("psnr_shifted", float("nan")),
                         "warp2": _db(pair_se, pair_n), "view_deg": pairs[0]["view_deg"],
                         "light_deg": pairs[0]["light_deg"], "pairs": pairs})
    return rows


SHIFTS = [x * 0.5 for x in range(-4, 5)]  # pixels, the registration search of the nearest pair


def _db(se: float, n: int) -> float:
    return float("nan") if n == 0 else (float("inf") if se == 0 else 10 * math.log10(3 * n / se))


def _median(rows, key) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None and not math.isnan(r[key])]
    return statistics.median(v) if v else None


def _mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.load(path, force="mesh", process=False)
    return np.asarray(m.vertices), np.asarray(m.faces)


# ----------------------------------------------------------------------------- one case
def measure(case: str, spec: dict, run: Path | None, truemesh: Path | None, args) -> dict:
    """The case's row; without a default run (not trained yet) only what the truth gives: the
    warp through the true mesh and, when that run exists, the true-mesh fit."""
    import torch

    from studio.data import load_dataset

    torch.set_num_threads(2)
    if run is None:
        ds = load_dataset(spec["data"], holdout=spec["holdout"], pixel_offset=spec.get("offset", 0.0))
        row: dict = {"case": case + " (no default run)", "run": None}
        if truemesh is not None:
            st = render_scores(truemesh, spec["data"], ds, spec.get("white", False))
            row.update(true_train=_median(st["train"], "psnr"), true_heldout=_median(st["heldout"], "psnr"), true_per_view=st)
        _true_warp(row, ds, args)
        return row
    cfg = json.loads((run / "config.json").read_text())["run"]
    ds = load_dataset(cfg["data"], downscale=cfg.get("downscale", 1), holdout=cfg["holdout"],
                      pixel_offset=cfg.get("pixel_offset", 0.0))
    row = {"case": case, "run": str(run)}
    evaluated = json.loads((run / "metrics.json").read_text())
    row.update(faces=evaluated.get("faces"), heldout_mean=evaluated.get("psnr"), chamfer_rel=evaluated.get("chamfer_rel"))
    sc = render_scores(run, Path(cfg["data"]), ds, spec.get("white", False))
    row.update(train=_median(sc["train"], "psnr"), heldout=_median(sc["heldout"], "psnr"))
    if spec.get("white"):
        row.update(train_white=_median(sc["train"], "psnr_white"), heldout_white=_median(sc["heldout"], "psnr_white"))
    row["per_view"] = sc
    if truemesh is not None:
        st = render_scores(truemesh, Path(cfg["data"]), ds, spec.get("white", False))
        row.update(true_train=_median(st["train"], "psnr"), true_heldout=_median(st["heldout"], "psnr"), true_per_view=st)
    print(f"  {case}: renders scored", flush=True)
    w = warp_scores(*_mesh(run / "mesh.ply"), ds, args.neighbours, args.depth_tol)
    row.update(warp1=_median(w, "warp1"), warped1=_median(w, "warped1"), warp2=_median(w, "warp2"),
               warp1_shifted=_median(w, "warp1_shifted"),
               view_deg=_median(w, "view_deg"), light_deg=_median(w, "light_deg"), warp_per_view=w)
    _true_warp(row, ds, args)
    return row


def _true_warp(row: dict, ds, args) -> None:
    if ds.gt_mesh is not None:
        wt = warp_scores(*_mesh(ds.gt_mesh), ds, args.neighbours, args.depth_tol)
        row.update(true_warp1=_median(wt, "warp1"), true_warped1=_median(wt, "warped1"), true_warp2=_median(wt, "warp2"),
                   true_warp1_shifted=_median(wt, "warp1_shifted"),
                   view_deg=row.get("view_deg", _median(wt, "view_deg")), light_deg=row.get("light_deg", _median(wt, "light_deg")),
                   true_warp_per_view=wt)


COLUMNS = ["case", "train", "heldout", "heldout_white", "true_train", "true_heldout", "warp1", "warped1", "warp2",
           "warp1_shifted", "true_warp1", "true_warped1", "true_warp2", "true_warp1_shifted", "view_deg", "light_deg"]
HEADERS = ["case", "train dB", "held-out dB", "held-out, frame on white", "true mesh: train", "true mesh: held-out",
           "warp (final mesh, nearest)", "warped", "warp (2 nearest)", "warp, best shift <= 2 px",
           "warp (true mesh, nearest)", "warped", "warp (true mesh, 2 nearest)", "true-mesh warp, best shift",
           "pair's view angle", "pair's sun angle"]


GOALS = {  # issue 33's held-out goals (PSNR in the mask; lego also over the frame on white)
    "satellite": "at or above the NeRF baseline (28.92)", "hubble": "at or above the NeRF baseline",
    "dtu_scan65": ">= 27", "dtu_scan24": ">= 24", "dtu_scan37": ">= 22", "lego": ">= 26 (frame on white >= 30)",
}


def summary_of(rows: list[dict]) -> list[dict]:
    """The README's rows: each case's held-out PSNR beside the warp through its final mesh."""
    out = []
    for r in rows:
        if r.get("heldout") is None:
            continue
        white = f", frame on white {r['heldout_white']:.2f}" if r.get("heldout_white") is not None else ""
        warp = f"; warp through the final mesh {r['warp1']:.2f}" if r.get("warp1") is not None else ""
        out.append(common.case(f"held-out PSNR in the mask, {r['case']}, default preset (median of views)",
                               f"{r['heldout']:.2f} dB{white}{warp}", GOALS.get(r["case"], ""),
                               command=f"python benchmarks/appearance.py --train --cases {r['case']}"))
    return out


def main() -> None:
    ap = common.parser(__doc__)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--runs", type=Path, default=Path("/tmp/appearance/runs"), help="run folder cache")
    ap.add_argument("--train", action="store_true", help="train the run folders that are missing (else: skip the case)")
    ap.add_argument("--run", nargs="+", default=[], metavar="CASE[:truemesh]=DIR", help="run folders given explicitly")
    ap.add_argument("--neighbours", type=int, default=2)
    ap.add_argument("--depth-tol", type=float, default=0.01, help="relative depth tolerance of the z-buffer test")
    args = ap.parse_args()
    given = dict(a.split("=", 1) for a in args.run)
    machine = common.machine()
    print(common.machine_text(machine), flush=True)
    rows, skipped = [], []
    for case in args.cases:
        spec = CASES[case]
        if not spec["data"].exists() and "synth" not in spec:
            skipped.append(f"{case}: {spec['data']} not found")
            continue
        runs: dict[str, Path | None] = {}
        for kind in ("default", "truemesh") if "synth" in spec else ("default",):
            p = Path(given.get(case if kind == "default" else f"{case}:{kind}", args.runs / f"{case}_{kind}"))
            if not (p / "metrics.json").exists() and args.train:
                print(f"{case}: training {kind}", flush=True)
                p = _train(case, spec, args.runs, kind)
            runs[kind] = p if (p / "metrics.json").exists() else None
        if runs["default"] is None:
            skipped.append(f"{case}: no finished default run folder in {args.runs} (pass --train)")
            if not (spec["data"] / "gt_mesh.ply").exists():
                continue
        print(f"{case}: measuring {runs['default']}", flush=True)
        rows.append(measure(case, spec, runs["default"], runs.get("truemesh"), args))
        common.print_table(rows, COLUMNS, HEADERS, digits=2)
    for s in skipped:
        print("skipped: " + s)
    common.write_result("appearance", rows, machine, summary=summary_of(rows), args=args, skipped=skipped,
                        settings={"neighbours": args.neighbours, "depth_tol": args.depth_tol,
                                  "true_mesh_set": TRUE_MESH_SET, "truth_edge": TRUTH_EDGE})


if __name__ == "__main__":
    main()
