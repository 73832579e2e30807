"""The studio's 3-D scene: the live mesh, the camera frusta, the bounding box and the
ground-truth overlay, and where a new browser's camera starts.

Scene names: ``/recon/mesh``, ``/recon/gt_mesh``, ``/recon/bbox``,
``/recon/cameras/train/NNN``, ``/recon/cameras/heldout/NNN``. Nodes live on
``server.scene``, so every browser sees the same ones.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import numpy as np

from studio.data import Dataset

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


def overview_eye(centers: np.ndarray, center: np.ndarray, up: np.ndarray, radius: float, fov_y: float,
                 fill: float = 0.7) -> np.ndarray:
    """[3] a first viewpoint that frames the object: looking at ``center`` from the side the
    cameras see it from (their mean direction; camera 0's when they surround the object),
    raised a little, at the distance where the bounding sphere spans ``fill`` of the vertical
    field of view ``fov_y`` (radians). Usually inside the ring of cameras, so no frustum or
    thumbnail stands between the eye and the object."""
    d = centers - center
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    direction = d.mean(0)
    if np.linalg.norm(direction) < 0.3:  # cameras all around: camera 0's side
        direction = d[0]
    direction = direction / max(np.linalg.norm(direction), 1e-12) + 0.35 * up
    direction /= max(np.linalg.norm(direction), 1e-12)
    distance = radius / math.tan(0.5 * fill * fov_y)
    return center + distance * direction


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
        server.scene.set_up_direction(tuple(float(u) for u in self.up))
        # frusta a fixed small angle as seen from the object: the same look on DTU (cameras
        # close, a loose box), NeRF's lego and the telescope-distance satellite
        self.frustum_scale = 0.08 * frame["camera_distance"]
        line = dict(thickness=1.5, thickness_units="screen")
        self.bbox = server.scene.add_line_segments("/recon/bbox", box_segments(dataset.bbox.cpu().double().numpy()),
                                                   BBOX_COLOR, **line)
        self.wireframe = False
        self.mesh_visible = True
        self.mesh = self._add_mesh(V, F)
        self.gt = None
        if dataset.gt_mesh is not None and Path(dataset.gt_mesh).is_file():
            try:
                import trimesh

                gt = trimesh.load(dataset.gt_mesh, force="mesh", process=False)
                self.gt = server.scene.add_mesh_simple(
                    "/recon/gt_mesh", np.asarray(gt.vertices, np.float32), np.asarray(gt.faces, np.int32),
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
                    f"/recon/cameras/{kind}/{i:03d}", fov=pose["fov"], aspect=pose["aspect"], scale=self.frustum_scale,
                    color=color, image=thumbnail(d.images[i].cpu().numpy(), thumbnail_px), format="jpeg",
                    wxyz=pose["wxyz"], position=pose["position"], **line,
                )
                h.on_click(on_frustum_click(kind, i))
                out.append(h)

    def _add_mesh(self, V: np.ndarray, F: np.ndarray):
        return self.server.scene.add_mesh_simple(
            "/recon/mesh", V, F, color=MESH_COLOR, wireframe=self.wireframe, side="double", visible=self.mesh_visible,
        )

    def set_mesh(self, V: np.ndarray, F: np.ndarray | None) -> None:
        """New vertices (same faces), or a whole new mesh when ``F`` is given."""
        if F is None:
            self.mesh.vertices = V
        else:
            with self.server.atomic():
                self.mesh = self._add_mesh(V, F)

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
