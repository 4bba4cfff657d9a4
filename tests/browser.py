"""A real browser for tests: Debian's headless Chromium, driven over the DevTools protocol
(websocket-client), rendering WebGL with SwiftShader (no GPU here)."""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import websocket
from PIL import Image

from .helpers import require_program


class Page:
    """One tab: ``goto`` a URL (a new tab, so that no navigation across origins detaches it),
    ``screenshot`` it (a PIL image)."""

    def __init__(self, port: int, width: int, height: int) -> None:
        self.port, self.width, self.height = port, width, height
        self._ws: websocket.WebSocket | None = None
        self._id = 0

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def goto(self, url: str) -> None:
        if self._ws is not None:
            self._ws.close()
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}/json/new?{url}", method="PUT")
        tab = json.loads(urllib.request.urlopen(req, timeout=10).read())
        self._ws = websocket.create_connection(tab["webSocketDebuggerUrl"], timeout=60, suppress_origin=True)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=self.width,
            height=self.height,
            deviceScaleFactor=1,
            mobile=False,
        )

    def screenshot(self) -> Image.Image:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()


@contextmanager
def chromium(width: int = 1600, height: int = 900) -> Iterator[Page]:
    """Headless Chromium with one page of ``width`` x ``height`` CSS pixels; stopped at exit."""
    exe = require_program("chromium")
    profile = Path(tempfile.mkdtemp(prefix="ndmpc-chromium-"))
    proc = subprocess.Popen(
        # --disable-dev-shm-usage: a container's /dev/shm (64 MB) is too small for the viewer
        [
            exe,
            "--headless=new",
            "--no-sandbox",
            "--disable-dev-shm-usage",
            "--disable-gpu-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist",
            "--no-first-run",
            "--no-default-browser-check",
            f"--window-size={width},{height}",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    page = None
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not port_file.exists() or not port_file.read_text().strip():
            assert proc.poll() is None, f"chromium exited with {proc.returncode}"
            assert time.monotonic() < deadline, "chromium never opened its DevTools port"
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        page = Page(port, width, height)
        yield page
    finally:
        if page is not None:
            page.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)


def wait_for_screen(page: Page, ready: Callable[[Image.Image], bool], timeout_s: float) -> Image.Image:
    """Screenshots until ``ready`` holds for one (returned), or ``timeout_s`` passes (the last
    one returned: the caller's assertion then says what is missing)."""
    deadline = time.monotonic() + timeout_s
    while True:
        shot = page.screenshot()
        if ready(shot) or time.monotonic() > deadline:
            return shot
        time.sleep(2.0)


def colour_pixels(img: Image.Image, rgb: tuple[int, int, int], box: tuple[int, int, int, int], tol: int = 40) -> int:
    """How many pixels of ``img`` within ``box`` (left, top, right, bottom) are within ``tol``
    of ``rgb`` in every channel."""
    import numpy as np

    a = np.asarray(img.crop(box), dtype=int)
    return int((np.abs(a - np.array(rgb)) <= tol).all(axis=2).sum())
