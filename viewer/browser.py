"""Headless Chromium driven over the DevTools protocol: screenshots of the viewer once its scene is drawn.

For the tests, the benchmark and the README's picture (``python -m viewer.browser URL OUT.png``).
``chromium --screenshot`` alone takes its picture after a fixed (virtual) time, whether the scene
has arrived or not; here the page is captured again and again until a condition on the picture
holds (the cloud is drawn), so a slow machine waits longer instead of failing. WebGL runs on
SwiftShader, Chromium's CPU rasteriser, so no GPU or display is needed.
"""
from __future__ import annotations

import io
import json
import queue
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Callable

import numpy as np

NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = ("--headless", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--ignore-gpu-blocklist", "--no-first-run", "--no-default-browser-check", "--disable-extensions",
         "--hide-scrollbars", "--mute-audio")
# the viewer's own notice that WebGL runs in software is true here and hides part of the scene
HIDE_NOTICES = "const s=document.createElement('style');s.textContent='.mantine-Notifications-root{display:none!important}';" \
               "document.head.appendChild(s);"


def find_chromium() -> str | None:
    """The path of a Chromium (or Chrome) executable, or None."""
    return next((p for p in map(shutil.which, NAMES) if p), None)


class Browser:
    """One headless Chromium with one page; use as a context manager (the process ends on exit)."""

    def __init__(self, width: int = 1200, height: int = 800, executable: str | None = None):
        from websockets.sync.client import connect

        exe = executable or find_chromium()
        if exe is None:
            raise FileNotFoundError("no chromium executable found (Debian: apt-get install chromium)")
        self.width, self.height = width, height
        self._profile = tempfile.mkdtemp(prefix="mvsrecon-chromium-")
        self._proc = subprocess.Popen([exe, *FLAGS, "--remote-debugging-port=0", f"--user-data-dir={self._profile}",
                                       f"--window-size={width},{height}", "about:blank"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            port = self._devtools_port()
            page = next(t for t in self._targets(port) if t.get("type") == "page")
            self._ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        except BaseException:
            self.close()
            raise
        self._id = 0
        self._seen: set[str] = set()
        self.send("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def _devtools_port(self, timeout: float = 30.0) -> int:
        """The port chromium's stderr announces; stderr is read to its end in a thread (a chatty
        chromium would block on a full pipe)."""
        lines: queue.Queue[str | None] = queue.Queue()

        def drain(stream) -> None:  # noqa: ANN001
            for line in stream:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=drain, args=(self._proc.stderr,), daemon=True).start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                raise RuntimeError(f"chromium exited (code {self._proc.wait()}) before its DevTools server started")
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if m:
                return int(m.group(1))
        raise TimeoutError("chromium did not start its DevTools server")

    @staticmethod
    def _targets(port: int) -> list[dict]:
        for _ in range(50):
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                targets = json.load(r)
            if any(t.get("type") == "page" for t in targets):
                return targets
            time.sleep(0.1)
        raise RuntimeError("chromium opened no page")

    def send(self, method: str, **params) -> dict:
        """Call DevTools ``method``; its result (the events that arrive meanwhile are kept by name)."""
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv(timeout=120))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self._seen.add(msg["method"])

    def _wait_event(self, name: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while name not in self._seen:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {name} within {timeout:.0f} s")
            try:
                msg = json.loads(self._ws.recv(timeout=left))
            except TimeoutError:
                continue
            if "method" in msg:
                self._seen.add(msg["method"])

    def open(self, url: str, timeout: float = 60.0) -> None:
        """Load ``url`` and wait for its load event."""
        self.send("Page.enable")
        self._seen.discard("Page.loadEventFired")
        self.send("Page.navigate", url=url)
        self._wait_event("Page.loadEventFired", timeout)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page."""
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def screenshot(self) -> np.ndarray:
        """(H,W,3) uint8 picture of the page now."""
        import base64

        from PIL import Image

        data = base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def wait_for(self, ready: Callable[[np.ndarray], bool], timeout: float = 60.0, interval: float = 0.5) -> np.ndarray:
        """Screenshots until ``ready(picture)``; the last picture (TimeoutError when it never was)."""
        deadline = time.monotonic() + timeout
        while True:
            picture = self.screenshot()
            if ready(picture):
                return picture
            if time.monotonic() > deadline:
                raise TimeoutError(f"the page was not ready within {timeout:.0f} s")
            time.sleep(interval)

    def close(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None:
            ws.close()
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def differs_from_background(picture: np.ndarray, background: tuple[int, int, int] = (255, 255, 255),
                            share: float = 0.02) -> bool:
    """True when more than ``share`` of the pixels differ from ``background``: something is drawn."""
    return float((np.abs(picture.astype(int) - background).sum(-1) > 30).mean()) > share


def drawn_in(picture: np.ndarray, box: tuple[float, float, float, float] = (0.1, 0.2, 0.6, 0.8),
             share: float = 0.2, background: tuple[int, int, int] = (255, 255, 255)) -> bool:
    """True when more than ``share`` of the pixels in ``box`` (left, top, right, bottom, as fractions
    of the picture; the default keeps clear of the control panel at the top right) differ from
    ``background``: the scene, not only the panel, is drawn."""
    h, w = picture.shape[:2]
    l, t, r, b = box
    return differs_from_background(picture[int(t * h): int(b * h), int(l * w): int(r * w)], background, share)


def main(argv: list[str] | None = None) -> None:
    """``python -m viewer.browser URL OUT.(png|jpg) [WIDTH HEIGHT]``: the README's picture of a viewer."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    url, out = args[0], Path(args[1])
    width, height = (int(args[2]), int(args[3])) if len(args) > 3 else (1200, 800)
    with Browser(width, height) as browser:
        browser.open(url)
        time.sleep(1.0)
        browser.evaluate(HIDE_NOTICES)
        browser.wait_for(differs_from_background, timeout=120)
        time.sleep(3.0)  # thumbnails and the rest of the scene
        from PIL import Image

        Image.fromarray(browser.screenshot()).save(out, quality=85)  # quality: for a .jpg
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
