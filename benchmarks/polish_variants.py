"""Shader polishes of one trained mesh and shader, side by side: held-out quality against time.

    python benchmarks/polish_variants.py RUN [--variants "polish.epochs=10 polish.lr=2e-3" "polish.epochs=20" ...]

``RUN`` is a mesh run folder whose ``session.pt`` is at the end of training and not yet
polished: ``python -m studio reconstruct DATA --out RUN --holdout 8 --set polish.steps=0``
(plus the settings of the run to study), or a run folder copied at its pre-polish write. Each
variant (``section.field=value`` overrides applied on top of the run's own ``config.json``)
polishes a copy of that state and is scored on the run's held-out views by
``studio.evaluation.evaluate_run``, the code that scores ``reconstruct``'s runs; the mesh is the
same in every row, so the rows differ by the polish alone. Prints what it ran on, then per
variant IoU, PSNR and SSIM inside the mask, the polish steps and seconds.
"""

from __future__ import annotations

import os
import sys

# the package, not benchmarks/studio.py, must answer `import studio`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import studio  # noqa: E402

WAIT_POLICY = studio.spin_if_idle()  # as `python -m studio reconstruct` does

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def polish_variant(run: Path, sets: list[str], out: Path) -> dict:
    """Polish ``run``'s saved session with ``sets`` applied to its config; write and score ``out``."""
    from studio.nds.config import config_from_dict
    from studio.overrides import apply_overrides
    from studio.data import load_dataset
    from studio.evaluation import evaluate_run
    from studio.nds.session import ReconstructionSession
    from studio.runfolder import RunInfo, load_session_state, save_run

    meta = json.loads((run / "config.json").read_text())
    info = RunInfo(**{k: v for k, v in meta["run"].items() if k in RunInfo.__dataclass_fields__})
    cfg = apply_overrides(config_from_dict(meta["recon"]), sets)
    if cfg.polish.steps <= 0:
        cfg.polish.steps = 1000  # the run was trained with the polish off; a variant polishes
    ds = load_dataset(info.data, downscale=info.downscale, holdout=info.holdout, pixel_offset=info.pixel_offset)
    session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    session.load_state_dict(load_session_state(run))
    session.polished_at = None  # polish this state, whatever the saved run did
    if session.iteration < cfg.optim.iterations:
        raise SystemExit(f"{run / 'session.pt'}: iteration {session.iteration} of {cfg.optim.iterations}; train it to the end first")
    t0 = time.perf_counter()
    session.polish()
    seconds = time.perf_counter() - t0
    save_run(session, out, info, state=False)
    m = evaluate_run(out)
    return dict(iou=m["iou"], psnr=m["psnr"], ssim=m["ssim"], steps=session.polish_steps, seconds=seconds)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path, help="a run folder saved at the end of training, before any polish")
    ap.add_argument("--variants", nargs="+", default=["polish.epochs=10 polish.lr=2e-3", "polish.epochs=10 polish.lr=1e-3",
                                                      "polish.epochs=20 polish.lr=1e-3"],
                    help="each one quoted string of space-separated section.field=value overrides")
    ap.add_argument("--out", type=Path, default=None, help="keep the polished run folders here")
    args = ap.parse_args()
    from studio.precision import machine_line

    print(f"machine: {machine_line()}")
    print(f"{'variant':>40} {'IoU':>7} {'PSNR':>7} {'SSIM':>6} {'steps':>6} {'polish s':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out if args.out is not None else Path(tmp)
        for i, v in enumerate(args.variants):
            r = polish_variant(args.run, v.split(), root / f"variant{i}")
            print(f"{v:>40} {r['iou']:7.4f} {r['psnr']:7.2f} {r['ssim']:6.3f} {r['steps']:6d} {r['seconds']:9.1f}", flush=True)


if __name__ == "__main__":
    main()
