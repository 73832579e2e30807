"""The studio's pose stage: cameras recovered from silhouettes, shown converging live.

A dataset without cameras (``views/*.png`` RGBA, or ``images/`` + ``masks/``, as ``studio
poses`` reads) opens with this stage: :func:`studio.poses.recover_poses` runs in a thread, and
every estimate it reports moves the views' frusta (each with its image as thumbnail) in the
browser, with the stage and the silhouette fit in a status panel. When it is done the recovered
dataset is written (the ``studio poses`` output: NDS layout, ``model.ply``,
``pose_report.json``) and the studio's mesh stage starts on it, on the same server, so an open
browser stays connected.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from studio.cameras import rotmat_to_wxyz

__all__ = ["PoseStage", "read_without_cameras"]


def read_without_cameras(data: Path):
    """The views of ``data`` as ``studio.poses.load_views`` reads them (images and masks,
    cameras or not), or None when it cannot: the studio's fallback when ``load_dataset``
    finds no cameras. Pass the result to :class:`PoseStage` so the images are read once."""
    from studio.data import DatasetError
    from studio.poses import load_views

    try:
        return load_views(data)
    except (DatasetError, ValueError, OSError):
        return None


class PoseStage:
    """Runs ``studio poses`` on ``data`` and shows its camera estimates on ``server``.

    Args:
        server: a ``viser.ViserServer``.
        data: the views folder (no cameras).
        out: where the recovered dataset is written.
        fov: vertical field of view guess in degrees (None: views/*_k.txt, else 25).
        preset: the pose-fit preset ("default" or "fast").
        min_interval: seconds between two frusta updates (throttle).
        seq: the views, if already read (:func:`read_without_cameras`).
    """

    def __init__(
        self,
        server,
        data: Path,
        out: Path,
        fov: float | None = None,
        preset: str = "default",
        min_interval: float = 0.2,
        seq=None,
    ) -> None:
        from studio.poses import PosesConfig, load_views

        self.server, self.data, self.out = server, Path(data), Path(out)
        self.config = PosesConfig(data=self.data, out=self.out, fov=fov, preset=preset)  # type: ignore[arg-type]
        self.seq = load_views(self.data) if seq is None else seq
        self.min_interval = float(min_interval)
        self.updates = 0  # estimates shown (tests)
        self.stage = "starting"
        self.error: str | None = None
        self.frusta: list = []
        self._last = 0.0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="studio-poses", daemon=True)
        self._status = server.gui.add_markdown(f"**recovering camera poses** from {len(self.seq)} silhouettes ...")
        self._scale: float | None = None
        self._fov: float | None = None

    # ---------------------------------------------------------------------------- display
    def _thumbnail(self, i: int) -> np.ndarray:
        import imageio.v3 as iio

        from studio.ui.scene import thumbnail
        from studio.ui.server import StudioOptions

        img = iio.imread(self.seq.image_files[i])
        img = img[..., :3] if img.ndim == 3 else np.repeat(img[..., None], 3, -1)
        return thumbnail(img / float(np.iinfo(img.dtype).max if img.dtype.kind in "ui" else 1.0), StudioOptions().thumbnail)

    def show(self, R: np.ndarray, t: np.ndarray, stage: str) -> None:
        """Move the frusta to cameras ``R`` [N, 3, 3], ``t`` [N, 3] (x_cam = R X + t)."""
        now = time.monotonic()
        if stage != "done" and now - self._last < self.min_interval:
            return
        self._last = now
        self.stage = stage
        R = np.asarray(R, np.float64)
        C = -np.einsum("nji,nj->ni", R, np.asarray(t, np.float64))  # centres: -R^T t
        if self._scale is None:
            self._scale = 0.08 * float(np.median(np.linalg.norm(C - C.mean(0), axis=1)) or 1.0)
            self._frame_view(R, C)
        H, W = self.seq.height, self.seq.width
        if self._fov is None:  # the intrinsics the recovery uses (the same rule, once)
            self._fov = float(2 * np.arctan(H / (2 * self.config.intrinsics(self.seq)[0][0, 1, 1])))
        fov = self._fov
        with self.server.atomic():
            for i in range(len(R)):
                wxyz, pos = rotmat_to_wxyz(R[i].T), C[i]
                if i < len(self.frusta):
                    self.frusta[i].wxyz, self.frusta[i].position = wxyz, pos
                else:
                    self.frusta.append(self.server.scene.add_camera_frustum(
                        f"/poses/cameras/{i:03d}", fov=fov, aspect=W / H, scale=self._scale, color=(90, 170, 255),
                        image=self._thumbnail(i), format="jpeg", wxyz=wxyz, position=pos,
                    ))  # fmt: skip
        self._status.content = f"**recovering camera poses** ({len(R)} views): {stage}"
        self.updates += 1

    def _frame_view(self, R: np.ndarray, C: np.ndarray) -> None:
        """Point the browsers' cameras at the object (the model frame's origin) from outside the
        ring of cameras, with the cameras' mean image-up as up, once, on the first estimate."""
        up = -R[:, 1, :].mean(0)
        up = up / max(np.linalg.norm(up), 1e-12)
        dist = float(np.median(np.linalg.norm(C, axis=1)))
        d = C.mean(0)
        d = d if np.linalg.norm(d) > 0.2 * dist else C[0]
        d = d / max(np.linalg.norm(d), 1e-12) + 0.5 * up
        eye = 2.0 * dist * d / max(np.linalg.norm(d), 1e-12)
        try:
            self.server.scene.set_up_direction(tuple(float(u) for u in up))
            cam = self.server.initial_camera
            cam.position, cam.look_at, cam.up = tuple(eye), (0.0, 0.0, 0.0), tuple(up)
            for client in self.server.get_clients().values():
                client.camera.position, client.camera.look_at = tuple(eye), (0.0, 0.0, 0.0)
        except (AttributeError, TypeError):  # an older viser without initial_camera
            pass

    # ---------------------------------------------------------------------------- running
    def _run(self) -> None:
        try:
            self.config.run(progress=self.show, seq=self.seq)
        except Exception as e:  # noqa: BLE001 - shown in the browser and returned by wait()
            self.error = f"{type(e).__name__}: {e}"
            self._status.content = f"**pose recovery failed:** {self.error}"
        finally:
            self._done.set()

    def start(self) -> "PoseStage":
        self._thread.start()
        return self

    def wait(self, log: Callable[[str], None] = print) -> Path:
        """Block until done; the recovered dataset's folder. Raises RuntimeError on failure."""
        self._done.wait()
        if self.error is not None:
            raise RuntimeError(f"{self.data}: pose recovery failed ({self.error})")
        log(f"poses recovered: {self.out} ({self.updates} live updates shown)")
        return self.out

    def clear(self) -> None:
        """Remove the pose stage's frusta and status (the mesh stage draws its own)."""
        for h in self.frusta:
            h.remove()
        self.frusta = []
        self._status.remove()
