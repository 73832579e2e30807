"""Structure from motion with COLMAP (pycolmap): cameras from the texture, where there is texture.

The silhouette solver (:mod:`studio.poses.pipeline`) needs no texture but can be fooled by a
shape whose silhouettes a wrong motion explains as well (issue 34: DTU 65 at Dice loss 0.044 with
every camera wrong). On textured photos the field's standard tool registers the views in seconds
to a fraction of a degree. :func:`run_sfm` runs it on an :class:`~studio.poses.views.ImageSequence`:

1. **Images.** Each view's colour (RGBA views composited onto black: the colour under alpha 0 is
   undefined) is written to a scratch folder, with the mask, dilated by ``mask_dilation_px``, as
   COLMAP's feature mask (``<image>.png`` in ``mask_path``: zero pixels get no keypoints). Features
   on the background of a tumbling object (stars, the Earth) move with the camera, not with the
   object, and would pull the poses; on a fixed scene (DTU's table) they would help, hence the
   option.
2. **SIFT** extraction (pycolmap's CPU SIFT), then matching: exhaustive for short sequences,
   sequential (``sequential_overlap`` neighbours, quadratic) for long ones; geometric verification.
3. **Mapping**: COLMAP's incremental mapper (or GLOMAP's global one, ``mapper="global"``), with the
   intrinsics fixed (known ``K``: ``--fov`` or ``views/*_k.txt``) or refined (focal length only, a
   shared SIMPLE_PINHOLE camera, the principal point at the image centre).
4. **Conversion** (:func:`reconstruction_cameras`): COLMAP's ``cam_from_world`` is our
   ``X_cam = R X + t``; its principal point puts the centre of the top-left pixel at (0.5, 0.5),
   ours at (0, 0), hence the 0.5 subtracted (as :mod:`studio.data.layouts` reads COLMAP models).
   The largest model wins; the others are reported (which views, their relative rotations), not
   used.

The SfM frame is arbitrary (COLMAP fixes neither scale nor origin). :func:`object_frame` moves
the cameras into the frame the rest of the pipeline expects, the silhouette solver's: the object
(a tolerant visual hull of the masks under the SfM cameras) centred at the origin with bounding
radius 1; the same hull's reprojection Dice loss against the masks is a check that the texture
cannot fake (wrong cameras carve the hull away: silhouette coherence).

pycolmap is an optional extra (``pip install -e .[colmap]``), imported only here and only when
called: :func:`import_pycolmap` says what to install.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import imageio.v3 as iio
import numpy as np
import torch
import torch.nn.functional as Fnn

from studio.data.images import read_image, rgb
from studio.poses.views import ImageSequence

__all__ = ["SfMConfig", "SfMResult", "import_pycolmap", "object_frame", "reconstruction_cameras", "run_sfm"]

INSTALL_HINT = "pip install -e .[colmap]"


def import_pycolmap():
    """The pycolmap module, or ImportError naming the extra to install."""
    try:
        import pycolmap
    except ImportError as e:
        raise ImportError(f"structure from motion needs pycolmap, an optional extra: {INSTALL_HINT} ({e})") from e
    return pycolmap


@dataclass
class SfMConfig:
    """Settings of the COLMAP run (:func:`run_sfm`) and of accepting its result."""

    mapper: Literal["incremental", "global"] = "incremental"
    """COLMAP's incremental mapper, or GLOMAP's global one (pycolmap >= 3.12)."""
    matching: Literal["auto", "exhaustive", "sequential"] = "auto"
    """auto: exhaustive up to ``exhaustive_max_views`` views, else sequential."""
    exhaustive_max_views: int = 150
    """Above this many views, auto matching is sequential (exhaustive grows as N^2)."""
    sequential_overlap: int = 10
    """Sequential matching: each view with this many successors (and quadratic ones beyond)."""
    intrinsics: Literal["auto", "fixed", "refine"] = "auto"
    """auto: fixed when K is known (--fov, views/*_k.txt), refined otherwise."""
    mask_features: bool = True
    """Keypoints only inside the (dilated) masks: the background of a tumbling object does not move with it."""
    mask_dilation_px: int = 8
    """Dilation of the feature mask (keypoints on the outline are the object's too)."""
    max_features: int = 8192
    """SIFT keypoints per image at most."""
    min_features: int = 30
    """Median keypoints per view below which the views are called featureless (matching skipped)."""
    accept_fraction: float = 0.8
    """SfM is accepted when its largest model registers at least this fraction of the views ..."""
    accept_reprojection_px: float = 2.0
    """... with a mean reprojection error at most this (pixels) ..."""
    accept_mask_dice: float = 0.15
    """... and the masks' visual hull under its cameras explaining the masks to this Dice loss."""
    threads: int = -1
    """CPU threads of extraction, matching and mapping (-1: all)."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper (runs repeat exactly)."""


@dataclass
class SfMResult:
    """What COLMAP registered, in the order of the sequence's views.

    Attributes:
        names: view names.
        model: [N] index of the model that registered each view (0 = the largest), -1 for none.
        R, t, K: [N, 3, 3], [N, 3], [N, 3, 3] cameras of the largest model's views (``X_cam = R X + t``,
            SfM's arbitrary frame; NaN where unregistered); K in our pixel convention.
        models: per model (largest first): view indices, points, mean reprojection error (px),
            relative rotations ``R_j R_i^T`` of consecutive registered views (a partial model's
            constraint on the others).
        features: [N] SIFT keypoints per view.
        verified_pairs: image pairs that passed geometric verification.
        intrinsics: "fixed" or "refined" (and the focal length found).
        seconds: per stage.
        note: why nothing registered, when nothing did.
    """

    names: list[str]
    model: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    models: list[dict] = field(default_factory=list)
    features: np.ndarray | None = None
    verified_pairs: int = 0
    intrinsics: str = ""
    seconds: dict = field(default_factory=dict)
    note: str = ""

    @property
    def registered(self) -> np.ndarray:
        """[N] bool: registered by the largest model."""
        return self.model == 0

    @property
    def fraction(self) -> float:
        return float(self.registered.mean()) if len(self.model) else 0.0

    @property
    def reprojection_px(self) -> float:
        return float(self.models[0]["mean_reprojection_px"]) if self.models else math.inf

    def report(self) -> dict:
        """JSON-ready registration report: which view went where, and how well."""
        reg = self.registered
        return {
            "registered": int(reg.sum()),
            "views": len(self.names),
            "registered_views": [n for n, r in zip(self.names, reg) if r],
            "unregistered_views": [n for n, r in zip(self.names, reg) if not r],
            "models": [{k: v for k, v in m.items() if k != "relative_rotations"} | {"views": [self.names[i] for i in m["views"]]}
                       for m in self.models],
            "mean_reprojection_px": None if not self.models else round(self.reprojection_px, 4),
            "features_per_view": None if self.features is None else {
                "median": int(np.median(self.features)), "min": int(self.features.min()), "max": int(self.features.max())},
            "verified_pairs": int(self.verified_pairs),
            "intrinsics": self.intrinsics,
            "seconds": self.seconds,
            **({"note": self.note} if self.note else {}),
        }


# ================================================================================= running COLMAP
def _write_inputs(seq: ImageSequence, folder: Path, cfg: SfMConfig) -> tuple[Path, Path | None, list[str]]:
    """Colour images (and dilated feature masks) of every view for COLMAP; the image names."""
    img_dir, mask_dir = folder / "images", folder / "masks"
    img_dir.mkdir(parents=True)
    mask_dir.mkdir()
    names = []
    k = 2 * int(cfg.mask_dilation_px) + 1
    masks = Fnn.max_pool2d(seq.masks[:, None].float(), k, stride=1, padding=int(cfg.mask_dilation_px))[:, 0] if k > 1 else seq.masks
    for i, src in enumerate(seq.image_files):
        name = f"{i:05d}.png"  # the view order, whatever the input names
        a = read_image(src)
        colour = rgb(a)
        if seq.mask_files is None and a.shape[2] in (2, 4):
            colour = colour * a[..., -1:]  # onto black: the colour under alpha 0 is undefined
        iio.imwrite(img_dir / name, (np.clip(colour, 0, 1) * 255).round().astype(np.uint8))
        iio.imwrite(mask_dir / f"{name}.png", ((masks[i] > 0.5).numpy() * 255).astype(np.uint8))
        names.append(name)
    return img_dir, (mask_dir if cfg.mask_features else None), names


def reconstruction_cameras(rec, image_names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Our cameras of one pycolmap Reconstruction, in the order of ``image_names``.

    Returns:
        registered [N] bool, R [N, 3, 3], t [N, 3], K [N, 3, 3] (NaN where not registered; K with
        COLMAP's principal point moved by -0.5 px to our pixel-centre convention).
    """
    N = len(image_names)
    index = {n: i for i, n in enumerate(image_names)}
    reg = np.zeros(N, bool)
    R, t, K = np.full((N, 3, 3), np.nan), np.full((N, 3), np.nan), np.full((N, 3, 3), np.nan)
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        i = index.get(im.name)
        if i is None:
            continue
        P = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)  # [3, 4], X_cam = R X + t
        k = np.asarray(im.camera.calibration_matrix(), dtype=np.float64).copy()
        k[:2, 2] -= 0.5
        reg[i], R[i], t[i], K[i] = True, P[:, :3], P[:, 3], k
    return reg, R, t, K


def _model_summary(rec, reg: np.ndarray, R: np.ndarray) -> dict:
    idx = np.nonzero(reg)[0]
    rel = [(int(i), int(j), (R[j] @ R[i].T).tolist()) for i, j in zip(idx[:-1], idx[1:])]
    return {"views": idx.tolist(), "registered": int(len(idx)), "points": int(rec.num_points3D()),
            "mean_reprojection_px": round(float(rec.compute_mean_reprojection_error()), 4), "relative_rotations": rel}


def _reader_options(K: np.ndarray | None, fixed: bool, mask_dir: Path | None, H: int, W: int):
    """COLMAP's image reader: the camera model and its parameters (COLMAP's pixel convention), the feature masks."""
    pycolmap = import_pycolmap()
    reader = pycolmap.ImageReaderOptions()
    if fixed:
        reader.camera_model = "PINHOLE"
        k0 = K[0]
        reader.camera_params = ",".join(f"{v:.10g}" for v in (k0[0, 0], k0[1, 1], k0[0, 2] + 0.5, k0[1, 2] + 0.5))
    else:
        reader.camera_model = "SIMPLE_PINHOLE"
        if K is not None:  # a guess (--fov) to start the refinement from
            f0 = float(np.mean(K[:, [0, 1], [0, 1]]))
            reader.camera_params = f"{f0:.10g},{W / 2:.10g},{H / 2:.10g}"
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    return reader


def _extract_features(
    db_path: Path, img_dir: Path, mask_dir: Path | None, names: list[str], K: np.ndarray | None, fixed: bool,
    cfg: SfMConfig, H: int, W: int,
) -> np.ndarray:
    """SIFT keypoints of every image into the database (a camera per view when the fixed K differ); [N] their counts."""
    pycolmap = import_pycolmap()
    per_view = fixed and not np.allclose(K, K[:1], atol=1e-6)
    reader = _reader_options(K, fixed, mask_dir, H, W)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = cfg.threads
    ext.sift.max_num_features = cfg.max_features
    mode = pycolmap.CameraMode.PER_IMAGE if per_view else pycolmap.CameraMode.SINGLE
    pycolmap.extract_features(db_path, img_dir, image_names=names, camera_mode=mode, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        by_name = {im.name: im for im in db.read_all_images()}
        feats = np.array([db.num_keypoints_for_image(by_name[n].image_id) if n in by_name else 0 for n in names])
        if per_view:  # one camera per view, each with its own K
            for n, k in zip(names, K):
                cam = db.read_camera(by_name[n].camera_id)
                cam.params = [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]
                cam.has_prior_focal_length = True
                db.update_camera(cam)
    finally:
        db.close()
    return feats


def _match_features(db_path: Path, N: int, cfg: SfMConfig) -> int:
    """Match the N views' features (exhaustive or sequential) and verify them geometrically; the verified pairs."""
    pycolmap = import_pycolmap()
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = cfg.threads
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.seed
    sequential = cfg.matching == "sequential" or (cfg.matching == "auto" and N > cfg.exhaustive_max_views)
    if sequential:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.sequential_overlap
        pycolmap.match_sequential(db_path, matching_options=match, pairing_options=pairing,
                                  verification_options=verify, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(db_path, matching_options=match, verification_options=verify, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        return int(db.num_verified_image_pairs())
    finally:
        db.close()


def _map(db_path: Path, img_dir: Path, sparse: Path, fixed: bool, cfg: SfMConfig) -> dict:
    """COLMAP's incremental (or GLOMAP's global) mapper, intrinsics fixed or the focal length refined; its models."""
    pycolmap = import_pycolmap()
    sparse.mkdir(exist_ok=True)
    if cfg.mapper == "global":
        gopts = pycolmap.GlobalPipelineOptions()
        gopts.num_threads = cfg.threads
        gopts.random_seed = cfg.seed
        gopts.mapper.bundle_adjustment.refine_focal_length = not fixed
        gopts.mapper.bundle_adjustment.refine_extra_params = False
        return pycolmap.global_mapping(db_path, img_dir, sparse, gopts)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.threads
    opts.random_seed = cfg.seed
    opts.ba_refine_focal_length = not fixed
    opts.ba_refine_extra_params = False
    opts.ba_refine_principal_point = False
    opts.mapper.abs_pose_refine_focal_length = not fixed
    opts.mapper.abs_pose_refine_extra_params = False
    opts.min_model_size = 3
    return pycolmap.incremental_mapping(db_path, img_dir, sparse, opts)


def _unregistered(names: list[str], feats: np.ndarray, fixed: bool, seconds: dict) -> SfMResult:
    """The result before the mapper: no view registered (NaN cameras), the features counted."""
    N = len(names)
    intr = "fixed" if fixed else "refined (shared focal length, principal point at the centre)"
    return SfMResult(names=list(names), model=np.full(N, -1), R=np.full((N, 3, 3), np.nan), t=np.full((N, 3), np.nan),
                     K=np.full((N, 3, 3), np.nan), features=feats, intrinsics=intr, seconds=seconds)


def _collect_models(recs: dict, names: list[str], out: SfMResult, fixed: bool, prior: float) -> SfMResult:
    """``out`` with the models, largest first: which model registered each view, the largest's cameras."""
    recs = sorted(recs.values(), key=lambda r: -r.num_reg_images())
    model = np.full(len(names), -1)
    for m, rec in enumerate(recs):
        reg, R, t, Kr = reconstruction_cameras(rec, names)
        reg &= model < 0
        model[reg] = m
        out.models.append(_model_summary(rec, reg, R))
        if m == 0:
            out.R, out.t, out.K = R, t, Kr
            if not fixed and reg.any():
                out.intrinsics = f"refined: focal length {float(np.nanmean(Kr[reg][:, 0, 0])):.2f} px (start {prior:.1f})"
    out.model = model
    if not recs:
        out.note = "the mapper found no initial pair (too few matches or too little parallax)"
    return out


def run_sfm(
    seq: ImageSequence,
    K: np.ndarray | None,
    cfg: SfMConfig | None = None,
    log: Callable[[str], None] = print,
    workdir: Path | None = None,
) -> SfMResult:
    """Register the views of ``seq`` by COLMAP (see the module docstring).

    Args:
        seq: the views (colour + masks).
        K: [N, 3, 3] intrinsics (our pixel convention), fixed unless ``cfg.intrinsics == "refine"``
            (then their mean focal length starts the refinement), or None: a shared focal length
            refined from COLMAP's prior (1.2 x the larger image side).
        workdir: keep COLMAP's database and the models there (default: a temporary folder).

    Raises:
        ImportError: pycolmap is not installed (:func:`import_pycolmap`).
    """
    pycolmap = import_pycolmap()
    cfg = cfg or SfMConfig()
    N, H, W = len(seq), seq.height, seq.width
    fixed = K is not None and cfg.intrinsics != "refine"
    if cfg.intrinsics == "fixed" and K is None:
        raise ValueError("SfM intrinsics 'fixed' need K (--fov or views/*_k.txt)")
    pycolmap.logging.minloglevel = 2  # warnings and errors only; glog's info floods the console
    seconds: dict = {}
    with tempfile.TemporaryDirectory(prefix="studio-sfm-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(dir=tmp))
        t0 = time.perf_counter()
        img_dir, mask_dir, names = _write_inputs(seq, scratch, cfg)
        db_path = work / "database.db"
        db_path.unlink(missing_ok=True)
        feats = _extract_features(db_path, img_dir, mask_dir, names, K, fixed, cfg, H, W)
        seconds["extraction"] = round(time.perf_counter() - t0, 2)
        empty = _unregistered(seq.names, feats, fixed, seconds)
        if np.median(feats) < cfg.min_features:
            empty.note = (f"featureless: median {int(np.median(feats))} SIFT keypoints per view "
                          f"(< {cfg.min_features}){' inside the masks' if mask_dir is not None else ''}")
            log(f"sfm: {empty.note}; no matching")
            return empty

        t0 = time.perf_counter()
        empty.verified_pairs = _match_features(db_path, N, cfg)
        seconds["matching"] = round(time.perf_counter() - t0, 2)
        if empty.verified_pairs == 0:
            empty.note = "no image pair passed geometric verification"
            log(f"sfm: {empty.note}")
            return empty

        t0 = time.perf_counter()
        recs = _map(db_path, img_dir, work / "sparse", fixed, cfg)
        seconds["mapping"] = round(time.perf_counter() - t0, 2)

    prior = float(np.mean(K[:, [0, 1], [0, 1]])) if K is not None else 1.2 * max(W, H)
    out = _collect_models(recs, names, empty, fixed, prior)
    log(f"sfm: {int((out.model == 0).sum())} of {N} views registered in the largest of {len(out.models)} model(s)"
        + (f", mean reprojection error {out.reprojection_px:.3f} px" if out.models else f": {out.note}"))
    return out


# ==================================================================================== output frame
def object_frame(
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    masks: torch.Tensor,
    hull_resolution: int = 64,
    dilation_px: float = 2.0,
    outlier_views: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Move SfM cameras into the silhouette solver's frame: the object centred at 0, radius 1.

    The object is the masks' tolerant visual hull (:func:`studio.poses.models.soft_visual_hull`)
    inside the box that :func:`studio.data.bbox.estimate_bbox` finds from masks and cameras.

    Args:
        R, t, K: [N, 3, 3], [N, 3], [N, 3, 3] registered cameras, any similarity frame.
        masks: [N, H, W] their silhouettes.

    Returns:
        R, t [N, 3, 3], [N, 3] in the object frame; the hull's V [V, 3], F [F, 3] in it; and the
        [N] Dice loss of the hull's silhouettes against the masks (silhouette coherence: small
        when the cameras are right, large when a wrong motion carves the hull away).

    Raises:
        ValueError: masks and cameras disagree (no hull).
    """
    from studio.cameras import Cameras
    from studio.data.bbox import estimate_bbox
    from studio.poses.models import soft_visual_hull
    from studio.poses.silhouettes import SilhouetteRenderer, dice_loss

    N, H, W = masks.shape
    assert R.shape == (N, 3, 3) and t.shape == (N, 3) and K.shape == (N, 3, 3), (R.shape, t.shape, K.shape)
    Kt = torch.as_tensor(K, dtype=torch.float32)
    bbox = estimate_bbox(Cameras(Kt, torch.as_tensor(R), torch.as_tensor(t), W, H), masks, dilate_px=2).double().numpy()
    c = 0.5 * (bbox[0] + bbox[1])
    s = 0.5 * float(np.linalg.norm(bbox[1] - bbox[0]))

    def move(c_: np.ndarray, s_: float, R_: np.ndarray, t_: np.ndarray) -> np.ndarray:
        """t of the frame X' = (X - c_) / s_: X_cam / s_ = R X' + (t + R c_) / s_."""
        return (t_ + np.einsum("nij,j->ni", R_, c_)) / s_

    t1 = move(c, s, R, t)
    Rt = torch.as_tensor(R, dtype=torch.float32)
    V, F = soft_visual_hull(Rt, torch.as_tensor(t1, dtype=torch.float32), Kt, masks.float(), 1.2, hull_resolution,
                            dilation_px, outlier_views)
    Vd = V.double().numpy()
    mid = 0.5 * (Vd.min(0) + Vd.max(0))
    r = float(np.linalg.norm(Vd - mid, axis=1).max())
    t2 = move(mid, r, R, t1)
    V2 = (Vd - mid) / r
    renderer = SilhouetteRenderer(torch.as_tensor(V2, dtype=torch.float32), F)
    t2t = torch.as_tensor(t2, dtype=torch.float32)
    dice = np.zeros(N)
    with torch.no_grad():
        for b in range(0, N, 8):  # a few views at a time: full-resolution silhouettes
            sl = slice(b, b + 8)
            dice[sl] = dice_loss(renderer(Rt[sl], t2t[sl], Kt[sl], (H, W)), masks[sl].float()).double().numpy()
    return R.copy(), t2, V2, F.numpy(), dice
