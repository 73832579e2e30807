"""The NeRF fit as one stateful session, advanced with ``step()`` (the shape of
:class:`studio.nds.session.ReconstructionSession`, so that the CLI and the studio drive both).

Each iteration draws ``optim.rays`` training pixels among those whose rays meet the visual
hull (every other ray renders nothing), renders them through the occupancy grid and takes one
Adam step on

    ||C(r) - I(r)||^2  (background black)  +  opacity * (A(r) - M(r))^2,

``C`` the composited colour, ``A`` the accumulated opacity, ``I`` the photo and ``M`` the mask.
Why the opacity term and not only black: the photos' background is black, but so are the
satellite's shadowed parts and the dark backs of its solar arrays; colour alone cannot tell
those from empty space, the mask can. The masks also carve the occupancy grid's hull (LEO used
a silhouette loss beside the image loss too; a Huber loss on both there, here squared errors,
which PSNR scores).

Coordinates: the normalized space of :class:`studio.nds.snapshot.Normalization` (bounding box
centred at 0, longest half side 1); meshes and depths are exported in world units.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.locks import WaitAwareRLock
from studio.method import MessageLog, checked_lights, fused_adam, mean_light_camera
from studio.nerf.config import NerfConfig, nerf_config_from_dict, nerf_config_to_dict
from studio.nerf.field import RadianceField
from studio.nerf.mesh import extract_mesh
from studio.nerf.occupancy import OccupancyGrid, footprint
from studio.nerf.state import NerfRunState
from studio.nerf.render import FieldSnapshot, distortion, pixel_rays, render_rays
from studio.precision import PrecisionChoice, resolve_precision
from studio.profiling import Profiler
from studio.normalization import Normalization
from studio.overrides import with_settings

NERF_LOSS_TERMS = ("total", "color", "opacity", "psnr", "samples", "evaluated")
"""Recorded per iteration in ``NerfSession.history`` (besides "iteration"): the objective, its
two terms, the batch's PSNR over black, the samples coloured (kept after early termination)
and the density evaluations (of the termination pass), both per ray."""


class NerfError(RuntimeError):
    """The fit cannot start or go on (a clear message for the user)."""


@dataclass
class NerfStepResult:
    iteration: int
    views: list[int]
    losses: dict[str, float]
    seconds: float
    grid_updated: bool = False


def _adam(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """Instant-NGP's Adam (betas 0.9 / 0.99, eps 1e-15), fused where available."""
    return fused_adam(params, lr, betas=(0.9, 0.99), eps=1e-15, weight_decay=weight_decay)


