"""Scoring and rendering of finished runs (``studio evaluate`` and ``studio render``)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from studio.cameras import Cameras
from studio.metrics import error_map, mask_iou, psnr, ssim, surface_metrics
from studio.nds.snapshot import RenderSnapshot
from studio.normalization import Normalization
from studio.runfolder import Run, RunError, RunFolder, load_run


def snapshot_of(run: Run, device: str = "cpu", precision: str | None = None) -> RenderSnapshot:
    """The run's mesh and shader, ready to render; shading in ``precision`` (default: what the
    run asked for, ``optim.precision``, resolved for this machine as training resolves it, so
    that ``evaluate``, ``render`` and the benchmarks score alike)."""
    precision = run.precision if precision is None else precision
    V = run.norm.to_norm(torch.tensor(run.vertices, dtype=torch.float32)).to(device)
    F = torch.tensor(run.faces, dtype=torch.int64, device=device)
    shader = run.shader.to(device).eval() if run.shader is not None else None
    return RenderSnapshot(V, F, shader, run.norm, precision, run.light_camera)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def view_metrics(pred: dict, image: np.ndarray, mask: np.ndarray) -> dict:
    """IoU of the silhouettes; PSNR and SSIM of the shaded image inside the true mask; and
    ``ssim_full``, LEO's image SSIM: the whole rendering (black background) against the whole
    true image with its background set to black."""
    m = mask > 0.5
    true_black = image * m[..., None]
    return {
        "iou": mask_iou(pred["mask"], m),
        "psnr": psnr(pred["image"], true_black, m),
        "ssim": ssim(pred["image"] * m[..., None], true_black, m),
        "ssim_full": ssim(pred["image"], true_black),
    }


METRIC_KEYS = ("iou", "psnr", "ssim", "ssim_full")


def scored_views(snap: RenderSnapshot, views) -> Iterator[tuple[dict, dict]]:
    """Render every view of the dataset ``views`` shaded, with its own light, and score it against
    its photo and mask: yields (``RenderSnapshot.render`` result, :func:`view_metrics`) per view."""
    for i in range(len(views)):
        pred = snap.render(views.cameras[i], "shaded", light_dir=views.light_dir(i))
        yield pred, view_metrics(pred, views.images[i].numpy(), views.masks[i].numpy())


def mean_metrics(per_view: list[dict], keys=METRIC_KEYS) -> dict[str, float]:
    """The mean of each score over views, leaving out a view's NaN (a view whose true mask is
    empty has no PSNR inside it); NaN when no view has one. ``evaluate`` and the studio's
    held-out plot both average with this."""
    out = {}
    for k in keys:
        vals = [float(v[k]) for v in per_view if k in v and math.isfinite(float(v[k]))]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def error_panel(true: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[H, 3W, 3] uint8: true | rendered | error (:func:`studio.metrics.error_map`, the studio's
    colouring, inside the true mask); ``true``, ``pred`` [H, W, 3] in [0, 1], ``mask`` [H, W]."""
    return _to_u8(np.concatenate([true, pred, error_map(pred, true, mask)], 1))


def mesh_iou(vertices: np.ndarray, faces: np.ndarray, norm: Normalization, views, device: str = "cpu") -> float:
    """Mean IoU over the dataset ``views`` of the mesh's ray-cast silhouettes (vertices [V, 3] in
    world units, faces [F, 3]) against their true masks: ``iou`` for a NeRF run's ``mesh.ply``."""
    if len(faces) == 0:
        return 0.0
    V = norm.to_norm(torch.as_tensor(np.asarray(vertices), dtype=torch.float32)).to(device)
    snap = RenderSnapshot(V, torch.as_tensor(np.asarray(faces), dtype=torch.int64, device=device), None, norm)
    return float(np.mean([mask_iou(snap.render(views.cameras[i], "mask")["mask"], views.masks[i].numpy() > 0.5)
                          for i in range(len(views))]))


def run_and_snapshot(run_dir: Path, device: str = "cpu", need_model: bool = True):
    """A run folder of either method: (its ``Run`` record with mesh.ply and config.json, and
    what renders it -- the mesh + shader ``RenderSnapshot``, or a NeRF run's field
    (``studio.nerf``: its ``FieldSnapshot``, the same contract); None when ``need_model`` is
    False and the folder has no model."""
    from studio.nerf.run import is_nerf_run

    if is_nerf_run(run_dir):
        from studio.nerf.run import load_nerf_run

        run = load_run(run_dir, need_shader=False)
        return run, load_nerf_run(run_dir, device)[0]
    run = load_run(run_dir, need_shader=need_model)
    return run, snapshot_of(run, device)


