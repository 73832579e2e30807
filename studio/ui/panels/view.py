"""The "View" panel: render mode, wireframe, which overlays show, the still resolution, the
sun of novel views (light-aware shaders), and the photo / rendering / error comparison of a
clicked camera."""

from __future__ import annotations

import math
import numpy as np

from studio.ui.auth import check_choice, check_number
from studio.ui.render_thread import RENDER_MODES


def sun_vector(azimuth: float, elevation: float) -> np.ndarray:
    """[3] unit direction towards the sun in camera axes (x right, y down, z forward) from
    degrees: azimuth about the image's up axis, 0 = straight behind the viewer (full phase),
    90 = to the right; elevation above the image's horizontal plane."""
    a, e = math.radians(azimuth), math.radians(elevation)
    return np.array([math.sin(a) * math.cos(e), -math.sin(e), -math.cos(a) * math.cos(e)])


def sun_angles(l_cam: np.ndarray) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of a camera-axes sun direction: the inverse of :func:`sun_vector`."""
    x, y, z = np.asarray(l_cam, np.float64) / np.linalg.norm(l_cam)
    return math.degrees(math.atan2(x, -z)), math.degrees(math.asin(max(-1.0, min(1.0, -y))))


class ViewPanel:
    def __init__(self, view) -> None:
        gui, scene = view.server.gui, view.scene
        self.view = view
        with gui.add_folder("View"):
            self.mode = gui.add_dropdown("Render mode", tuple(RENDER_MODES), initial_value=view.options.initial_mode)
            self.wireframe = gui.add_checkbox("Wireframe", False)
            self.frusta = gui.add_checkbox("Cameras", True)
            self.bbox = gui.add_checkbox("Bounding box", True)
            self.gt = gui.add_checkbox("Ground-truth mesh", False, disabled=scene.gt is None,
                                       hint=None if scene.gt is not None else "the dataset has no ground-truth mesh")
            self.resolution = gui.add_slider("Still resolution", 128, 1024, 64, view.options.render.still_resolution)
            self.sun = None
            light = view.session.light_camera
            if light is not None:  # a light-aware shader: the sun is the user's
                az, el = sun_angles(light.cpu().numpy())
                self.sun = (
                    gui.add_slider("Sun azimuth", -180.0, 180.0, 1.0, round(az), hint="degrees around the view's up axis; 0: behind the viewer"),
                    gui.add_slider("Sun elevation", -90.0, 90.0, 1.0, round(el), hint="degrees above the view's horizon"),
                )
            self.compare_text = gui.add_markdown("Click a camera to compare its photo with the neural rendering.")
            self.compare = gui.add_image(np.zeros((8, 24, 3), np.uint8), visible=False)
        self.style_mesh()
        self._mode = self.mode.value  # the last valid render mode

        @self.mode.on_update
        def _(_e) -> None:
            if not check_choice(view, _e, self.mode, self._mode):
                return
            self._mode = self.mode.value
            self.style_mesh()
            view.notify_renderers()

        self.wireframe.on_update(lambda _e: self.style_mesh())

        @self.frusta.on_update
        def _(_e) -> None:
            scene.show_frusta(bool(self.frusta.value))
            view.invalidate_renderers()  # the background image's depth no longer hides them

        @self.bbox.on_update
        def _(_e) -> None:
            scene.bbox.visible = bool(self.bbox.value)

        @self.gt.on_update
        def _(_e) -> None:
            if scene.gt is not None:
                scene.gt.visible = bool(self.gt.value)

        @self.resolution.on_update
        def _(_e) -> None:
            if not check_number(view, _e, self.resolution, 128, 1024, view.options.render.still_resolution):
                return
            view.options.render.still_resolution = int(self.resolution.value)
            view.invalidate_renderers()

        def sun_moved(handle, limit: float):
            last = [float(handle.value)]

            def on_update(_e) -> None:
                if check_number(view, _e, handle, -limit, limit, last[0]):
                    last[0] = float(handle.value)
                    view.invalidate_renderers()

            return on_update

        for h, limit in zip(self.sun or (), (180.0, 90.0)):
            h.on_update(sun_moved(h, limit))

    def mesh_visible(self) -> bool:
        """Whether to draw the mesh node: always in "mesh only"; in the neural modes the rendered
        image shows the surface (a solid mesh at the same depth would z-fight with it), and in
        "textured mesh" the textured node does, so only the wireframe, when on, is drawn."""
        return self.mode.value == "mesh only" or bool(self.wireframe.value)

    def textured(self) -> bool:
        """Whether the textured mesh node is the view ("textured mesh" mode)."""
        return self.mode.value == "textured mesh"

    def style_mesh(self) -> None:
        self.view.style_mesh(self.mesh_visible(), bool(self.wireframe.value))
        self.view.show_textured(self.textured())

    def sun_camera(self) -> np.ndarray | None:
        """[3] the sliders' sun in camera axes, or None without sliders."""
        if self.sun is None:
            return None
        return sun_vector(float(self.sun[0].value), float(self.sun[1].value))
