"""Show a 3D Tiles tileset in Debian's chromium with three.js + 3d-tiles-renderer, and say what the page shows.

    report = show_tileset(Path("out/tileset.json"), Path("artifacts/tiles.png"))
    assert report["loaded"] == report["contents"] and report["lit_pixels"] > 1000

A loopback HTTP server (free port) serves ``tests/js`` (the page and its pinned npm packages) at ``/`` and
the tileset's folder at ``/data/``, as a web server serves a tileset to CesiumJS. The two witnesses are the
page's own count (``window.tilesState`` and the ``#status`` line, from the renderer's ``load-model`` events)
and the screenshot's pixels that differ from the page's background colour.
"""

from __future__ import annotations

import functools
import http.server
import threading
import time
from pathlib import Path

from viewer_page import CHROMIUM, CHROMIUM_ARGS

JS = Path(__file__).resolve().parent / "js"
BACKGROUND = (0x10, 0x18, 0x20)
VIEWPORT = {"width": 960, "height": 640}


class _Handler(http.server.SimpleHTTPRequestHandler):
    data: Path = JS

    def translate_path(self, path: str) -> str:
        p = path.split("?", 1)[0].split("#", 1)[0]
        if p.startswith("/data/"):
            return str(self.data / p[len("/data/"):])
        return super().translate_path(path)

    def log_message(self, *args) -> None:  # quiet: pytest shows failures, not every GET
        pass


def lit_pixels(png: bytes) -> int:
    """Pixels whose colour differs from the page background by more than 30 (sum of |ΔRGB|)."""
    import io

    import matplotlib.image as mpimg
    import numpy as np

    img = mpimg.imread(io.BytesIO(png), format="png")[..., :3]
    img = np.rint(img * 255).astype(np.int16) if img.dtype != np.uint8 else img.astype(np.int16)
    img = img[40:]  # the status line
    return int((np.abs(img - np.array(BACKGROUND, np.int16)).sum(axis=2) > 30).sum())


def show_tileset(tileset: Path, screenshot: Path, timeout: float = 60.0, settle_s: float = 1.5) -> dict:
    """Serve, open, wait until every content tile has loaded (or one failed, or ``timeout``), screenshot.
    Returns the page's state plus ``lit_pixels``, ``status`` and ``console_errors``; never asserts."""
    from playwright.sync_api import sync_playwright

    handler = type("H", (_Handler,), {"data": Path(tileset).resolve().parent})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(JS)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/tileset_page.html?tileset=/data/{Path(tileset).name}"
    screenshot = Path(screenshot)
    screenshot.parent.mkdir(parents=True, exist_ok=True)
    errors: list[str] = []
    state: dict = {}
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url)
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    state = page.evaluate("() => window.tilesState ? {...window.tilesState} : null") or {}
                    if state.get("failed") or (state.get("contents") and state.get("loaded", 0) >= state["contents"]):
                        break
                    time.sleep(0.25)
                time.sleep(settle_s)  # software WebGL draws the last tiles' first frames
                state = page.evaluate("() => window.tilesState ? {...window.tilesState} : null") or {}
                state["status"] = page.inner_text("#status")
                state["lit_pixels"] = lit_pixels(page.screenshot(path=str(screenshot)))
            finally:
                browser.close()
    finally:
        server.shutdown()
        server.server_close()
    state["console_errors"] = errors
    state["url"] = url
    return state


if __name__ == "__main__":  # python tests/tiles_page.py OUT/tileset.json [shot.png]
    import json
    import sys

    shot = Path(sys.argv[2] if len(sys.argv) > 2 else "artifacts/tiles.png")
    print(json.dumps(show_tileset(Path(sys.argv[1]), shot)))