def textured_of(run_dir: Path, device: str = "cpu"):
    """The run folder's textured mesh (``mesh.glb``) with its full appearance (``appearance.pt``:
    the view term and the sun's shading), or None when the run has no texture."""
    from studio.texture.export import load_appearance, load_textured_mesh

    folder = RunFolder(run_dir)
    glb = folder.path(RunFolder.GLB)
    if not glb.is_file():
        return None
    try:
        mesh, app = load_textured_mesh(glb, device)
        if folder.path(RunFolder.APPEARANCE).is_file():
            app = load_appearance(folder.path(RunFolder.APPEARANCE), device)
    except (ValueError, OSError) as e:
        raise RunError(str(e).splitlines()[0]) from None
    return mesh, app


def textured_render(textured, camera: Cameras, light_dir: torch.Tensor | None = None) -> dict[str, np.ndarray]:
    """One view of a textured mesh in ``RenderSnapshot.render``'s contract: {"image" [H, W, 3]
    over black, "mask" [H, W] bool (pixel-centre coverage), "coverage" [H, W]}; ``light_dir``:
    towards the sun, world axes (a lit appearance; None: its albedo unshaded)."""
    from studio.texture.fit import render_textured

    mesh, app = textured
    light = None if light_dir is None or app.lighting is None else light_dir.reshape(1, 3).to(mesh.vertices)
    img, cov = render_textured(mesh, app, camera, light)
    _, hard = render_textured(mesh, app, camera, light, antialiased=False)
    return {"image": img[0].cpu().numpy(), "mask": hard[0].cpu().numpy() > 0.5, "coverage": cov[0].cpu().numpy()}


def cameras_refined(config: dict) -> bool:
    """Whether a mesh run's ``config.json`` records camera corrections trained with the mesh."""
    return float(((config.get("recon") or {}).get("optim") or {}).get("lr_cameras") or 0.0) > 0


