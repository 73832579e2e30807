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
from studio.overrides import with_settings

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
    from studio.nds.config import preset
    from studio.nds.session import ReconstructionSession
    from studio.ui import Studio, StudioOptions
    from studio.ui.browser import chromium, dismiss_notifications, drag_camera, open_studio
    from studio.ui.demo import sphere_dataset

    t_start = time.monotonic()
    ds = sphere_dataset(n_views=8, size=48, holdout=4, root=tmp_path / "sphere")
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "sphere"})
    cfg = with_settings(cfg, {"init.sphere_subdivisions": 2})
    cfg = with_settings(cfg, {"optim.iterations": 100_000})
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

            # 1. the mesh is drawn: the canvas changes when the mesh node is hidden (polled:
            # software WebGL draws when it gets the CPU)
            assert wait_until(lambda: canvas_pixels(page).std() > 5, timeout=30)
            with_mesh = canvas_pixels(page)
            studio.scene.mesh.visible = False

            def changed() -> float:
                return float((np.abs(with_mesh - canvas_pixels(page)).max(-1) > 30).mean())

            assert wait_until(lambda: changed() > 0.01, timeout=30), f"only {changed():.4f} of the canvas changed when hiding the mesh"
            studio.scene.mesh.visible = True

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
            assert wait_until(lambda: studio.runner.state == "paused")
            status = page.get_by_text(re.compile(r"iteration \d+ /")).first
            # the step in flight ends and the status line catches up with it
            assert wait_until(lambda: f"iteration {session.iteration} /" in status.inner_text(), timeout=20), status.inner_text()
            it, shown = session.iteration, status.inner_text()
            # paused means nothing moves: watched over 1.5 s (an interval to observe, not a wait)
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end:
                assert session.iteration == it
                time.sleep(0.1)
            assert status.inner_text() == shown and f"iteration {it} /" in shown, shown
            page.get_by_role("button", name="Resume").wait_for(timeout=5000)

            # 4. a camera drag brings a neural novel view rendered for this client
            page.get_by_label("Render mode").click()
            page.get_by_role("option", name="neural shading").click()
            assert wait_until(lambda: studio.panels.view.mode.value == "neural shading")
            assert wait_until(lambda: renderer.rendered_full >= 1, timeout=20)
            before, before_full, before_low = renderer.rendered, renderer.rendered_full, renderer.rendered_low
            # low-resolution previews come while the camera moves, at the render thread's pace:
            # keep dragging (back and forth) until one came, however slow the machine
            end, k = time.monotonic() + 60, 0
            while renderer.rendered_low == before_low and time.monotonic() < end:
                drag_camera(page, dx=150 * (-1) ** k, dy=30, steps=24)
                k += 1
            assert renderer.rendered_low > before_low, "no low-resolution preview while the camera moved"
            # and the full-resolution view once it is still
            assert wait_until(lambda: renderer.rendered > before and renderer.rendered_full > before_full, timeout=30)
            assert renderer.errors == []
            assert wait_until(lambda: canvas_pixels(page).std() > 5)  # an image arrived, not a blank canvas

            shot = os.environ.get("STUDIO_SCREENSHOT")
            if shot:
                Path(shot).parent.mkdir(parents=True, exist_ok=True)
                dismiss_notifications(page)
                page.screenshot(path=shot)
    finally:
        studio.stop()
    assert studio.errors == []
    assert time.monotonic() - t_start < 240


DTU65 = Path(__file__).resolve().parents[2] / "shared" / "data" / "dtu_scan65_400"


