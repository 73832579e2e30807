"""End to end in a real headless Chromium: the page connects, draws the mesh, edits reach the
session, pause stops the counter, a camera drag brings a neural novel view.

Needs Debian's ``chromium`` (apt-get install -y chromium) and the ``playwright`` package (its
own browser downloads are not used). Set ``STUDIO_SCREENSHOT=path.png`` to also save a
screenshot of the page.
"""

from __future__ import annotations

import io
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

from net_utils import free_port
from net_utils import wait_until as _wait_until
from studio.ui.browser import browser_missing

REASON = browser_missing()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no headless browser: {REASON}")


def wait_until(cond, timeout: float = 15.0, every: float = 0.05) -> bool:
    """The shared poll, with the browser's longer defaults (page loads, WebGL frames)."""
    return _wait_until(cond, timeout, every)


def canvas_pixels(page) -> np.ndarray:
    from PIL import Image

    from studio.ui.browser import canvas_box

    box = canvas_box(page)
    png = page.screenshot(clip=box)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32)


def test_studio_in_headless_chromium(tmp_path):
    from studio.reconstruct import ReconstructionSession, preset
    from studio.ui import Studio, StudioOptions
    from studio.ui.browser import chromium, dismiss_notifications, drag_camera, open_studio
    from studio.ui.demo import sphere_dataset

    t_start = time.monotonic()
    ds = sphere_dataset(n_views=8, size=48, holdout=4, root=tmp_path / "sphere")
    cfg = preset("fast")
    cfg.init.kind = "sphere"
    cfg.init.sphere_subdivisions = 2
    cfg.optim.iterations = 100_000
    session = ReconstructionSession.from_dataset(ds, cfg)
    # Training starts from the page (step 3) so that the browser's software WebGL has the CPU
    # to itself while it loads.
    opts = StudioOptions(autostart=False, initial_mode="mesh only", eval_every=25, mesh_hz=2.0)
    studio = Studio(session, ds, port=free_port(), options=opts).start()
    try:
        with chromium(1000, 700) as (_, page):
            open_studio(page, studio.url)
            dismiss_notifications(page)
            assert wait_until(lambda: len(studio.renderers) == 1)
            renderer = next(iter(studio.renderers.values()))

            # 1. the mesh is drawn: the canvas changes when the mesh node is hidden
            time.sleep(1.0)
            with_mesh = canvas_pixels(page)
            studio.mesh_handle.visible = False
            time.sleep(1.0)
            without_mesh = canvas_pixels(page)
            studio.mesh_handle.visible = True
            changed = (np.abs(with_mesh - without_mesh).max(-1) > 30).mean()
            assert changed > 0.01, f"only {changed:.4f} of the canvas changed when hiding the mesh"

            # 2. a loss weight typed into the GUI reaches the session
            field = page.get_by_label("Mask", exact=True)
            field.fill("3.25")
            field.press("Enter")
            field.press("Tab")
            assert wait_until(lambda: session.weights.mask == pytest.approx(3.25)), session.weights.mask

            # 3. start, then pause: the session and the page's iteration counter stop
            assert session.iteration == 0
            page.get_by_role("button", name="Start").click()
            assert wait_until(lambda: session.iteration > 5)
            page.get_by_role("button", name="Pause").click()
            assert wait_until(lambda: studio.state == "paused")
            time.sleep(1.0)  # the step in flight, the last status refresh
            it = session.iteration
            status = page.get_by_text(re.compile(r"iteration \d+ /")).first
            shown = status.inner_text()
            time.sleep(1.5)
            assert session.iteration == it
            assert status.inner_text() == shown and f"iteration {it} /" in shown, shown
            page.get_by_role("button", name="Resume").wait_for(timeout=5000)

            # 4. a camera drag brings a neural novel view rendered for this client
            page.get_by_label("Render mode").click()
            page.get_by_role("option", name="neural shading").click()
            assert wait_until(lambda: studio.gui_mode.value == "neural shading")
            assert wait_until(lambda: renderer.rendered_full >= 1, timeout=20)
            before, before_full = renderer.rendered, renderer.rendered_full
            drag_camera(page, dx=150, dy=30)
            assert wait_until(lambda: renderer.rendered > before and renderer.rendered_full > before_full, timeout=20)
            assert renderer.rendered_low >= 1 and renderer.errors == []
            time.sleep(1.0)
            neural = canvas_pixels(page)
            assert neural.std() > 5  # an image arrived, not a blank canvas

            shot = os.environ.get("STUDIO_SCREENSHOT")
            if shot:
                Path(shot).parent.mkdir(parents=True, exist_ok=True)
                dismiss_notifications(page)
                page.screenshot(path=shot)
    finally:
        studio.stop()
    assert studio.errors == []
    assert time.monotonic() - t_start < 90