def evaluate_run(
    run_dir: Path, data: Path | None = None, gt_mesh: Path | None = None, samples: int = 100_000, device: str = "cpu",
    align_poses: bool = False, align_steps: int | None = None,
) -> dict:
    """Write ``metrics.json`` and ``heldout.png`` into the run folder and return the metrics.

    A run with a texture (``mesh.glb``) is scored twice, neurally and textured: the keys
    ``psnr``, ``ssim``, ... and ``psnr_textured``, ``ssim_textured``, ...; ``heldout.png``'s
    rows are then true | neural | error | textured.

    ``align_poses``: each view is scored a second time after its camera alone was fitted to its
    photo through the frozen mesh and shader (:mod:`studio.nds.pose_align`, the test-time pose
    optimization of methods that recover cameras): the keys ``psnr_aligned``, ... and
    ``pose_alignment`` (the corrections' mean and largest angle and shift). A mesh run's only;
    always on for a run that refined its cameras (``optim.lr_cameras`` > 0)."""
    from studio.data import load_dataset

    run, snap = run_and_snapshot(run_dir, device)
    data = Path(data) if data is not None else (Path(run.data) if run.data else None)
    if data is None:
        raise RunError(f"{Path(run_dir) / 'config.json'}: no dataset recorded; pass --data")
    ds = load_dataset(data, downscale=run.downscale, holdout=run.holdout, pixel_offset=run.pixel_offset)
    views = ds.heldout if ds.heldout is not None else ds
    textured = textured_of(run_dir, device)
    # a run that refined its training cameras is scored aligned too: its held-out cameras did not move
    align_poses = align_poses or (isinstance(snap, RenderSnapshot) and cameras_refined(run.config))
    if align_poses and not isinstance(snap, RenderSnapshot):
        raise RunError(f"{run_dir}: --align-poses needs a mesh run (a mesh and its shader); this is a NeRF run")
    per_view, per_tex, per_al, changes, panels = [], [], [], [], []
    for i, (pred, view_scores) in enumerate(scored_views(snap, views)):
        per_view.append(view_scores)
        img, m = views.images[i].numpy(), views.masks[i].numpy()
        if align_poses:
            al_scores, change = _aligned_scores(snap, views, i, align_steps)
            per_al.append(al_scores)
            changes.append(change)
        tex = None
        if textured is not None:  # the textured mesh, scored the same way
            tex = textured_render(textured, views.cameras[i], views.light_dir(i))
            per_tex.append(view_metrics(tex, img, m))
        if len(panels) < 8:
            panel = error_panel(img * (m[..., None] > 0.5), pred["image"], m)
            if tex is not None:
                panel = np.concatenate([panel, _to_u8(tex["image"])], 1)
            panels.append(panel)
    metrics: dict = mean_metrics(per_view)
    if per_tex:
        metrics.update({f"{k}_textured": v for k, v in mean_metrics(per_tex).items()})
    if per_al:
        metrics.update({f"{k}_aligned": v for k, v in mean_metrics(per_al).items()})
        metrics["pose_alignment"] = _alignment_summary(changes, views.cameras)
    if not isinstance(snap, RenderSnapshot):  # a NeRF run: its mesh.ply's silhouettes as well
        metrics["mesh_iou"] = mesh_iou(run.vertices, run.faces, run.norm, views, device)
    metrics["views"] = len(views)
    metrics["heldout"] = ds.heldout is not None
    metrics["faces"] = int(len(run.faces))
    gt = gt_mesh if gt_mesh is not None else ds.gt_mesh
    if gt is not None:
        import trimesh

        g = trimesh.load(gt, force="mesh", process=False)
        metrics.update(surface_metrics(run.vertices, run.faces, np.asarray(g.vertices), np.asarray(g.faces), samples))
    metrics["per_view"] = [{"name": views.names[i], **per_view[i],
                            **({f"{k}_textured": v for k, v in per_tex[i].items()} if per_tex else {}),
                            **({f"{k}_aligned": v for k, v in per_al[i].items()} if per_al else {}),
                            **({"alignment": changes[i]} if changes else {})}
                           for i in range(len(views))]
    folder = RunFolder(run_dir)
    folder.write_metrics(metrics)
    if panels:
        folder.write_image(RunFolder.HELDOUT, np.concatenate(panels, 0))
    return {k: v for k, v in metrics.items() if k != "per_view"}


def _aligned_scores(snap: RenderSnapshot, views, i: int, steps: int | None) -> tuple[dict, dict]:
    """View ``i``'s scores after its camera was aligned to its photo, and the correction."""
    from studio.nds.pose_align import AlignConfig, align_camera

    cfg = AlignConfig() if steps is None else AlignConfig(steps=steps)
    light = views.light_dir(i)
    cam, change = align_camera(snap, views.cameras[i], views.images[i], views.masks[i], light, cfg)
    pred = snap.render(cam, "shaded", light_dir=light)
    return view_metrics(pred, views.images[i].numpy(), views.masks[i].numpy()), change


def _alignment_summary(changes: list[dict], cameras: Cameras) -> dict:
    """The test-time corrections: angle (degrees) and centre shift (% of the mean camera distance
    to the origin of the dataset's frame, and world units), mean and largest."""
    rot = np.array([c["rotation_deg"] for c in changes])
    sh = np.array([c["translation"] for c in changes])
    dist = float(cameras.centers.double().norm(dim=-1).mean())
    return {"rotation_deg_mean": float(rot.mean()), "rotation_deg_max": float(rot.max()),
            "translation_mean": float(sh.mean()), "translation_max": float(sh.max()),
            "translation_pct_mean": float(100 * sh.mean() / dist) if dist > 0 else float("nan")}


def orbit_cameras(cameras: Cameras, bbox: torch.Tensor, n: int) -> Cameras:
    """``n`` cameras on a circle around the box centre, at the dataset's mean distance and
    elevation, with the dataset's mean up direction and first camera's intrinsics."""
    c = (bbox[0] + bbox[1]) / 2
    centers = cameras.centers
    up = -cameras.R[:, 1, :].mean(0)  # image-up (-y) in world coordinates, averaged
    up = up / up.norm()
    rel = centers - c
    dist = rel.norm(dim=1).mean()
    h = (rel @ up).mean()  # mean height above the centre along up
    # orthonormal basis of the orbit plane
    a = rel[0] - (rel[0] @ up) * up
    a = a / a.norm()
    b = torch.cross(up, a, dim=0)
    r = torch.sqrt(torch.clamp(dist**2 - h**2, min=1e-8))
    ang = torch.linspace(0, 2 * math.pi, n + 1)[:-1]
    eyes = c + h * up + r * (torch.cos(ang)[:, None] * a + torch.sin(ang)[:, None] * b)
    return Cameras.look_at(eyes, c, up, cameras.K[0], cameras.width, cameras.height)


