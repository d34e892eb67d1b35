"""Look at a running viewer page in Debian's chromium (Playwright) and say what it shows.

Reusable against any viewer URL (the browser test's own viewer, or the page ``aerotwin up`` serves):

    report = check_page("http://127.0.0.1:8080/", Path("artifacts/viewer.png"), min_points=1, min_meshes=1)
    assert report.points_shown > 0 and report.mesh_pixels > 500

Two independent witnesses: the page's own state (the panel the viewer renders into the DOM: points shown,
mesh tiles, the bus line) and the rendered pixels of the WebGL canvas: saturated pixels are points (on the
height or drone ramps), and the mesh pixels are those that change when only the page's "Show mesh tiles"
box is unticked (the tiles' raw points stay hidden under "Meshes replace points", so nothing else moves).
"""

from __future__ import annotations

import contextlib
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1280, "height": 800}


@dataclass
class PageReport:
    url: str
    screenshot: Path
    points_shown: int = 0
    points_received: int = 0
    mesh_tiles: int = 0
    drones: int = 0
    bus_line: str = ""
    bus_unreachable: bool = False
    point_pixels: int = 0
    mesh_pixels: int = 0
    panel_text: str = ""
    console_errors: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (f"{self.url}: shown {self.points_shown:,} / received {self.points_received:,} points, "
                f"{self.mesh_tiles} mesh tiles, {self.point_pixels} point px, {self.mesh_pixels} mesh px, "
                f"bus: {self.bus_line!r} → {self.screenshot}")


def _number(pattern: str, text: str) -> int:
    m = re.search(pattern, text)
    return int(m.group(1).replace(",", "")) if m else 0


def read_panel(text: str, report: PageReport) -> None:
    report.panel_text = text
    report.points_shown = _number(r"Points shown\s+([\d,]+)", text)
    report.points_received = _number(r"of\s+([\d,]+)\s+received", text)
    report.mesh_tiles = _number(r"mesh tiles\s+(\d+)", text)
    report.drones = _number(r"drones\s+(\d+)", text)
    line = next((ln for ln in text.splitlines() if "Bus:" in ln or "BUS UNREACHABLE" in ln), "")
    report.bus_line = line.strip()
    report.bus_unreachable = "BUS UNREACHABLE" in text


def _scene(png: bytes, viewport: dict):
    """The scene area of a screenshot as int16 RGB: the panel (top right), the WebGL notice (top left) and the
    axes gizmo (bottom left) cut away."""
    import io

    import matplotlib.image as mpimg
    import numpy as np

    img = mpimg.imread(io.BytesIO(png), format="png")[..., :3]
    img = np.rint(img * 255).astype(np.int16) if img.dtype != np.uint8 else img.astype(np.int16)
    w, h = viewport["width"], viewport["height"]
    return img[int(0.2 * h):int(0.9 * h), int(0.08 * w):int(0.72 * w)]


def point_pixels(png: bytes, viewport: dict = VIEWPORT) -> int:
    """Saturated pixels (max − min channel > 60): the point ramps; the white page and grey UI never are."""
    scene = _scene(png, viewport)
    return int(((scene.max(axis=2) - scene.min(axis=2)) > 60).sum())


def changed_pixels(png_a: bytes, png_b: bytes, viewport: dict = VIEWPORT) -> int:
    a, b = _scene(png_a, viewport), _scene(png_b, viewport)
    return int((abs(a - b).sum(axis=2) > 60).sum())


def stable_screenshot(page, path: str | None = None, settle_s: float = 2.0, timeout: float = 30.0) -> bytes:
    """A screenshot once the scene has stopped changing: two shots ``settle_s`` apart that differ in fewer than
    0.2 % of the scene's pixels (software WebGL on a busy machine may take many seconds for a fade-in or a big
    upload; a fixed sleep would race it). After ``timeout`` the last shot is returned."""
    time.sleep(settle_s)
    last = page.screenshot()
    end = time.monotonic() + timeout
    area = int(0.7 * VIEWPORT["height"]) * int(0.64 * VIEWPORT["width"])
    while time.monotonic() < end:
        time.sleep(settle_s)
        png = page.screenshot()
        if changed_pixels(last, png) < 0.002 * area:
            last = png
            break
        last = png
    if path:
        Path(path).write_bytes(last)
    return last


def check_page(url: str, screenshot: Path, *, min_points: int = 1, min_meshes: int = 0, timeout: float = 60.0,
               settle_s: float = 2.0, expect_unreachable: bool = False) -> PageReport:
    """Load ``url``, wait until the panel reports at least ``min_points`` shown points and ``min_meshes`` mesh
    tiles (or the bus-unreachable line when ``expect_unreachable``), let WebGL draw, save a screenshot, classify
    its pixels. Returns what it found (it never asserts: the caller decides)."""
    from playwright.sync_api import sync_playwright

    report = PageReport(url, Path(screenshot))
    report.screenshot.parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.on("console", lambda m: report.console_errors.append(m.text) if m.type == "error" else None)
            page.goto(url)
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                try:
                    read_panel(page.inner_text("body", timeout=5000), report)
                except Exception:  # the page is still building its DOM
                    pass
                if expect_unreachable and report.bus_unreachable:
                    break
                if (not expect_unreachable and report.points_shown >= min_points
                        and report.mesh_tiles >= min_meshes):
                    break
                time.sleep(0.5)
            png = stable_screenshot(page, str(report.screenshot), settle_s)  # software WebGL takes its time
            read_panel(page.inner_text("body"), report)
            report.point_pixels = point_pixels(png)
            if report.mesh_tiles:
                page.get_by_label("Show mesh tiles").click()
                without = stable_screenshot(page, str(report.screenshot.with_name(report.screenshot.stem + "_nomesh.png")),
                                            settle_s)
                report.mesh_pixels = changed_pixels(png, without)
                page.get_by_label("Show mesh tiles").click()  # leave the page as it was
        finally:
            browser.close()
    return report


@contextlib.contextmanager
def open_page(url: str):
    """A chromium page on ``url`` (for tests that watch a page change over time)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(url)
            yield page
        finally:
            browser.close()


def wait_panel(page, pred, timeout: float = 30.0) -> PageReport:
    """Poll the page's panel until ``pred(report)`` holds (or the timeout); returns the last reading."""
    report = PageReport(page.url, Path())
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            read_panel(page.inner_text("body", timeout=5000), report)
        except Exception:
            pass
        if pred(report):
            break
        time.sleep(0.3)
    return report


if __name__ == "__main__":  # python tests/viewer_page.py http://127.0.0.1:8080/ [shot.png]
    import sys

    r = check_page(sys.argv[1], Path(sys.argv[2] if len(sys.argv) > 2 else "artifacts/viewer_page.png"))
    print(r.summary())
