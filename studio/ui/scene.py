"""The studio's 3-D scene: the live mesh, the camera frusta, the bounding box and the
ground-truth overlay, and where a new browser's camera starts.

Scene names: ``/recon/mesh``, ``/recon/gt_mesh``, ``/recon/bbox``,
``/recon/cameras/train/NNN``, ``/recon/cameras/heldout/NNN``. Nodes live on
``server.scene``, so every browser sees the same ones.

Display units: viser composites a rendered image with the 3-D scene by a depth it encodes in
24-bit fixed point, at most ``VISER_MAX_DEPTH`` (167.77) scene units. A capture in millimetres
(DTU: cameras 670 mm away) would then show no rendered image at all, so the scene is shown
divided by :attr:`SceneNodes.scale` (world units per display unit; 1 for scenes that fit).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import numpy as np

from studio.data import Dataset
from studio.ui.render_thread import VISER_MAX_DEPTH

MESH_COLOR = (190, 196, 210)
GT_COLOR = (90, 220, 120)
FRUSTUM_COLOR = (130, 130, 140)
HELDOUT_COLOR = (70, 140, 255)
ACTIVE_COLOR = (255, 120, 20)
BBOX_COLOR = (255, 200, 60)


def box_segments(bbox: np.ndarray) -> np.ndarray:
    """[12, 2, 3] edges of an axis-aligned box (rows: min corner, max corner)."""
    lo, hi = bbox
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    return np.stack([[corners[i], corners[j]] for i, j in edges]).astype(np.float32)


def thumbnail(image: np.ndarray, long_side: int) -> np.ndarray:
    """[h, w, 3] uint8 copy of a [H, W, 3] float image in [0, 1] with its long side at most ``long_side``."""
    from PIL import Image

    img = Image.fromarray((np.clip(image, 0, 1) * 255).astype(np.uint8))
    s = long_side / max(img.size)
    if s < 1:
        img = img.resize((max(1, round(img.width * s)), max(1, round(img.height * s))), Image.BILINEAR)
    return np.asarray(img)


def viser_frustum_scale(depth: float, fov: float, aspect: float) -> float:
    """The ``scale`` of ``add_camera_frustum`` that puts the frustum's image plane ``depth`` in
    front of the camera: viser normalizes a frustum of vertical ``fov`` to unit volume first, so
    a narrow one (a telescope, DTU's 24 degrees) is drawn several times longer than ``scale``."""
    y = math.tan(fov / 2.0)
    return depth * (y * y * aspect / 3.0) ** (1.0 / 3.0)


def scene_frame(dataset: Dataset) -> dict:
    """Where the object is and how the capture looks at it (world units).

    Returns {"center" [3], "radius" (half the bounding box's diagonal), "up" [3] (the cameras'
    mean image-up direction), "camera_distance" (median distance of the training cameras from
    the centre)}.
    """
    bbox = dataset.bbox.detach().cpu().double().numpy()
    center = 0.5 * (bbox[0] + bbox[1])
    radius = 0.5 * float(np.linalg.norm(bbox[1] - bbox[0]))
    up = -dataset.cameras.R[:, 1, :].double().mean(0).numpy()
    norm = np.linalg.norm(up)
    up = up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])
    dist = np.linalg.norm(dataset.cameras.centers.double().numpy() - center, axis=1)
    return {"center": center, "radius": radius, "up": up, "camera_distance": float(np.median(dist))}


