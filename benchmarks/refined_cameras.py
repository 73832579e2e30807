"""How far a mesh run's training cameras are from a calibration, before and after the run refined them.

    python benchmarks/refined_cameras.py RUN RECOVERED CALIBRATED [--holdout 8]

``RUN``: a mesh run folder (its ``session.pt`` holds ``camera_delta``, the per-view corrections of
``studio/nds/camera_refine.py``) trained on the dataset ``RECOVERED`` (cameras from ``studio
poses``); ``CALIBRATED``: the same views with the calibration's cameras (``poses_colmap.py``
writes both, ``CASE-calibrated`` and ``CASE-calibrated-views``). Each trajectory is scored against
the calibration after its own similarity alignment (``studio.poses.rotations.align_trajectory``,
``pose_errors``: rotation in degrees, camera centre in % of the camera distance): the training
cameras as recovered, as refined, and the held-out cameras as recovered, in the refined frame.
Whether the refinement brings the cameras to the calibration, or the mesh fits them where they are.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import common  # noqa: F401  (first: the repository root on sys.path)
import numpy as np


def errors(R, t, R_true, t_true, sim=None) -> dict:
    from studio.poses.rotations import align_trajectory, pose_errors

    R, t, R_true, t_true = (np.asarray(x, dtype=np.float64) for x in (R, t, R_true, t_true))
    sim = align_trajectory(R, t, R_true, t_true) if sim is None else sim
    e = pose_errors(R, t, R_true, t_true, sim)
    per = np.asarray(e["per_view_rotation_deg"])
    return {"rot_mean": float(per.mean()), "rot_median": float(np.median(per)), "rot_max": float(per.max()),
            "trans_pct": float(e["translation_error_pct"]["mean"]), "per_view": per, "sim": sim}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("recovered", type=Path)
    ap.add_argument("calibrated", type=Path)
    ap.add_argument("--holdout", type=int, default=8)
    args = ap.parse_args()

    import torch

    from studio.data import load_dataset
    from studio.nds.camera_refine import corrected, to_world
    from studio.normalization import Normalization

    state = torch.load(args.run / "session.pt", weights_only=False, map_location="cpu")
    if state.get("camera_delta") is None:
        raise SystemExit(f"error: {args.run / 'session.pt'}: no camera corrections (a run with optim.lr_cameras = 0)")
    rec, cal = load_dataset(args.recovered, holdout=args.holdout), load_dataset(args.calibrated, holdout=args.holdout)
    if rec.cameras.R.shape != cal.cameras.R.shape:
        raise SystemExit(f"error: {args.recovered} and {args.calibrated} hold different views")
    norm = Normalization.from_bbox(rec.bbox)
    refined = to_world(corrected(norm.cameras(rec.cameras), state["camera_delta"].float()), norm)
    T = cal.cameras
    before = errors(rec.cameras.R, rec.cameras.t, T.R, T.t)
    after = errors(refined.R, refined.t, T.R, T.t)
    rows = [("training, as recovered", before), ("training, refined", after)]
    if rec.heldout is not None:
        rows.append(("held-out, as recovered (refined frame)",
                     errors(rec.heldout.cameras.R, rec.heldout.cameras.t, cal.heldout.cameras.R, cal.heldout.cameras.t,
                            sim=after["sim"])))
    print(f"{'cameras':<40} {'rot mean':>8} {'median':>7} {'max':>6} {'centre %':>8}")
    for name, e in rows:
        print(f"{name:<40} {e['rot_mean']:>8.3f} {e['rot_median']:>7.3f} {e['rot_max']:>6.3f} {e['trans_pct']:>8.3f}")
    moved = (after["per_view"] - before["per_view"])
    print(f"per training view, change of the rotation error: mean {moved.mean():+.3f} deg, "
          f"{int((moved < 0).sum())} of {len(moved)} views closer to the calibration")
    d = state["camera_delta"].float()
    print(f"corrections: rotation {np.degrees(d[:, :3].norm(dim=1).mean().item()):.3f} deg mean, "
          f"translation {d[:, 3:].norm(dim=1).mean().item():.4f} normalized units mean")


if __name__ == "__main__":
    main()