def render_command(args) -> int:
    from studio.data import load_dataset

    src = Path(args.source)
    snap = None
    if args.mode == "textured":
        return _render_textured(args, src)
    if src.is_dir():
        run, snap = run_and_snapshot(src, args.device, need_model=args.mode == "shaded")
        data = args.data or (Path(run.data) if run.data else None)
    else:
        if args.mode == "shaded":
            raise RunError(f"{src}: --mode shaded needs a run folder (mesh.ply + shader.pt), not a mesh file")
        import trimesh

        if not src.exists():
            raise RunError(f"{src}: no such mesh file")
        try:
            m = trimesh.load(src, force="mesh", process=False)
        except Exception as e:  # trimesh raises many types
            raise RunError(f"{src}: unreadable mesh ({type(e).__name__}: {e})") from None
        if len(m.faces) == 0:
            raise RunError(f"{src}: the mesh has no faces")
        V = np.asarray(m.vertices, dtype=np.float32)
        norm = Normalization.from_bbox(torch.tensor(np.stack([V.min(0), V.max(0)])))
        run = Run(src, V, np.asarray(m.faces, dtype=np.int64), None, norm, {})
        data = args.data
    if data is None:
        raise RunError("render: pass --data DATA (whose cameras to render)")
    offset = run.pixel_offset if args.pixel_offset is None else args.pixel_offset
    ds = load_dataset(data, downscale=args.downscale, pixel_offset=offset)
    snap = snap if snap is not None else snapshot_of(run, args.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.orbit:
        cams = orbit_cameras(ds.cameras, ds.bbox, args.orbit)
        frames = [_to_u8(snap.render(cams[i], args.mode)["image"]) for i in range(len(cams))]
        path = out / "orbit.mp4"
        try:
            _write_video(path, frames)
        except Exception as e:  # no ffmpeg: fall back to a GIF
            path = out / "orbit.gif"
            iio.imwrite(path, np.stack(frames), duration=1000 / 24, loop=0)
            print(f"note: MP4 writing failed ({e}); wrote a GIF")
        print(f"wrote {path} ({len(frames)} frames)")
        return 0
    for i in range(len(ds)):
        r = snap.render(ds.cameras[i], args.mode, light_dir=ds.light_dir(i))  # each view under its own sun, as evaluate does
        name = ds.names[i]
        if args.mode == "mask":
            iio.imwrite(out / f"{name}.png", (r["mask"] * 255).astype(np.uint8))
        else:
            iio.imwrite(out / f"{name}.png", _to_u8(r["image"]))
    print(f"wrote {len(ds)} {args.mode} images to {out}")
    return 0


def _render_textured(args, src: Path) -> int:
    """``render RUN --mode textured``: the run's textured mesh (mesh.glb + appearance.pt), no shader."""
    from studio.data import load_dataset

    if not src.is_dir():
        raise RunError(f"{src}: --mode textured needs a run folder with mesh.glb")
    textured = textured_of(src, args.device)
    if textured is None:
        raise RunError(f"{src / RunFolder.GLB}: missing (the run has no texture; see config texture.enabled)")
    run = load_run(src, need_shader=False)
    data = args.data or (Path(run.data) if run.data else None)
    if data is None:
        raise RunError("render: pass --data DATA (whose cameras to render)")
    offset = run.pixel_offset if args.pixel_offset is None else args.pixel_offset
    ds = load_dataset(data, downscale=args.downscale, pixel_offset=offset)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i in range(len(ds)):
        r = textured_render(textured, ds.cameras[i], ds.light_dir(i))
        iio.imwrite(out / f"{ds.names[i]}.png", _to_u8(r["image"]))
    print(f"wrote {len(ds)} textured images to {out}")
    return 0


def _write_video(path: Path, frames: list[np.ndarray]) -> None:
    import imageio.v2 as iio2

    with iio2.get_writer(path, fps=24, codec="libx264", quality=8, macro_block_size=1) as w:
        for f in frames:
            w.append_data(f)
