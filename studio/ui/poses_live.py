"""The studio's pose stage: cameras recovered (SfM or silhouettes), shown converging live.

A dataset without cameras (``views/*.png`` RGBA, or ``images/`` + ``masks/``, as ``studio
poses`` reads) opens with this stage: ``studio poses`` (:meth:`studio.poses.PosesConfig.run`:
structure from motion where it registers the views, else the silhouette solver) runs in a
thread, and every estimate it reports moves the views' frusta (each with its image as thumbnail)
in the browser, with the method and its stage in a status panel. Each frustum has the colour of
the method that placed it (:data:`METHOD_COLORS`); when the run is done the colours, the counts
per method, the decision and the views nothing registered are read from its ``pose_report.json``
(the views it left out of the dataset are hidden). The recovered dataset (the ``studio poses``
output: NDS layout, ``model.ply``, ``pose_report.json``) is what the studio's mesh stage then
starts on, on the same server, so an open browser stays connected.
"""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from studio.cameras import rotmat_to_wxyz

__all__ = ["METHOD_COLORS", "PoseStage", "read_without_cameras"]

# How a view's camera was placed (pose_report.json's "registration"): frustum colour, and the
# swatch that stands for it in the legend (markdown has no colours; the emoji squares match).
METHOD_COLORS: dict[str, tuple[int, int, int]] = {"sfm": (60, 190, 90), "silhouettes": (90, 170, 255), "none": (220, 60, 50)}
_SWATCHES = {"sfm": "\U0001F7E9", "silhouettes": "\U0001F7E6", "none": "\U0001F7E5"}  # green, blue, red squares
_OTHER = ((255, 150, 40), "\U0001F7E7")  # a registration this stage has no colour for: orange
_MAX_NAMES = 30  # views named in the legend at most


def _md(text: str) -> str:
    """``text`` with markdown's special characters escaped (view names like ``img_01``)."""
    return re.sub(r"([\\`*_\[\]<>#|~])", r"\\\1", str(text))


