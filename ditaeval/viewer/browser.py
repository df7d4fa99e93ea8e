"""Drive the viewer in headless Chromium (tests and the README screenshot).

Uses Playwright's Python API (the ``test`` extra) with the system's Chromium
(``/usr/bin/chromium`` on Debian); it never downloads a browser. WebGL runs on SwiftShader
(software), which this Chromium picks by itself for a headless page without a GPU.
"""

from __future__ import annotations

import io
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader")
VIEWPORT = {"width": 1000, "height": 680}
PANEL_WIDTH = 340  # viser's control panel covers the right of the canvas


def find_chromium() -> str | None:
    """Path of a system Chromium, or None."""
    for candidate in CHROMIUM_CANDIDATES:
        if Path(candidate).is_file():
            return candidate
    return shutil.which("chromium")


def browser_unavailable() -> str | None:
    """Why the browser cannot run here (a skip reason), or None when it can."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    if find_chromium() is None:
        return "no system Chromium (apt-get install chromium); the viewer's browser test needs one"
    return None


def decode_viser_frame(payload: bytes) -> list[dict]:
    """Messages of one viser websocket frame: [8 B inner size][8 B zstd size][zstd msgpack]..."""
    import msgspec
    import zstandard

    inner = int.from_bytes(payload[:8], "little")
    size = int.from_bytes(payload[8:16], "little")
    body = zstandard.ZstdDecompressor().decompress(payload[16:16 + size], max_output_size=inner)
    return list(msgspec.msgpack.decode(body).get("messages", ()))


class ViewerPage:
    """One headless page on a viewer URL; records the scene labels the browser received."""

    def __init__(self, page):
        self.page = page
        self.labels: dict[str, str] = {}  # scene node name -> label text
        self.console: list[str] = []
        page.on("console", lambda message: self.console.append(message.text))
        page.on("websocket", self._watch)

    def _watch(self, websocket) -> None:
        def received(payload) -> None:
            if not isinstance(payload, bytes | bytearray):
                return
            for message in decode_viser_frame(bytes(payload)):
                if message.get("type") == "LabelMessage":
                    self.labels[message["name"]] = message["props"]["text"]
                elif message.get("type") == "RemoveSceneNodeMessage":
                    self.labels.pop(message.get("name"), None)

        websocket.on("framereceived", received)

    def open(self, url: str, timeout_s: float = 30.0) -> float:
        """Load the viewer and wait until its scene and GUI are there; returns seconds taken."""
        started = time.perf_counter()
        self.page.goto(url, timeout=timeout_s * 1000)
        self.page.wait_for_selector("canvas", timeout=timeout_s * 1000)
        self.page.get_by_text("distance to the nearest goal").first.wait_for(timeout=timeout_s * 1000)
        deadline = time.monotonic() + timeout_s
        while not self.marker_labels() and time.monotonic() < deadline:
            self.page.wait_for_timeout(100)
        self.dismiss_notifications()
        return time.perf_counter() - started

    def dismiss_notifications(self) -> None:
        """Hide viser's toasts (e.g. 'Software WebGL rendering detected') from screenshots."""
        self.page.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")

    def marker_labels(self) -> list[str]:
        return sorted(text for name, text in self.labels.items() if name.startswith("/episode/marker_labels/"))

    def text(self, selector: str = "body") -> str:
        return self.page.inner_text(selector)

    def step_panel(self) -> str:
        """Text of the 'Current step' panel."""
        return self.page.get_by_text("distance to the nearest goal").first.locator("xpath=..").inner_text()

    def move_slider(self, presses: int, key: str = "ArrowRight") -> None:
        """Move the first slider (Step) by keyboard, as a user would."""
        thumb = self.page.locator("[role=slider]").first
        thumb.focus()
        for _ in range(presses):
            thumb.press(key)

    def click_checkbox(self, label: str) -> None:
        self.page.get_by_label(label).first.click()

    def canvas_png(self) -> bytes:
        """Screenshot of the 3D canvas left of the control panel."""
        box = self.page.locator("canvas").first.bounding_box()
        clip = {"x": box["x"], "y": box["y"], "width": max(box["width"] - PANEL_WIDTH, 1), "height": box["height"]}
        return self.page.screenshot(clip=clip, animations="disabled", caret="hide")

    def screenshot(self, path: Path | None = None) -> bytes:
        return self.page.screenshot(path=None if path is None else str(path), animations="disabled", caret="hide")


@contextmanager
def headless_page(viewport: dict | None = None) -> Iterator[ViewerPage]:
    """A fresh headless Chromium page (own user-data dir), closed afterwards."""
    from playwright.sync_api import sync_playwright

    executable = find_chromium()
    with tempfile.TemporaryDirectory(prefix="ditaeval-chromium-") as profile, sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=executable, args=list(CHROMIUM_ARGS), headless=True,
            viewport=viewport or VIEWPORT)
        try:
            yield ViewerPage(context.new_page())
        finally:
            context.close()


def pixel_stats(png: bytes) -> tuple[float, int]:
    """(variance of the grey levels, number of distinct colours) of a PNG screenshot."""
    from PIL import Image

    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    distinct = len(np.unique(pixels.reshape(-1, 3).astype(np.uint8), axis=0))
    return float(pixels.mean(axis=2).var()), distinct


def changed_fraction(png_a: bytes, png_b: bytes) -> float:
    """Share of pixels that differ between two screenshots of the same size."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png_a)).convert("RGB"), dtype=np.int16)
    b = np.asarray(Image.open(io.BytesIO(png_b)).convert("RGB"), dtype=np.int16)
    return float((np.abs(a - b).max(axis=2) > 8).mean())


def save_screenshot(url: str, out: Path, step: int = 0, viewport: dict | None = None, settle_s: float = 2.0) -> None:
    """Open a running viewer, move the Step slider to ``step`` and save a PNG of the page."""
    with headless_page(viewport) as page:
        page.open(url)
        if step:
            page.move_slider(step)
        page.page.wait_for_timeout(settle_s * 1000)
        page.screenshot(Path(out))


def main(argv: list[str] | None = None) -> None:
    """``python -m ditaeval.viewer.browser URL OUT.png [--step N]`` (e.g. the README screenshot)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("url")
    parser.add_argument("out", type=Path)
    parser.add_argument("--step", type=int, default=0)
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=860)
    args = parser.parse_args(argv)
    reason = browser_unavailable()
    if reason:
        raise SystemExit(f"error: {reason}")
    save_screenshot(args.url, args.out, args.step, {"width": args.width, "height": args.height})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
