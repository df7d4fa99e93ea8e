"""`ditaeval view episode` in a real browser: headless system Chromium driven by Playwright.

Starts the command as a user would (its requested port held busy, so it must move on),
opens the printed URL, waits for the scene, moves the Step slider and checks the pixels.
Skips with the reason when Playwright or a system Chromium is missing.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ditaeval.viewer.browser import browser_unavailable, changed_fraction, headless_page, pixel_stats

REASON = browser_unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"viewer browser test skipped: {REASON}")

R_EPISODE = 19  # random agent, FloorPlan227, seed 0: has S, R (steps 12-15) and E
START_TIMEOUT_S = 60.0


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, cache_dir) -> Path:
    """A real `ditaeval run` on the built-in world (geometry and frames): 20 random episodes."""
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path_factory.mktemp("viewer-browser") / "runs" / "random-227"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=20, bootstrap_resamples=20),
        out=out, cache_dir=cache_dir, progress=False)
    return out


class ViewerProcess:
    """`ditaeval view episode ...` as a child process; lines of its stdout and stderr queued."""

    def __init__(self, args: list[str]):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # Ctrl-C in a terminal: a shell starts background jobs (a CI step run with `&`, nohup)
        # with SIGINT ignored, which the viewer would inherit; restore the default first.
        self.process = subprocess.Popen([sys.executable, "-m", "ditaeval.cli", "view", "episode", *args],
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.output.append(line)
            self.lines.put(line)

    def wait_for_url(self, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.process.poll() is not None:
                    break
                continue
            found = re.search(r"viewer: (http://\S+)", line)
            if found:
                return found.group(1)
        raise AssertionError(f"the viewer printed no URL within {timeout_s} s: {''.join(self.output)!r}")

    def stop(self) -> int:
        """Ctrl-C, as a user stops it; killed if it does not exit within 30 s (a loaded
        machine can take more than 10)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)
        return self.process.returncode


def wait_until(condition, timeout_s: float, page) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        page.wait_for_timeout(100)
    return condition()


@pytest.mark.slow
def test_viewer_in_headless_chromium(tiny_run, cache_dir, tmp_path):
    with socket.socket() as holder:  # the requested port is busy: the viewer must take the next one
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        busy_port = holder.getsockname()[1]
        viewer = ViewerProcess([str(R_EPISODE), "--run", str(tiny_run), "--port", str(busy_port),
                                "--cache-dir", str(cache_dir)])
        try:
            url = viewer.wait_for_url(START_TIMEOUT_S)
            assert url.startswith("http://127.0.0.1:") and not url.endswith(f":{busy_port}")
            assert any(f"port {busy_port} is busy" in line for line in viewer.output)

            with headless_page() as page:
                page.open(url, timeout_s=START_TIMEOUT_S)
                # The S, E and R labels reached the browser's scene ...
                assert wait_until(lambda: page.marker_labels() == ["E", "R", "S"], 10, page.page), page.labels
                assert "rotated 4 times in place" in page.text()  # ... and the legend explains them
                assert page.page.get_by_text("Egocentric view").first.is_visible()  # built-in world: frames
                widths = [box["width"] for img in page.page.locator("img").all() if (box := img.bounding_box())]
                assert max(widths, default=0) > 150, widths
                page.page.wait_for_timeout(1000)  # let the software renderer draw a few frames
                before = page.canvas_png()
                variance, colours = pixel_stats(before)
                assert variance > 50 and colours > 50, (variance, colours)  # not a blank canvas

                assert "Step 0" in page.step_panel()
                page.move_slider(3)
                assert wait_until(lambda: "Step 3 of" in page.step_panel(), 10, page.page), page.step_panel()
                assert "LookDown" in page.step_panel() or "distance to the nearest goal" in page.step_panel()

                page.page.wait_for_timeout(800)
                steady = page.canvas_png()
                page.page.wait_for_timeout(300)
                baseline = changed_fraction(steady, page.canvas_png())  # nothing moved: (almost) no change
                page.click_checkbox("Marker labels")  # hiding the S/E/R labels changes the picture
                page.page.wait_for_timeout(800)
                hidden = changed_fraction(steady, page.canvas_png())
                assert hidden > baseline + 1e-4, (hidden, baseline)
                page.screenshot(tmp_path / "viewer.png")
        finally:
            code = viewer.stop()
    assert code == 0, "".join(viewer.output)
    assert "viewer stopped" in "".join(viewer.output)