class NerfSession(MessageLog):
    """One NeRF fit, advanced by :meth:`step`.

    Args:
        images: [N, H, W, 3] training images in [0, 1]; pixels outside the masks (mask 0) are
            taken as black, whatever the photo shows there.
        masks: [N, H, W] training masks.
        cameras: N training cameras (world units).
        bbox: [2, 3] object bounding box (world units).
        config: hyperparameters (a copy is kept).
        device: where to fit ("cpu", "cuda").
        log: where messages go.
        profile: record a hierarchical timing table (``profiler.table()``).
        light_dirs: [N, 3] unit directions towards each view's sun (world axes), when known;
            a colour input when ``config.lighting`` is "auto".
    """

    method = "nerf"

    def __init__(self, images: Tensor, masks: Tensor, cameras: Cameras, bbox: Tensor, config: NerfConfig | None = None,
                 device: str | torch.device = "cpu", log: Callable[[str], None] | None = None, profile: bool = False,
                 light_dirs: Tensor | None = None) -> None:
        self.config = config if config is not None else NerfConfig()  # the recipe, frozen (live values: self.state)
        self.device = torch.device(device)
        self.lock = WaitAwareRLock()  # re-entrant; knows whether a GUI thread waits (studio.locks)
        self.messages: list[str] = []
        self._log_fn = log
        self.profiler = Profiler(enabled=profile, sync=self.device.type == "cuda")
        cfg = self.config
        with self.profiler("setup"):
            self.bbox = torch.as_tensor(bbox, dtype=torch.float32)
            self.norm = Normalization.from_bbox(self.bbox)
            self.cameras_world = cameras.to(self.device, torch.float32)
            self.cameras = self.norm.cameras(self.cameras_world)
            self.masks = masks.to(self.device, torch.float32)
            # the colour target is the photo over black: a photo's background (DTU's table and
            # walls) lies outside the mask, where the field must stay empty (and the scoring
            # blackens it too); synthetic renders are black there already
            self.images = torch.where(self.masks[..., None] > 0, images.to(self.device, torch.float32), 0.0)
            self.n_views, self.H, self.W = self.images.shape[:3]
            # normalized size of a pixel at the box centre, median over the views
            self.pixel_footprint = float((self.cameras.centers.norm(dim=-1) / self.cameras.K[:, 0, 0]).median())
            self.step_size = cfg.march.step_pixels * self.pixel_footprint
            self.light_dirs = self._lights(light_dirs)
            cfg = self.config  # with the data's light switches
            # the precision the project resolves (recorded in config.json); the field runs in float32
            self.precision_choice: PrecisionChoice = resolve_precision("fp32", self.device)
            self.precision = self.precision_choice.precision
        self.log("precision fp32 (the radiance field always trains and renders in float32)")
        with self.profiler("visual hull"):
            box = self.norm.to_norm(self.bbox.to(self.device))
            self.grid = OccupancyGrid.over_box(box, cfg.occupancy.resolution, cfg.march.coarse_factor)
            self.grid.carve(self.cameras, self.masks, cfg.occupancy.hull_mask_dilation)
            n_hull = int(self.grid.hull.sum())
            if n_hull == 0:
                raise NerfError("the visual hull is empty: no cell of the bounding box projects into every mask "
                                "(check the camera convention and the bounding box)")
            fp = footprint(self.cameras, self.grid.centers(self.grid.hull.reshape(-1).nonzero()[:, 0]), self.grid.cell)
            self.pixels = fp.reshape(-1).nonzero()[:, 0]  # training rays: flat indices into N*H*W
            missed = float(((self.masks > 0.5) & ~fp).sum()) / max(1.0, float((self.masks > 0.5).sum()))
        self.log(f"occupancy grid {'x'.join(map(str, self.grid.shape))}, visual hull {n_hull} cells "
                 f"({100 * n_hull / self.grid.hull.numel():.1f}%), {len(self.pixels)} training rays "
                 f"({100 * len(self.pixels) / self.masks.numel():.1f}% of the pixels; {100 * missed:.2f}% of the mask pixels outside)")
        if cfg.field.density_bias is None:  # the young field absorbs initial_alpha per step
            self.config = cfg = with_settings(cfg, {"field.density_bias": math.log(-math.log1p(-cfg.march.initial_alpha) / self.step_size)})
        self.state = NerfRunState.from_config(cfg)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.field = RadianceField(cfg.grid, cfg.field, torch.Generator().manual_seed(cfg.seed)).to(self.device)
        self.optimizer = self._optimizer()
        self.iteration = 0
        self.history: dict[str, list[float]] = {k: [] for k in ("iteration",) + NERF_LOSS_TERMS}
        self.last_step_seconds = 0.0
        self.last_views: list[int] = []
        self._mesh: tuple[int, np.ndarray, np.ndarray] | None = None  # (iteration, V world, F)
        self.mesh_info: dict = {}

    @classmethod
    def from_dataset(cls, ds, config: NerfConfig | None = None, device: str | torch.device = "cpu",
                     log: Callable[[str], None] | None = None, profile: bool = False) -> "NerfSession":
        """A session on the training views of a :class:`~studio.data.Dataset` (its lights included)."""
        s = cls(ds.images, ds.masks, ds.cameras, ds.bbox, config, device, log, profile, ds.light_dirs)
        if s.light_dirs is not None:
            s.log(f"lighting: each view's sun direction (from {ds.light_source}) is a colour input")
        return s

    # ------------------------------------------------------------------ set-up
    def _lights(self, light_dirs: Tensor | None) -> Tensor | None:
        cfg = self.config
        if cfg.lighting not in ("auto", "object"):
            raise NerfError(f"lighting must be 'auto' or 'object', got {cfg.lighting!r}")
        if light_dirs is None or cfg.lighting == "object":
            if cfg.field.light_input:
                raise NerfError("field.light_input needs each view's sun direction, and "
                                + ("lighting is 'object'" if light_dirs is not None else "this dataset records none"))
            if cfg.field.normal_input is None:
                self.config = with_settings(cfg, {"field.normal_input": False})
            return None
        L = checked_lights(light_dirs, self.n_views, self.device, NerfError)
        # shading under a moving sun needs the surface's normal (unless set explicitly)
        normal = True if cfg.field.normal_input is None else cfg.field.normal_input
        self.config = with_settings(cfg, {"field.light_input": True, "field.normal_input": normal})
        return L

    def _optimizer(self) -> torch.optim.Adam:
        o = self.config.optim
        groups = [{"params": [self.field.encoding.table], "weight_decay": 0.0},
                  {"params": self.field.mlp_parameters(), "weight_decay": o.weight_decay}]
        return _adam(groups, o.lr)  # lr_at sets each step's

    # ------------------------------------------------------------------ state for viewers
    @property
    def light_camera(self) -> Tensor | None:
        """[3] the default light of novel views in camera axes (``studio.method.mean_light_camera``)."""
        return mean_light_camera(self.cameras, self.light_dirs)

    @property
    def polish_pending(self) -> bool:
        """Always False: the field has no separate shader polish."""
        return False

    @property
    def faces(self) -> Tensor:
        """[F, 3] int64 faces of the last extracted mesh (:meth:`mesh_world`), [0, 3] before one."""
        if self._mesh is None:
            return torch.zeros(0, 3, dtype=torch.int64)
        return torch.as_tensor(self._mesh[2], dtype=torch.int64)

    def lr_at(self, iteration: int) -> float:
        """Linear warm-up, then exponential decay from ``lr`` to ``lr_final`` at the last iteration."""
        st = self.state
        warm = min(1.0, (iteration + 1) / max(1, self.config.optim.lr_warmup))
        frac = min(1.0, iteration / max(1, st.iterations))
        return st.lr * warm * (st.lr_final / st.lr) ** frac

    def set_schedule(self, iterations: int | None = None, lr: float | None = None, lr_final: float | None = None) -> None:
        """Change the training's length or the learning-rate schedule's ends while the run goes."""
        with self.lock:
            if iterations is not None:
                self.state.iterations = int(iterations)
            if lr is not None:
                self.state.lr = float(lr)
            if lr_final is not None:
                self.state.lr_final = float(lr_final)

    def set_weight(self, key: str, value: float) -> None:
        """Set one loss weight (a float field of ``NerfLossConfig``)."""
        loss = self.state.loss
        names = [f.name for f in dataclasses.fields(loss) if isinstance(getattr(loss, f.name), (int, float))]
        if key not in names:
            raise ValueError(f"no NeRF loss weight {key!r}; weights: {', '.join(names)}")
        with self.lock:
            self.state.loss = dataclasses.replace(loss, **{key: float(value)})

    def snapshot(self, field: RadianceField | None = None) -> FieldSnapshot:
        """A consistent copy of the field and its grid that renders without holding the lock.
        ``field``: a copy of the field made by the caller (the studio's pooled one); default a
        fresh deep copy. The grid is copied here (its state_dict copies)."""
        with self.lock:
            grid = OccupancyGrid.from_state_dict(self.grid.state_dict(), self.device)
            m = self.config.march
            f = field if field is not None else copy.deepcopy(self.field).eval()
            return FieldSnapshot(f, grid, self.norm, self.step_size, self.light_camera, m.early_stop, m.alpha_min,
                                 normal_min_weight=m.normal_min_weight)

    def render(self, camera: Cameras, mode: str = "shaded", light_dir: Tensor | None = None) -> dict[str, np.ndarray]:
        return self.snapshot().render(camera, mode, light_dir=light_dir)

    def mesh_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Marching cubes of the current density (``studio.nerf.mesh``), world units:
        (V [V, 3] float32, F [F, 3] int32). Cached per iteration."""
        with self.lock:
            if self._mesh is None or self._mesh[0] != self.iteration:
                with self.profiler("marching cubes"):
                    V, F, info = extract_mesh(self.field, self.grid, self.cameras, self.masks, self.config.mesh,
                                              self.pixel_footprint, self.step_size, self.generator.initial_seed(),
                                              profiler=self.profiler)
                self.mesh_info = info
                mc = info["faces_marching_cubes"]
                dec = f" (decimated from {mc})" if mc > len(F) else ""
                self.log(f"mesh: {len(F)} faces{dec} at density {info['threshold']:.4g} (training-mask IoU {info['train_iou']:.4f}); "
                         f"{info['components_dropped']} of {info['components']} components dropped")
                self._mesh = (self.iteration, self.norm.to_world(torch.as_tensor(V)).numpy().astype(np.float32), F)
            return self._mesh[1].copy(), self._mesh[2].copy()

    # ------------------------------------------------------------------ the iteration
    def rays_per_batch(self) -> int:
        """The next batch's rays: ``optim.rays``, or with ``optim.samples`` the rays that make that
        many density evaluations at the mean of the last 10 iterations' evaluations per ray."""
        o = self.config.optim
        recent = self.history["evaluated"][-10:]
        if o.samples <= 0 or not recent:
            return o.rays if o.samples <= 0 else min(o.rays, max(o.min_rays, o.samples // 32))
        per_ray = max(1.0, sum(recent) / len(recent))
        return int(min(o.rays, max(o.min_rays, o.samples / per_ray)))

    def _batch(self) -> tuple[Tensor, ...]:
        n = self.rays_per_batch()
        pick = self.pixels[torch.randint(len(self.pixels), (n,), generator=self.generator).to(self.device)]
        hw = self.H * self.W
        view, pix = pick // hw, pick % hw
        uv = torch.stack([pix % self.W, pix // self.W], -1).float()
        o, d, _ = pixel_rays(self.cameras, view, uv)
        jitter = torch.rand(n, generator=self.generator).to(self.device)
        rgb = self.images.reshape(-1, 3)[pick]
        mask = self.masks.reshape(-1)[pick]
        light = None if self.light_dirs is None else self.light_dirs[view]
        return view, o, d, jitter, rgb, mask, light

    def step(self) -> NerfStepResult:
        """One Adam step on a batch of rays (and the occupancy update when it is due)."""
        with self.lock:
            t0 = time.perf_counter()
            prof = self.profiler
            cfg = self.config
            updated = False
            with prof("iteration"):
                oc = cfg.occupancy
                if self.iteration >= oc.warmup and self.iteration % oc.update_every == 0:
                    with prof("occupancy update"):
                        thr = -math.log1p(-oc.alpha_threshold) / self.step_size
                        self.grid.update(lambda x: self.field.density(x)[0], thr, oc.decay, oc.dilation, self.generator,
                                         oc.update_fraction, horizon=oc.horizon)
                    updated = True
                with prof("sampling rays"):
                    view, o, d, jitter, rgb, mask, light = self._batch()

                loss = self.state.loss

                def objective(out: dict[str, Tensor]) -> dict[str, Tensor]:
                    if loss.color == "huber":
                        color = torch.nn.functional.huber_loss(out["color"], rgb, delta=0.1)
                    else:
                        color = (out["color"] - rgb).square().mean()
                    opacity = (out["opacity"] - mask).square().mean()
                    mse = (out["color"] - rgb).detach().square().mean()
                    total = color + loss.opacity * opacity
                    if loss.distortion > 0:
                        dist = distortion(out["weights"], out["t"], self.step_size, out["ray"], len(rgb)).mean()
                        total = total + loss.distortion * dist
                    return {"total": total, "color": color, "opacity": opacity, "mse": mse}

                self.optimizer.zero_grad(set_to_none=False)  # the table's gradient stays allocated (HashGrid.forward)
                with prof("rendering and gradients"):
                    out = render_rays(self.field, self.grid, o, d, self.step_size, light, jitter, cfg.march.early_stop,
                                      cfg.march.alpha_min, loss_fn=objective, profiler=prof,
                                      normal_min_weight=cfg.march.normal_min_weight)
                terms = out["losses"]
                with prof("descent step"):
                    lr = self.lr_at(self.iteration)
                    for g in self.optimizer.param_groups:
                        g["lr"] = lr
                    if bool(torch.isfinite(terms["total"])):
                        self.optimizer.step()
            self.iteration += 1
            losses = {k: float(terms[k]) for k in ("total", "color", "opacity")}
            losses["psnr"] = -10 * math.log10(max(float(terms["mse"]), 1e-10))
            losses["samples"] = float(out["samples"]) / len(o)
            losses["evaluated"] = float(out["evaluated"]) / len(o)
            self.history["iteration"].append(self.iteration)
            for k in NERF_LOSS_TERMS:
                self.history[k].append(losses[k])
            self.last_views = torch.unique(view).tolist()
            self.last_step_seconds = time.perf_counter() - t0
            return NerfStepResult(self.iteration, self.last_views, losses, self.last_step_seconds, updated)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """A deep copy of everything needed to continue exactly (:meth:`load_state_dict`)."""
        with self.lock:
            return copy.deepcopy({
                "method": "nerf",
                "iteration": self.iteration,
                "field": {k: v.detach().cpu() for k, v in self.field.state_dict().items()},
                "optimizer": self.optimizer.state_dict(),
                "grid": self.grid.state_dict(),
                "history": {k: list(v) for k, v in self.history.items()},
                "generator": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(),
                "config": nerf_config_to_dict(self.config),
                "state": self.state.as_dict(),
            })

    def load_state_dict(self, s: dict, keep_settings: bool = True) -> None:
        """Continue from :meth:`state_dict` with this session's settings (a NeRF's config shapes
        its field and grid, so the saved one is never swapped in); the running state follows
        :meth:`NerfRunState.restore`. ``keep_settings`` is accepted for the mesh session's signature."""
        with self.lock:
            if s.get("method") != "nerf":
                raise NerfError("not a NeRF session state (a mesh run's session.pt?)")
            saved_config = nerf_config_from_dict(s["config"]) if isinstance(s.get("config"), dict) else self.config
            self.state = NerfRunState.restore(s, saved_config, self.config)
            self.field.load_state_dict(s["field"])
            self.optimizer = self._optimizer()
            self.optimizer.load_state_dict(s["optimizer"])
            self.grid = OccupancyGrid.from_state_dict(s["grid"], self.device)
            self.iteration = int(s["iteration"])
            self.history = {k: list(v) for k, v in s["history"].items()}
            for k in ("iteration",) + NERF_LOSS_TERMS:
                self.history.setdefault(k, [0.0] * len(self.history["iteration"]))
            self.generator.set_state(s["generator"])
            torch.set_rng_state(s["torch_rng"])
            self._mesh = None