@pytest.mark.skipif(not DTU65.is_dir(), reason=f"{DTU65} not present")
def test_first_view_frames_the_object_on_dtu(tmp_path):
    """On DTU (cameras close around a loose box) the first view shows the whole skull, large,
    with no camera thumbnail in front of it: in "mask" mode the rendered object is pure white,
    photos and frusta are not."""
    from studio.nds.config import preset
    from studio.data import load_dataset
    from studio.nds.session import ReconstructionSession
    from studio.ui import Studio, StudioOptions
    from studio.ui.browser import chromium, dismiss_notifications, open_studio

    ds = load_dataset(DTU65, holdout=8, pixel_offset=0.375)
    session = ReconstructionSession.from_dataset(ds, preset("default"))
    opts = StudioOptions(autostart=False, initial_mode="mask", eval_every=0)
    studio = Studio(session, ds, port=free_port(), options=opts).start()
    try:
        with chromium(1000, 700) as (_, page):
            open_studio(page, studio.url)
            dismiss_notifications(page)
            assert wait_until(lambda: len(studio.renderers) == 1)
            renderer = next(iter(studio.renderers.values()))
            assert wait_until(lambda: renderer.rendered_full >= 1, timeout=60)

            def white() -> np.ndarray:
                return (canvas_pixels(page) > 240).all(-1)

            assert wait_until(lambda: white().mean() > 0.02, timeout=30), f"white fraction {white().mean():.4f}"
            w = white()
            page.screenshot(path=str(tmp_path / "dtu_first_view.png"))
            ys, xs = np.nonzero(w)
            H, W = w.shape
            # the object's pixels: the largest blob of white near the middle (ignore stray bright pixels)
            y0, y1 = np.percentile(ys, [1, 99])
            x0, x1 = np.percentile(xs, [1, 99])
            print(f"measured: white {w.mean():.3f} of the canvas, rows {y0 / H:.2f}-{y1 / H:.2f}, cols {x0 / W:.2f}-{x1 / W:.2f}")
            assert (y1 - y0) / H >= 0.3, "the object is small in the first view"
            assert y0 > 0.01 * H and y1 < 0.99 * H and x0 > 0.01 * W and x1 < 0.99 * W, "the object is cut off"
            cy, cx = (y0 + y1) / 2 / H, (x0 + x1) / 2 / W
            assert 0.25 < cy < 0.75 and 0.25 < cx < 0.75, "the object is not in the middle"
            shot = os.environ.get("STUDIO_SCREENSHOT_DTU")
            if shot:
                page.screenshot(path=shot)
    finally:
        studio.stop()
    assert studio.errors == []


def test_the_studio_through_the_token_url_in_headless_chromium(tmp_path):
    """The access-token proxy (studio/ui/auth.py) with a real browser: the printed token URL
    connects, a reload without the token still connects (the cookie), a page without the
    token or the cookie gets 403."""
    from studio.nds.config import preset
    from studio.nds.session import ReconstructionSession
    from studio.ui import Studio, StudioOptions
    from studio.ui.auth import open_front
    from studio.ui.browser import chromium, open_studio
    from studio.ui.demo import sphere_dataset

    ds = sphere_dataset(n_views=6, size=32, holdout=3, root=tmp_path / "sphere")
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "sphere", "init.sphere_subdivisions": 1, "optim.iterations": 100_000})
    front = open_front("127.0.0.1", free_port(), token="browser-test-token")  # a given token applies on loopback too
    assert front.proxy is not None and "token=browser-test-token" in front.url
    studio = Studio(ReconstructionSession.from_dataset(ds, cfg), ds, port=front.server.get_port(),
                    options=StudioOptions(autostart=False, initial_mode="mesh only", eval_every=0)).start(front.server)
    try:
        with chromium(800, 600) as (browser, page):
            open_studio(page, front.url)
            assert wait_until(lambda: len(studio.renderers) == 1, timeout=30)
            plain = front.url.partition("?")[0]
            page.goto(plain.rstrip("/") + "/?fixedDpr=1")  # no token in the URL: the cookie carries it
            page.get_by_text("Connected").first.wait_for(timeout=45_000)
            other = browser.new_page()  # a fresh context: neither token nor cookie
            try:
                r = other.goto(plain)
                assert r is not None and r.status == 403
            finally:
                other.close()
    finally:
        studio.stop()
        front.stop()
    assert studio.errors == [], studio.errors

