"""The NDS optimization as one stateful session, advanced with ``step()``.

The session owns the mesh (base vertices + per-vertex offsets), the neural shader, both
optimizers, the remesh schedule and the iteration counter. Hyperparameters live in
:class:`ReconConfig` (plain dataclasses, tyro-parsable); running state lives on the session.
Everything that touches the model takes ``session.lock``, so a viewer thread may change loss
weights, learning rates or the schedule between steps, and read a consistent snapshot.

Coordinates: like NDS, the optimization runs in a normalized space where the dataset's
bounding box becomes a cube centred at 0 with half side 1 (uniform scale, so angles and the
cameras' intrinsics are unchanged). Exported meshes are mapped back to world units.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from studio.cameras import Cameras
from studio.nds.config import ReconConfig, config_from_dict
from studio.nds.camera_refine import CameraCorrections, for_dataset, recentre_
from studio.nds.state import MeshRunState
from studio.overrides import config_to_dict, with_settings
from studio.geometry import MeshTopology, face_cross, mean_edge_length, safe_remesh, vertex_normals
from studio.geometry.visual_hull import load_init_mesh, sphere_mesh, visual_hull
from studio.locks import WaitAwareRLock
from studio.method import MessageLog, checked_lights, fused_adam, mean_light_camera
from studio.nds.losses import (
    LossWeights,
    edge_length_loss,
    laplacian_loss,
    mask_loss,
    normal_consistency_loss,
    sample_subset,
    shading_loss,
)
from studio.nds.polish import cosine_lr, gbuffer_samples, polish_step_count
from studio.precision import PrecisionChoice, resolve_precision
from studio.profiling import Profiler
from studio.render import antialias, face_neighbors, interpolate_packed, rasterize
from studio.nds.shader import NeuralShader, shade
from studio.nds.snapshot import LOSS_TERMS, RenderSnapshot
from studio.normalization import Normalization


_GOOD_STATE_EVERY = 50  # iterations between copies of the last good state (for roll-backs)


class ReconstructionError(RuntimeError):
    """The optimization cannot go on (a clear message for the user)."""


# ---------------------------------------------------------------------------------- session
@dataclass
class StepResult:
    iteration: int
    views: list[int]
    losses: dict[str, float]
    seconds: float
    remeshed: bool = False


class ReconstructionSession(CameraCorrections, MessageLog):
    """One NDS optimization, advanced by :meth:`step`.

    Args:
        images: [N, H, W, 3] float training images.
        masks: [N, H, W] float training masks.
        cameras: N training cameras (world units).
        bbox: [2, 3] object bounding box (world units).
        config: hyperparameters (a preset).
        device: where to optimize ("cpu", "cuda").
        log: where messages go (remeshing, guards).
        profile: record a hierarchical timing table.
        light_dirs: [N, 3] unit directions towards each training view's light (world axes), when
            known; used by the shader when ``config.lighting`` is "auto" (see :class:`ReconConfig`).
    """

    method = "mesh"

    def __init__(
        self,
        images: Tensor,
        masks: Tensor,
        cameras: Cameras,
        bbox: Tensor,
        config: ReconConfig | None = None,
        device: str | torch.device = "cpu",
        log: Callable[[str], None] | None = None,
        profile: bool = True,
        light_dirs: Tensor | None = None,
    ) -> None:
        # the recipe, frozen; what changes while the run goes is ``self.state`` (studio.nds.state)
        self.config = config if config is not None else ReconConfig()
        self.device = torch.device(device)
        self.lock = WaitAwareRLock()  # re-entrant; knows whether a GUI thread waits (studio.locks)
        self.messages: list[str] = []
        self._log_fn = log
        self.profiler = Profiler(enabled=profile, sync=self.device.type == "cuda")
        prof = self.profiler

        with prof("setup"):
            self.bbox = torch.as_tensor(bbox, dtype=torch.float32)
            self.norm = Normalization.from_bbox(self.bbox)
            self.cameras_world = cameras.to(self.device, torch.float32)
            self.cameras = self.norm.cameras(self.cameras_world)
            self.images = images.to(self.device, torch.float32)
            self.masks = masks.to(self.device, torch.float32)
            self.H, self.W = self.images.shape[1:3]
            self.n_views = self.images.shape[0]
            nb = torch.tensor([[-1.0] * 3, [1.0] * 3], device=self.device) * 1.25  # room for growth
            self.near, self.far = self.cameras.near_far(nb)
            self.centers = self.cameras.centers
            # normalized-space size of one pixel at the bounding box's centre, median over views
            self.pixel_footprint = float((self.centers.norm(dim=-1) / self.cameras.K[:, 0, 0]).median())
            self.light_dirs = self._lights(light_dirs)
            self.precision_choice: PrecisionChoice = resolve_precision(self.config.optim.precision, self.device)
            self.precision = self.precision_choice.precision  # what every shade() of this session runs in
        self.log(str(self.precision_choice))

        with prof("visual hull"):
            V0, F0 = self._initial_mesh()
        self.initial_mesh = (V0.clone(), F0.clone())
        self.generator = torch.Generator().manual_seed(self.config.seed)
        torch.manual_seed(self.config.seed)
        self.shader = NeuralShader(self.config.shader).to(self.device)
        self.state = MeshRunState.from_config(self.config)
        self.shader_optimizer = fused_adam(self.shader.parameters(), self.lr_shader)
        self.topology_version = 0  # +1 with every new face list (remesh, reset, resume)
        self._set_mesh(V0, F0)
        self.iteration = 0
        self._new_vertex_optimizer()
        self._new_camera_corrections()
        self.history: dict[str, list[float]] = {k: [] for k in ("iteration",) + LOSS_TERMS}
        self.last_views: list[int] = []
        self.last_step_seconds = 0.0
        self.remesh_count = 0
        self.rollbacks = 0
        self._last_good = None
        self.polished_at: int | None = None  # iteration whose mesh the shader was polished on
        self.polish_progress = 0  # polish steps done on the current iteration's mesh
        self.polish_steps = 0  # steps of the polish in progress (polish.steps, or from polish.epochs once sampled)
        self.polish_history: list[float] = []  # loss of each polish step (polish.loss)
        self._polish_state = None  # (samples, optimizer, generator) while polishing

    @classmethod
    def from_dataset(cls, ds, config: ReconConfig | None = None, **kwargs) -> "ReconstructionSession":
        """A session on the training views of a :class:`~studio.data.Dataset` (its lights included)."""
        config, notes = for_dataset(config if config is not None else ReconConfig(), ds)
        s = cls(ds.images, ds.masks, ds.cameras, ds.bbox, config, light_dirs=ds.light_dirs, **kwargs)
        for note in notes:
            s.log(note)
        if s.light_dirs is not None:
            s.log(f"lighting: each view's sun direction (from {ds.light_source}) is a shader input")
        return s

    # ------------------------------------------------------------------ set-up helpers
    def _lights(self, light_dirs: Tensor | None) -> Tensor | None:
        """Validate the per-view lights and switch the shader's light input on or off."""
        cfg = self.config
        if cfg.lighting not in ("auto", "object"):
            raise ReconstructionError(f"lighting must be 'auto' or 'object', got {cfg.lighting!r}")
        if light_dirs is None or cfg.lighting == "object":
            if cfg.shader.light_input:
                raise ReconstructionError(
                    "shader.light_input needs each view's light direction, and "
                    + ("lighting is 'object'" if light_dirs is not None else "this dataset records none (poses.json light_dir or light_dirs.txt)")
                )
            return None
        L = checked_lights(light_dirs, self.n_views, self.device, ReconstructionError)
        self.config = with_settings(cfg, {"shader.light_input": True})  # the data's lights decide it
        return L

    # the running values (``self.state``) under the names the loop, the studio and the tests use
    @property
    def weights(self) -> LossWeights:
        """The running loss weights (``state.weights``; frozen: :meth:`set_weight` changes one)."""
        return self.state.weights

    @property
    def lr_vertices(self) -> float:
        return self.state.lr_vertices

    @property
    def lr_shader(self) -> float:
        return self.state.lr_shader

    def set_weight(self, key: str, value: float) -> None:
        """Set one running loss weight (``LossWeights`` field ``key``)."""
        if key not in {f.name for f in dataclasses.fields(LossWeights)}:
            raise ValueError(f"no loss weight {key!r}")
        with self.lock:
            self.state.weights = dataclasses.replace(self.state.weights, **{key: float(value)})

    def set_schedule(self, iterations: int | None = None, remesh_at: tuple[int, ...] | None = None,
                     edge_length_factor: float | None = None) -> None:
        """Change the training's length or the remesh schedule while the run goes (the studio)."""
        with self.lock:
            if iterations is not None:
                self.state.iterations = int(iterations)
            if remesh_at is not None:
                self.state.remesh_at = tuple(int(i) for i in remesh_at)
            if edge_length_factor is not None:
                self.state.edge_length_factor = float(edge_length_factor)

    @property
    def light_camera(self) -> Tensor | None:
        """[3] the default light of novel views in camera axes (``studio.method.mean_light_camera``)."""
        return mean_light_camera(self.cameras, self.light_dirs)

    def _initial_mesh(self) -> tuple[Tensor, Tensor]:
        init = self.config.init
        if init.kind == "hull":
            V, F = visual_hull(self.cameras_world.to("cpu"), self.masks.cpu(), self.bbox, init.hull_resolution)
        elif init.kind == "sphere":
            V, F = sphere_mesh(self.bbox, init.sphere_subdivisions)
        elif init.kind == "mesh":
            if init.mesh is None:
                raise ReconstructionError("init.kind=mesh needs --init.mesh PATH")
            V, F = load_init_mesh(init.mesh)
        else:
            raise ReconstructionError(f"unknown initial mesh kind {init.kind!r}")
        V = self.norm.to_norm(torch.as_tensor(V, dtype=torch.float32))
        return V.to(self.device), torch.as_tensor(F, dtype=torch.int64).to(self.device)

    def _set_mesh(self, V: Tensor, F: Tensor) -> None:
        self.base_vertices = V.detach().to(self.device, torch.float32).contiguous()
        self.faces = F.to(self.device, torch.int64).contiguous()
        self.topology = MeshTopology(self.faces, self.base_vertices.shape[0])
        self.neighbors = face_neighbors(self.faces)
        self.offsets = torch.zeros_like(self.base_vertices, requires_grad=True)
        self.topology_version += 1

    def _new_vertex_optimizer(self) -> None:
        self.vertex_optimizer = fused_adam([self.offsets], self.lr_vertices)

    # ------------------------------------------------------------------ state for viewers
    @property
    def vertices(self) -> Tensor:
        """[V, 3] current vertices, normalized space (detached)."""
        return (self.base_vertices + self.offsets).detach()

    def mesh_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Current mesh in world units: (V [V, 3] float32, F [F, 3] int32)."""
        with self.lock:
            V = self.norm.to_world(self.vertices).cpu().numpy().astype(np.float32)
            F = self.faces.cpu().numpy().astype(np.int32)
        return V, F

    def snapshot(self) -> "RenderSnapshot":
        """A consistent copy of mesh and shader that renders without holding the lock."""
        with self.lock:
            return RenderSnapshot(
                self.vertices.clone(), self.faces.clone(), copy.deepcopy(self.shader).eval(), self.norm, self.precision,
                self.light_camera, self.neighbors,
            )

    def set_lr(self, vertices: float | None = None, shader: float | None = None) -> None:
        with self.lock:
            if vertices is not None:
                self.state.lr_vertices = float(vertices)
                for g in self.vertex_optimizer.param_groups:
                    g["lr"] = self.lr_vertices
            if shader is not None:
                self.state.lr_shader = float(shader)
                for g in self.shader_optimizer.param_groups:
                    g["lr"] = self.lr_shader

    def reset(self) -> None:
        """Back to the initial mesh and a fresh shader (iteration 0)."""
        with self.lock:
            torch.manual_seed(self.config.seed)
            self.generator = torch.Generator().manual_seed(self.config.seed)
            self.shader = NeuralShader(self.config.shader).to(self.device)
            # weights and step sizes restart; the schedule keeps what the user set
            self.state.weights, self.state.lr_vertices = self.config.weights, self.config.optim.lr_vertices
            self.state.lr_shader = self.config.optim.lr_shader
            self.shader_optimizer = fused_adam(self.shader.parameters(), self.lr_shader)
            self._set_mesh(*self.initial_mesh)
            self._new_vertex_optimizer()
            self._new_camera_corrections()
            self.iteration = 0
            self.remesh_count = 0
            for v in self.history.values():
                v.clear()
            self.polished_at, self.polish_progress, self._polish_state = None, 0, None
            self.polish_history.clear()
            self.log("reset to the initial mesh")

    # ------------------------------------------------------------------ remeshing
    def remesh(self) -> bool:
        """Isotropic remesh to ``edge_length_factor`` x the mean edge length (guarded)."""
        with self.lock, self.profiler("remeshing"):
            rc = self.config.remesh
            V = self.vertices
            target = float(mean_edge_length(V, self.faces)) * self.state.edge_length_factor
            floor = rc.min_edge_pixels * self.pixel_footprint
            if target < floor:
                self.log(f"iteration {self.iteration}: remesh target edge {target:.4g} is under {rc.min_edge_pixels:g} px; using {floor:.4g}")
                target = floor
            V2, F2, ok, msg = safe_remesh(V.cpu(), self.faces.cpu(), target, log=lambda m: None, max_faces=rc.max_faces)
            self.log(f"iteration {self.iteration}: {msg}")
            if not ok:
                return False
            self._set_mesh(torch.as_tensor(V2), torch.as_tensor(F2))
            self._last_good = None
            w = self.state.weights
            self.state.weights = dataclasses.replace(w, laplacian=w.laplacian * rc.laplacian_factor, normal=w.normal * rc.normal_factor)
            self.state.lr_vertices *= rc.lr_vertices_factor
            self._new_vertex_optimizer()
            self.remesh_count += 1
            return True

    # ------------------------------------------------------------------ the iteration
    def losses(self, views: list[int]) -> dict[str, Tensor]:
        """Weighted-objective terms for the given training views (graph kept for backward)."""
        prof = self.profiler
        w = self.weights
        with prof("applying offsets"):
            V = self.base_vertices + self.offsets
        F = self.faces
        idx = torch.as_tensor(views, device=self.device)
        cams = self.training_cameras(idx)
        with prof("g-buffers"):
            with prof("rasterization"):
                pos = cams.project_clip(V, self.near[idx], self.far[idx])
                frags = rasterize(pos, F, (self.H, self.W), cull_backfaces=self.config.optim.cull_backfaces)
            with prof("interpolating coverage"):
                mask = antialias(frags.mask.to(V.dtype)[..., None], frags, pos, F, self.neighbors)[..., 0]
            gt_mask = self.masks[idx]
            out: dict[str, Tensor] = {}
            need_shading = w.shading > 0
            fc: Tensor | None = None
            if need_shading:
                # shade covered pixels inside the true mask, a random fraction of them
                inside = gt_mask.reshape(-1)[frags.pix] > 0.5
                cand = inside.nonzero()[:, 0]
                if len(cand):
                    pick = cand[sample_subset(len(cand), w.shading_fraction, w.shading_pixels, self.generator, self.device)]
                    sub = _subset_fragments(frags, pick)
                    with prof("interpolating positions and normals"):
                        fc = face_cross(V, F, self.topology)  # shared with the normal-consistency term
                        vn = vertex_normals(V, F, fc, self.topology)
                        g = interpolate_packed(torch.cat([V, vn], -1), sub, F)
                    p_px, n_px = g[:, :3], g[:, 3:]
        with prof("objective"):
            with prof("silhouette"):
                out["mask"] = mask_loss(mask, gt_mask)
            if need_shading and len(cand):
                with prof("shading"):
                    view_dir = torch.nn.functional.normalize(cams.centers[sub.pix_batch] - p_px, dim=-1)
                    l_px = None if self.light_dirs is None else self.light_dirs[idx][sub.pix_batch]
                    rgb = shade(self.shader, p_px, n_px, view_dir, self.precision, light_dir=l_px)
                    gt_rgb = self.images[idx].reshape(-1, 3)[sub.pix]
                    out["shading"] = shading_loss(rgb, gt_rgb)
            else:
                out["shading"] = V.new_zeros(())
            with prof("laplacian"):
                out["laplacian"] = laplacian_loss(V, self.topology)
            with prof("normal consistency"):
                fc = face_cross(V, F, self.topology) if fc is None else fc
                out["normal"] = normal_consistency_loss(fc, self.topology)
            if w.edge > 0:
                with prof("edge length"):
                    out["edge"] = edge_length_loss(V, self.topology.edges)
            else:
                out["edge"] = V.new_zeros(())
            with prof("aggregating terms"):
                out["total"] = (
                    w.mask * out["mask"] + w.shading * out["shading"] + w.laplacian * out["laplacian"] + w.normal * out["normal"]
                    + w.edge * out["edge"]
                )
        return out

    def step(self) -> StepResult:
        """One NDS iteration (remeshing first when the schedule says so)."""
        with self.lock:
            t0 = time.perf_counter()
            prof = self.profiler
            remeshed = False
            if self.iteration in set(self.state.remesh_at) and self.iteration > 0:
                remeshed = self.remesh()
            with prof("iteration"):
                with prof("sampling views"):
                    n = min(self.config.optim.views_per_iter, self.n_views)
                    views = torch.randperm(self.n_views, generator=self.generator)[:n].tolist()
                terms = self.losses(views)
                total = terms["total"]
                with prof("computing gradients"):
                    self.vertex_optimizer.zero_grad(set_to_none=True)
                    self.shader_optimizer.zero_grad(set_to_none=True)
                    if self.camera_optimizer is not None:
                        self.camera_optimizer.zero_grad(set_to_none=True)
                    if torch.isfinite(total):
                        total.backward()
                with prof("descent step"):
                    ok = self._guarded_step(total)
            self.iteration += 1
            self.polish_progress, self._polish_state = 0, None  # a new mesh: polish again at the end
            losses = {k: float(v.detach()) for k, v in terms.items()}
            self.history["iteration"].append(self.iteration)
            for k in LOSS_TERMS:  # every term has a list: __init__ and load_state_dict make them
                self.history[k].append(losses[k])
            self.last_views = views
            self.last_step_seconds = time.perf_counter() - t0
            if not ok:
                losses["rolled_back"] = 1.0
            return StepResult(self.iteration, views, losses, self.last_step_seconds, remeshed)

    def _guarded_step(self, total: Tensor) -> bool:
        """Adam steps unless the loss, a gradient or the result is non-finite; then roll back."""
        grads_ok = bool(torch.isfinite(total))
        if grads_ok:
            # One reduction per tensor and a single sync: a sum is non-finite exactly when an
            # element is NaN/inf (or the sum overflows, which is no good gradient either).
            # 0.75 ms instead of 4 ms for per-tensor isfinite().all() on 2 cores.
            refined = [self.camera_delta] if self.camera_optimizer is not None else []
            grads = [p.grad for p in [self.offsets, *self.shader.parameters(), *refined] if p.grad is not None]
            grads_ok = not grads or bool(torch.stack([g.sum() for g in grads]).isfinite().all())
        if grads_ok:
            if self._last_good is None or self.iteration % _GOOD_STATE_EVERY == 0:
                self._last_good = (self.offsets.detach().clone(), copy.deepcopy(self.shader.state_dict()))
            self.vertex_optimizer.step()
            self.shader_optimizer.step()
            if self.camera_optimizer is not None:
                self.camera_optimizer.step()
                recentre_(self.camera_delta)
            if bool(self.offsets.detach().sum().isfinite()):
                return True
        # roll back to the last good state and lower the step sizes
        self.rollbacks += 1
        if self._last_good is not None and self._last_good[0].shape == self.offsets.shape:
            with torch.no_grad():
                self.offsets.copy_(self._last_good[0])
            self.shader.load_state_dict(self._last_good[1])
        else:
            with torch.no_grad():
                self.offsets.zero_()
        self.set_lr(vertices=self.lr_vertices * 0.5, shader=self.lr_shader * 0.5)
        self._new_vertex_optimizer()
        self.shader_optimizer = fused_adam(self.shader.parameters(), self.lr_shader)
        self.log(
            f"iteration {self.iteration}: non-finite loss or gradient; rolled back to the last good state "
            f"and halved the step sizes (vertices {self.lr_vertices:.2g}, shader {self.lr_shader:.2g})"
        )
        return False

    # ------------------------------------------------------------------ shader polish
    @property
    def polish_pending(self) -> bool:
        """Training is complete and the shader is not yet polished on its final mesh."""
        return self.config.polish.steps > 0 and self.iteration >= self.state.iterations and self.polished_at != self.iteration

    def polish_step(self) -> float:
        """One shader step of the polish (``studio/nds/polish.py``) on the current, frozen mesh;
        the first one caches the training views' G-buffer samples. Returns its loss (``polish.loss``)."""
        pc = self.config.polish
        with self.lock, self.profiler("shader polish"):
            if self._polish_state is None:
                with self.profiler("g-buffer samples"):
                    g = torch.Generator().manual_seed(self.config.seed + 1)
                    with torch.no_grad():
                        cams = self.training_cameras()
                    samples = gbuffer_samples(
                        self.vertices, self.faces, cams, self.images, self.masks, self.near, self.far,
                        self.light_dirs, self.config.optim.cull_backfaces, pc.max_samples, g,
                    )
                if samples["position"].shape[0] == 0:
                    self.log("shader polish skipped: the mesh covers no pixel of the true masks")
                    self.polished_at = self.iteration
                    return float("nan")
                self._polish_state = (samples, fused_adam(self.shader.parameters(), pc.lr), g)
                self.polish_steps = polish_step_count(pc, samples["position"].shape[0])
                self.log(f"polishing the shader on the final mesh: {self.polish_steps} steps of {pc.batch} over "
                         f"{samples['position'].shape[0]} samples of {self.n_views} views"
                         + (f" ({pc.epochs:.3g} epochs)" if pc.epochs > 0 else ""))
            samples, opt, g = self._polish_state
            k = self.polish_progress + 1
            for group in opt.param_groups:
                group["lr"] = cosine_lr(pc.lr, k - 1, self.polish_steps)
            S = samples["position"].shape[0]
            idx = torch.randint(S, (min(pc.batch, S),), generator=g).to(self.device)
            with self.profiler("step"):
                opt.zero_grad(set_to_none=True)
                rgb = shade(self.shader, samples["position"][idx], samples["normal"][idx], samples["view_dir"][idx],
                            self.precision, light_dir=samples["light_dir"][idx] if "light_dir" in samples else None)
                loss = shading_loss(rgb, samples["color"][idx], pc.loss)
                if torch.isfinite(loss):
                    loss.backward()
                    opt.step()
            self.polish_progress = k
            self.polish_history.append(float(loss.detach()))
            n = self.polish_steps
            if k >= n:
                self.polished_at, self._polish_state = self.iteration, None
                last = self.polish_history[-min(50, n):]
                first = self.polish_history[-n:][: len(last)]
                self.log(f"shader polished: {pc.loss.upper()} {sum(first) / len(first):.4f} -> {sum(last) / len(last):.4f} "
                         f"(means of its first and last {len(last)} steps)")
            return self.polish_history[-1]

    def polish(self, callback: Callable[[int, float], None] | None = None) -> None:
        """Run the pending polish steps (none when ``polish.steps`` is 0 or already done)."""
        while self.polish_pending:
            loss = self.polish_step()
            if callback is not None:
                callback(self.polish_progress, loss)

    # ------------------------------------------------------------------ rendering
    def render(self, camera: Cameras, mode: str = "shaded", light_dir: Tensor | None = None) -> dict[str, np.ndarray]:
        """Render world-unit cameras with the current mesh and shader (see ``RenderSnapshot.render``)."""
        return self.snapshot().render(camera, mode, light_dir=light_dir)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """A deep copy of everything needed to continue exactly (``load_state_dict``)."""
        with self.lock:
            return copy.deepcopy({
                "iteration": self.iteration,
                "base_vertices": self.base_vertices.cpu(),
                "faces": self.faces.cpu(),
                "offsets": self.offsets.detach().cpu(),
                "shader": self.shader.state_dict(),
                "shader_optimizer": self.shader_optimizer.state_dict(),
                "vertex_optimizer": self.vertex_optimizer.state_dict(),
                "state": self.state.as_dict(),
                "camera_delta": self.camera_delta.detach().cpu(),
                "camera_optimizer": None if self.camera_optimizer is None else self.camera_optimizer.state_dict(),
                "remesh_count": self.remesh_count,
                "history": {k: list(v) for k, v in self.history.items()},
                "polished_at": self.polished_at,
                "polish_history": list(self.polish_history),
                "generator": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(),
                "config": config_to_dict(self.config),
                "method": "mesh",
            })

    def load_state_dict(self, s: dict, keep_settings: bool = False) -> None:
        """Continue from :meth:`state_dict`.

        By default the saved settings come with it (the studio's Resume; a state saved before
        they were recorded keeps this session's). ``keep_settings``: this session's config stays
        (``reconstruct --resume`` made it from the saved one plus the flags given explicitly),
        and the running state follows it wherever the saved run had not changed a schedule
        setting live (:meth:`MeshRunState.restore`)."""
        with self.lock:
            if s.get("method", "mesh") != "mesh":
                raise ReconstructionError("not a mesh session state (a NeRF run's session.pt?)")
            saved_config = self.config
            if isinstance(s.get("config"), dict):
                # the data's lights decide the light input (_lights), not the saved value
                saved_config = with_settings(config_from_dict(s["config"]), {"shader.light_input": self.config.shader.light_input})
            if not keep_settings:
                self.config = saved_config
            self.state = MeshRunState.restore(s, saved_config, self.config)
            self._set_mesh(s["base_vertices"], s["faces"])
            with torch.no_grad():
                self.offsets.copy_(s["offsets"].to(self.device))
            self.shader.load_state_dict(s["shader"])
            self.shader_optimizer = fused_adam(self.shader.parameters(), self.lr_shader)
            self.shader_optimizer.load_state_dict(s["shader_optimizer"])
            self._new_vertex_optimizer()
            self.vertex_optimizer.load_state_dict(s["vertex_optimizer"])
            self._new_camera_corrections()  # a state saved before corrections existed: zero ones
            if s.get("camera_delta") is not None and tuple(s["camera_delta"].shape) == (self.n_views, 6):
                with torch.no_grad():
                    self.camera_delta.copy_(s["camera_delta"].to(self.device))
                if self.camera_optimizer is not None and s.get("camera_optimizer") is not None:
                    self.camera_optimizer.load_state_dict(s["camera_optimizer"])
            self.iteration = int(s["iteration"])
            self.remesh_count = int(s["remesh_count"])
            self.history = {k: list(v) for k, v in s["history"].items()}
            n_hist = len(self.history.get("iteration", []))
            for k in ("iteration",) + LOSS_TERMS:  # sessions saved before a term existed
                self.history.setdefault(k, [0.0] * n_hist)
            self.generator.set_state(s["generator"])
            torch.set_rng_state(s["torch_rng"])
            self.polished_at = s.get("polished_at")  # a polish interrupted midway starts over
            self.polish_history = list(s.get("polish_history", []))
            self.polish_progress, self._polish_state = 0, None


def _subset_fragments(frags, pick: Tensor):
    """Fragments restricted to the packed pixels ``pick`` (differentiable barycentrics kept)."""
    return dataclasses.replace(
        frags, pix=frags.pix[pick], pix_face=frags.pix_face[pick], pix_bary=frags.pix_bary[pick], pix_depth=frags.pix_depth[pick]
    )
