"""``python -m studio info DATA``: what a dataset folder holds and what it lacks."""

from __future__ import annotations

import sys
from pathlib import Path

from studio.data.bbox import mask_coverage
from studio.data.dataset import DatasetError
from studio.data.loaders import load_dataset

FORMAT_NAMES = {
    "nds": "NDS (views/*.png + _k/_r/_t.txt)",
    "idr": "IDR / NeuS (image/, mask/, cameras npz)",
    "blender": "NeRF-synthetic / Blender (transforms json)",
    "colmap": "COLMAP text model (cameras.txt, images.txt, images/)",
}


def _fmt_vec(v) -> str:
    return "(" + ", ".join(f"{float(x):.4g}" for x in v) + ")"


def run_info(path: Path) -> int:
    """Print the detected format, view count, resolution, bounding box and what is missing.

    Returns the exit code: 0, or 2 after printing ``error: <message>`` to stderr when the
    dataset is malformed.
    """
    try:
        ds = load_dataset(path)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    fg = ds.masks > 0.5
    nonempty = int(fg.flatten(1).any(1).sum())
    cov = mask_coverage(ds.cameras, ds.masks, ds.bbox)
    lo, hi = ds.bbox[0], ds.bbox[1]
    centres = ds.cameras.centers
    dist = (centres - 0.5 * (lo + hi)).norm(dim=1)
    bbox_note = ds.bbox_source
    if ds.bbox_source.startswith("estimated"):
        bbox_note += " (no bbox.txt)"
    lines = [
        f"dataset: {ds.root}",
        f"format: {FORMAT_NAMES.get(ds.format, ds.format)}",
        f"views: {len(ds)}" + (f" ({ds.names[0]} .. {ds.names[-1]})" if len(ds) > 1 else f" ({ds.names[0]})"),
        f"resolution: {ds.width}x{ds.height}",
        f"masks: {nonempty}/{len(ds)} non-empty, foreground {100 * float(fg.float().mean()):.1f}% of pixels",
        f"bbox: min {_fmt_vec(lo)} max {_fmt_vec(hi)} size {_fmt_vec(hi - lo)}",
        f"bbox: {bbox_note}",
        f"bbox covers {100 * float(cov.mean()):.2f}% of mask pixels"
        f" (worst view {100 * float(cov.min()):.2f}%)",
        f"camera distance to bbox centre: {float(dist.min()):.4g} .. {float(dist.max()):.4g}",
        f"ground truth mesh: {ds.gt_mesh.name if ds.gt_mesh else 'none'}",
        f"poses.json: {ds.poses_json.name if ds.poses_json else 'none'}",
        f"lighting: {'per-view sun direction from ' + ds.light_source + ' (a shader input)' if ds.light_dirs is not None else 'not recorded (object-fixed, as NDS)'}",
    ]
    if nonempty < len(ds):
        empty = [n for n, e in zip(ds.names, fg.flatten(1).any(1).tolist()) if not e]
        more = " ..." if len(empty) > 8 else ""
        lines.append(f"warning: empty mask in {len(empty)} views: {', '.join(empty[:8])}{more}")
    if float(cov.min()) < 0.999:
        lines.append("warning: the bbox does not cover every mask pixel; the object may be cut off")
    print("\n".join(lines))
    return 0