def _names(ns: list[str]) -> str:
    return ", ".join(_md(n) for n in ns[:_MAX_NAMES]) + (f", ... ({len(ns)} in all)" if len(ns) > _MAX_NAMES else "")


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

    Attributes:
        frusta: one camera frustum handle per view in view order (None: no camera yet).
        registration: view name -> how its camera was placed ("sfm", "silhouettes", "none"):
            live while running, the report's once done.
        report: the run's ``pose_report.json`` once done, else None.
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
        self.method: str | None = None  # the method running now
        self.error: str | None = None
        self.frusta: list = []
        self.registration: dict[str, str] = {}
        self.report: dict | None = None
        self._last = 0.0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="studio-poses", daemon=True)
        self._folder = server.gui.add_folder("Camera poses")
        with self._folder:
            self._status = server.gui.add_markdown(f"**recovering camera poses** from {len(self.seq)} views ...")
            self._legend = server.gui.add_markdown("")
        self._scale: float | None = None
        self._fov: float | None = None

    @property
    def text(self) -> str:
        """The panel's markdown: the status, then the legend."""
        return self._status.content + "\n\n" + self._legend.content

    # ---------------------------------------------------------------------------- display
    def _thumbnail(self, i: int) -> np.ndarray:
        import imageio.v3 as iio

        from studio.ui.scene import thumbnail
        from studio.ui.server import StudioOptions

        img = iio.imread(self.seq.image_files[i])
        img = img[..., :3] if img.ndim == 3 else np.repeat(img[..., None], 3, -1)
        return thumbnail(img / float(np.iinfo(img.dtype).max if img.dtype.kind in "ui" else 1.0), StudioOptions().thumbnail)

    def show(self, R: np.ndarray, t: np.ndarray, stage: str) -> None:
        """``PosesConfig.run``'s progress: move the frusta to cameras ``R`` [N, 3, 3], ``t`` [N, 3]
        (x_cam = R X + t), every view placed by the method running now."""
        now = time.monotonic()
        if stage != "done" and now - self._last < self.min_interval:
            return
        self._last = now
        self.stage = stage
        method = self.method or "silhouettes"  # progress without on_method: recover_poses's
        self.registration = {n: method for n in self.seq.names}
        self._place(R, t)
        self._status.content = f"**recovering camera poses** ({len(R)} views): {_md(method)}: {_md(stage)}"
        self._legend.content = self._legend_text(self.registration, running=stage != "done")
        self.updates += 1

    def on_method(self, method: str, label: str, R: np.ndarray | None = None, t: np.ndarray | None = None) -> None:
        """``PosesConfig.run``'s ``on_method``: ``method`` starts or was judged (``label``); with
        the cameras it placed (``R``, ``t`` [N], NaN rows for views it did not) when accepted."""
        self.method = method
        self.stage = f"{method}: {label}"
        if R is not None and t is not None:
            placed = np.isfinite(np.asarray(R, np.float64)).all((1, 2))
            self.registration = {n: (method if p else "none") for n, p in zip(self.seq.names, placed)}
            self._place(R, t)
            self._legend.content = self._legend_text(self.registration, running=False)  # accepted: final
            self.updates += 1
        self._status.content = f"**recovering camera poses** ({len(self.seq)} views): {_md(method)}: {_md(label)}"

    def _place(self, R: np.ndarray, t: np.ndarray) -> None:
        """Frusta at cameras ``R`` [N, 3, 3], ``t`` [N, 3], coloured by ``self.registration``;
        a view whose row is NaN has no camera: its frustum (if any) is hidden."""
        R = np.asarray(R, np.float64)
        C = -np.einsum("nji,nj->ni", R, np.asarray(t, np.float64))  # centres: -R^T t
        ok = np.isfinite(C).all(1) & np.isfinite(R).all((1, 2))
        if not ok.any():
            return
        if self._scale is None:
            Cs = C[ok]
            self._scale = 0.08 * float(np.median(np.linalg.norm(Cs - Cs.mean(0), axis=1)) or 1.0)
            self._frame_view(R[ok], Cs)
        H, W = self.seq.height, self.seq.width
        if self._fov is None:  # the intrinsics the recovery uses (the same rule, once)
            self._fov = float(2 * np.arctan(H / (2 * self.config.intrinsics(self.seq)[0][0, 1, 1])))
        fov = self._fov
        self.frusta += [None] * (len(R) - len(self.frusta))
        with self.server.atomic():
            for i in range(len(R)):
                h = self.frusta[i]
                if not ok[i]:
                    if h is not None and h.visible:
                        h.visible = False
                    continue
                wxyz, pos, color = rotmat_to_wxyz(R[i].T), C[i], self._color(self.seq.names[i])
                if h is not None:
                    h.wxyz, h.position = wxyz, pos
                    if tuple(h.color) != color:
                        h.color = color
                    if not h.visible:
                        h.visible = True
                else:
                    self.frusta[i] = self.server.scene.add_camera_frustum(
                        f"/poses/cameras/{i:03d}", fov=fov, aspect=W / H, scale=self._scale, color=color,
                        image=self._thumbnail(i), format="jpeg", wxyz=wxyz, position=pos,
                    )  # fmt: skip

    def _color(self, name: str) -> tuple[int, int, int]:
        return METHOD_COLORS.get(self.registration.get(name, self.method or "silhouettes"), _OTHER[0])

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

    def _legend_text(self, registration: dict[str, str], running: bool, left_out: list[str] | None = None) -> str:
        """One line per method: its swatch, how many views it placed; the views nothing placed
        (named; ``left_out``: those missing from the written dataset, whose frusta are hidden)."""
        by: dict[str, list[str]] = {}
        for n in self.seq.names:
            by.setdefault(registration.get(n, "none"), []).append(n)
        N = len(self.seq.names)
        order = [m for m in METHOD_COLORS if m != "none"] + sorted(set(by) - set(METHOD_COLORS)) + ["none"]
        lines = []
        for m in (m for m in order if m in by):
            swatch = _SWATCHES.get(m, _OTHER[1])
            if m == "none":
                hidden = ", left out of the dataset" if left_out else ""
                lines.append(f"- {swatch} not registered{hidden}: {len(by[m])} of {N}: {_names(by[m])}")
            else:
                lines.append(f"- {swatch} {_md(m)}: {len(by[m])} of {N}" + (" (estimating)" if running else ""))
        other = [n for n in (left_out or []) if registration.get(n, "none") != "none"]
        if other:
            lines.append(f"- left out of the dataset: {_names(other)}")
        return "\n".join(lines)

    def _show_report(self) -> None:
        """The panel and the frusta's colours from the run's pose_report.json (not recomputed)."""
        from studio.poses.cli import REPORT_FILE

        rep = json.loads((self.out / REPORT_FILE).read_text())
        names = self.seq.names
        reg = {n: str(rep["registration"].get(n, "none")) for n in names}
        written = set(rep.get("written_views", [n for n in names if reg[n] != "none"]))
        left_out = [n for n in names if n not in written]
        self.report, self.registration = rep, reg
        with self.server.atomic():
            for i, h in enumerate(self.frusta):
                if h is None:
                    continue
                color = self._color(names[i])
                if tuple(h.color) != color:
                    h.color = color
                if h.visible != (names[i] in written):  # a view left out of the dataset: hidden
                    h.visible = names[i] in written
        placed = sum(r != "none" for r in reg.values())
        lines = [f"**camera poses: {_md(rep['method'])}**: {placed} of {len(names)} views registered"
                 + (f" ({rep['seconds']:g} s)" if "seconds" in rep else ""),
                 f"decision: {_md(rep.get('decision', ''))}"]
        if "dice_loss" in rep:
            lines.append(f"mask Dice loss {rep['dice_loss']['mean']:.4f} mean, {rep['dice_loss']['max']:.4f} max")
        if "sfm_agreement" in rep:
            a = rep["sfm_agreement"]
            lines.append(f"silhouettes vs SfM's {a['views']} registered views: {a['rotation_deg_mean']:.2f} deg mean")
        if "errors" in rep:
            e = rep["errors"]
            lines.append(f"vs truth: rotation {e['rotation_error_deg']['mean_geodesic']:.2f} deg mean geodesic, "
                         f"translation {e['translation_error_pct']['mean']:.2f} %")
        if "warning" in rep:
            lines.append(f"**warning:** {_md(rep['warning'])}")
        self._status.content = "\n\n".join(lines)
        self._legend.content = self._legend_text(reg, running=False, left_out=left_out)

    # ---------------------------------------------------------------------------- running
    def _run(self) -> None:
        try:
            self.config.run(progress=self.show, seq=self.seq, on_method=self.on_method)
        except Exception as e:  # noqa: BLE001 - shown in the browser and returned by wait()
            self.error = f"{type(e).__name__}: {e}"
            self._status.content = f"**pose recovery failed:** {_md(self.error)}"
        else:
            try:
                self._show_report()
            except (OSError, ValueError, KeyError, TypeError) as e:  # the dataset is written: only the panel is short
                self._status.content = f"**camera poses recovered** in {_md(self.out)}; its report is unreadable ({_md(e)})"
        finally:
            self._done.set()

    def start(self) -> "PoseStage":
        self._thread.start()
        return self

    def wait(self, log: Callable[[str], None] = print, timeout: float | None = None) -> Path:
        """Block until done (at most ``timeout`` seconds, then TimeoutError); the recovered
        dataset's folder. Raises RuntimeError on failure."""
        if not self._done.wait(timeout):
            raise TimeoutError(f"{self.data}: pose recovery still running after {timeout:g} s")
        if self.error is not None:
            raise RuntimeError(f"{self.data}: pose recovery failed ({self.error})")
        log(f"poses recovered: {self.out} ({self.updates} live updates shown)")
        return self.out

    def clear(self) -> None:
        """Remove the pose stage's frusta and panel (the mesh stage draws its own)."""
        for h in self.frusta:
            if h is not None:
                h.remove()
        self.frusta = []
        self._folder.remove()
