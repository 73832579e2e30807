"""The browser studio (viser): live mesh, cameras, novel views, controls, plots, export.

Nothing in the library imports this package; it imports the library. Entry point: ``app.py``.
"""

from studio.ui.render_thread import RENDER_MODES, ClientRenderer, RenderBudget, RenderOptions, camera_from_viser
from studio.ui.server import Studio, StudioOptions

__all__ = [
    "RENDER_MODES",
    "ClientRenderer",
    "RenderBudget",
    "RenderOptions",
    "Studio",
    "StudioOptions",
    "camera_from_viser",
]