def overview_view(centers: np.ndarray, center: np.ndarray, up: np.ndarray, radius: float, fov_y: float,
                  fill: float = 0.7, clearance: float = 0.0, max_fov: float = math.radians(75.0)
                  ) -> tuple[np.ndarray, float]:
    """A first viewpoint that frames the object: (eye [3], vertical field of view in radians).

    The eye looks at ``center`` (of the object: :func:`object_sphere`) from the side the
    cameras see it from (their mean direction; camera 0's when they surround the object),
    raised a little, at the distance where the bounding sphere (``radius``) spans ``fill`` of
    the capture's field of view ``fov_y``. Where training cameras would then stand in the view
    between the eye and the object (DTU: cameras close around it), the eye moves in front of
    them by ``clearance`` (a frustum's size) and the field of view widens instead, up to
    ``max_fov``: no frustum or thumbnail covers the object.
    """
    d = centers - center
    dist = np.linalg.norm(d, axis=1)
    u = d / np.maximum(dist[:, None], 1e-12)
    direction = u.mean(0)
    if np.linalg.norm(direction) < 0.3:  # cameras all around: camera 0's side
        direction = u[0]
    direction = direction / max(np.linalg.norm(direction), 1e-12) + 0.35 * up
    direction /= max(np.linalg.norm(direction), 1e-12)
    distance = radius / math.sin(0.5 * fill * fov_y)
    fov = fov_y
    along = d @ direction  # each camera's distance from the centre along the view axis
    for _ in range(8):
        eye = center + distance * direction
        rel = centers - eye
        depth = -(rel @ direction)  # in front of the eye: positive
        lateral = np.linalg.norm(rel + depth[:, None] * direction, axis=1)
        in_view = (depth > 0) & (depth < distance) & (lateral < np.tan(0.6 * fov) * depth + clearance)
        if not in_view.any():
            break
        new = float(along[in_view].min()) - clearance
        if new < 1.2 * radius:  # no room in front of the cameras: keep the view as it is
            break
        distance = new
        fov = min(max_fov, 2.0 * math.asin(min(1.0, radius / distance)) / fill)
    return center + distance * direction, fov


