"""Drive the studio in a real headless browser (Debian's chromium through Playwright).

Used by the end-to-end test, the benchmark's browser mode and the screenshot of the README:

    python -m studio.ui.browser screenshot assets/screenshot.png [--data DIR] [--iterations 250]

Chromium runs offline with SwiftShader WebGL (the flags below); Playwright's own browser
downloads are never used: install ``chromium`` (apt) and ``playwright`` (pip).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-dev-shm-usage",
]


def browser_missing() -> str | None:
    """Why no browser test can run here (None when chromium and playwright are installed)."""
    if not (Path(CHROMIUM).is_file() or shutil.which("chromium")):
        return f"{CHROMIUM} not found (apt-get install -y chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is missing (pip install playwright; do not run `playwright install`)"
    return None


@contextlib.contextmanager
def chromium(width: int = 1400, height: int = 850):
    """A headless chromium page (yields ``(browser, page)``)."""
    from playwright.sync_api import sync_playwright

    exe = CHROMIUM if Path(CHROMIUM).is_file() else shutil.which("chromium")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            yield browser, page
        finally:
            browser.close()


def open_studio(page, url: str, timeout_s: float = 45.0) -> None:
    """Load the studio (``?fixedDpr=1`` for stable canvas sizes) and wait for "Connected"."""
    base, _, query = url.partition("?")  # a token URL keeps its query (studio.ui.auth)
    page.goto(base.rstrip("/") + "/?fixedDpr=1" + (f"&{query}" if query else ""))
    page.get_by_text("Connected").first.wait_for(timeout=timeout_s * 1000)


def dismiss_notifications(page) -> None:
    """Close the "Software WebGL rendering detected" and other notifications."""
    for _ in range(5):
        buttons = page.locator(".mantine-Notification-root button")
        if buttons.count() == 0:
            return
        with contextlib.suppress(Exception):
            buttons.first.click(timeout=1000)
        time.sleep(0.2)


def canvas_box(page) -> dict:
    """{"x", "y", "width", "height"} of the 3D canvas in page pixels."""
    return page.locator("canvas").first.bounding_box()


def drag_camera(page, dx: float = 120, dy: float = 40, steps: int = 12, start: tuple[float, float] | None = None) -> None:
    """Orbit the camera with a left-button mouse drag on the canvas."""
    box = canvas_box(page)
    x0, y0 = start if start is not None else (box["x"] + box["width"] * 0.35, box["y"] + box["height"] * 0.5)
    page.mouse.move(x0, y0)
    page.mouse.down()
    for k in range(1, steps + 1):
        page.mouse.move(x0 + dx * k / steps, y0 + dy * k / steps)
        time.sleep(0.03)
    page.mouse.up()


def screenshot_studio(out: Path, data: str | None, iterations: int, preset: str, width: int, height: int) -> Path:
    """Train the studio on a dataset for ``iterations`` steps, open it and save a screenshot."""
    from studio.data import load_dataset
    from studio.nds.session import ReconstructionSession
    from studio.nds.config import preset as make_preset
    from studio.ui.server import Studio, StudioOptions

    if data is None:
        from studio.data.default_scene import default_scene

        data = str(default_scene())
    ds = load_dataset(data, holdout=8)
    session = ReconstructionSession.from_dataset(ds, make_preset(preset))
    studio = Studio(session, ds, port=8097, options=StudioOptions(eval_every=50)).start()
    try:
        while session.iteration < iterations:
            time.sleep(0.5)
        with chromium(width, height) as (_, page):
            open_studio(page, studio.url)
            dismiss_notifications(page)
            if ds.heldout is not None:
                studio.show_comparison("heldout", 0)
            deadline = time.time() + 30
            while time.time() < deadline and not any(r.rendered_full for r in studio.renderers.values()):
                time.sleep(0.2)
            time.sleep(2.5)  # the full-resolution view and the plots arrive
            dismiss_notifications(page)
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
    finally:
        studio.stop()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studio.ui.browser")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sp = sub.add_parser("screenshot", help="train a while, then save a screenshot of the studio")
    sp.add_argument("out", type=Path)
    sp.add_argument("--data", default=None, help="dataset folder (default: the embedded satellite)")
    sp.add_argument("--iterations", type=int, default=250)
    sp.add_argument("--preset", default="fast")
    sp.add_argument("--width", type=int, default=1400)
    sp.add_argument("--height", type=int, default=1000)
    a = ap.parse_args(argv)
    reason = browser_missing()
    if reason:
        print(f"cannot take a screenshot: {reason}", file=sys.stderr)
        return 2
    print(screenshot_studio(a.out, a.data, a.iterations, a.preset, a.width, a.height))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