def object_sphere(V: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre [3], radius) of the box around mesh vertices V [V, 3]: what the first view frames
    (the object, not the dataset's bounding box, which can be much looser: DTU's is the cube
    around IDR's unit sphere)."""
    lo, hi = V.min(0).astype(np.float64), V.max(0).astype(np.float64)
    return 0.5 * (lo + hi), max(0.5 * float(np.linalg.norm(hi - lo)), 1e-9)


class SceneNodes:
    """The scene nodes of one studio (built on ``server.scene``; see the module doc).

    Args:
        server: the ``viser.ViserServer``.
        dataset: training views (and ``heldout``) for the frusta, ``bbox``, ``gt_mesh``.
        V, F: the initial mesh (world units).
        thumbnail_px: long side of the frustum images.
        on_frustum_click: ``(kind, i)`` -> click handler, kind "train" or "heldout".
        log: where a failure to show the ground truth goes.
    """

    def __init__(self, server, dataset: Dataset, V: np.ndarray, F: np.ndarray, thumbnail_px: int,
                 on_frustum_click: Callable[[str, int], Callable], log: Callable[[str], None]) -> None:
        self.server = server
        frame = scene_frame(dataset)
        self.center, self.up, self.radius = frame["center"], frame["up"], frame["radius"]
        self.extent = 2.0 * self.radius
        far = frame["camera_distance"] + 2.0 * self.radius  # the farthest surface a view shows, about
        self.scale = max(1.0, far / (0.1 * VISER_MAX_DEPTH))
        """World units per display unit (see the module doc)."""
        server.scene.set_up_direction(tuple(float(u) for u in self.up))
        # frusta a fixed small angle as seen from the object: the same look on DTU (cameras
        # close, a loose box), NeRF's lego and the telescope-distance satellite
        self.frustum_depth = 0.08 * frame["camera_distance"]
        """World distance from a camera to its frustum's image plane (thumbnail)."""
        line = dict(thickness=1.5, thickness_units="screen")
        bbox = dataset.bbox.cpu().double().numpy() / self.scale
        self.bbox = server.scene.add_line_segments("/recon/bbox", box_segments(bbox), BBOX_COLOR, **line)
        self.wireframe = False
        self.mesh_visible = True
        self.mesh = self._add_mesh(V, F)
        self.textured = None  # the textured mesh node, once there is a texture (set_textured)
        self.gt = None
        if dataset.gt_mesh is not None and Path(dataset.gt_mesh).is_file():
            try:
                import trimesh

                gt = trimesh.load(dataset.gt_mesh, force="mesh", process=False)
                self.gt = server.scene.add_mesh_simple(
                    "/recon/gt_mesh", self.display(np.asarray(gt.vertices)), np.asarray(gt.faces, np.int32),
                    color=GT_COLOR, opacity=0.45, side="double", visible=False,
                )
            except Exception as e:  # noqa: BLE001 - an unreadable overlay is not fatal
                log(f"ground-truth mesh {dataset.gt_mesh} not shown: {type(e).__name__}: {e}")
        self.frusta: list = []
        self.heldout_frusta: list = []
        self.frusta_visible = True
        self._hidden = None  # the frustum the browser camera was moved into
        self._highlighted: set[int] = set()
        groups = (("train", dataset, FRUSTUM_COLOR, self.frusta), ("heldout", dataset.heldout, HELDOUT_COLOR, self.heldout_frusta))
        for kind, d, color, out in groups:
            if d is None:
                continue
            for i, pose in enumerate(d.cameras.viser_poses()):
                h = server.scene.add_camera_frustum(
                    f"/recon/cameras/{kind}/{i:03d}", fov=pose["fov"], aspect=pose["aspect"],
                    scale=viser_frustum_scale(self.frustum_depth / self.scale, pose["fov"], pose["aspect"]), color=color,
                    image=thumbnail(d.images[i].cpu().numpy(), thumbnail_px), format="jpeg",
                    wxyz=pose["wxyz"], position=tuple(self.display(np.asarray(pose["position"]))), **line,
                )
                h.on_click(on_frustum_click(kind, i))
                out.append(h)

    def display(self, X: np.ndarray) -> np.ndarray:
        """World points [..., 3] in display units (float32)."""
        return (np.asarray(X, np.float64) / self.scale).astype(np.float32)

    def _add_mesh(self, V: np.ndarray, F: np.ndarray):
        if len(F) == 0:  # nothing extracted yet (a radiance field before training): one degenerate triangle
            V, F = np.repeat(np.asarray(self.center, np.float32)[None], 3, 0), np.array([[0, 1, 2]], np.int32)
        return self.server.scene.add_mesh_simple(
            "/recon/mesh", self.display(V), F, color=MESH_COLOR, wireframe=self.wireframe, side="double", visible=self.mesh_visible,
        )

    def set_mesh(self, V: np.ndarray, F: np.ndarray | None) -> None:
        """New vertices (world units; same faces), or a whole new mesh when ``F`` is given."""
        if F is None:
            self.mesh.vertices = self.display(V)
        else:
            with self.server.atomic():
                self.mesh = self._add_mesh(V, F)

    def set_textured(self, glb: bytes, visible: bool) -> None:
        """The textured mesh (a GLB in world units, base-colour texture embedded): drawn by the
        browser itself, so it orbits at the browser's frame rate."""
        with self.server.atomic():
            if self.textured is not None:
                self.textured.remove()
            self.textured = self.server.scene.add_glb("/recon/textured", glb, scale=1.0 / self.scale, visible=visible)

    def show_textured(self, visible: bool) -> None:
        if self.textured is not None:
            self.textured.visible = visible

    def style_mesh(self, visible: bool, wireframe: bool) -> None:
        self.mesh_visible, self.wireframe = visible, wireframe
        self.mesh.wireframe = wireframe
        self.mesh.visible = visible

    def show_frusta(self, visible: bool) -> None:
        self.frusta_visible = visible
        with self.server.atomic():
            for h in self.frusta + self.heldout_frusta:
                h.visible = visible
        self._hidden = None

    def hide_frustum(self, kind: str, i: int) -> None:
        """Hide the frustum the browser camera moves into (its thumbnail would fill the view)
        until another one is clicked."""
        handle = (self.frusta if kind == "train" else self.heldout_frusta)[i]
        if self._hidden is not None and self._hidden is not handle:
            self._hidden.visible = self.frusta_visible
        handle.visible = False
        self._hidden = handle

    def highlight(self, views: set[int]) -> None:
        """Colour the frusta of the views sampled by the last step."""
        if views == self._highlighted:
            return
        with self.server.atomic():
            for i in self._highlighted - views:
                if i < len(self.frusta):
                    self.frusta[i].color = FRUSTUM_COLOR
            for i in views - self._highlighted:
                if i < len(self.frusta):
                    self.frusta[i].color = ACTIVE_COLOR
        self._highlighted = views
