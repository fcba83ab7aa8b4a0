"""Headless chromium driven over the DevTools protocol: open a page, let it run in real time, take screenshots.

Chromium's `--screenshot` with `--virtual-time-budget` suits a finished page, not rerun's web viewer on a
live gRPC stream: virtual time waits on network fetches that never end, and the shot showed the viewer
still loading its application bundle. Here the page runs in real time and a screenshot is taken when
asked. Software WebGL through SwiftShader: no display and no GPU needed. Needs `chromium` on PATH
(Debian: `apt-get install chromium`) and the `websocket-client` package (the dev extra).
"""

from __future__ import annotations

import base64
import itertools
import json
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import websocket


def chromium() -> str | None:
    """The chromium binary on PATH, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    """A loopback TCP port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    """A headless chromium with one tab; verbs `open` a URL, `screenshot` it. A context manager."""

    def __init__(self, binary: str, size: tuple[int, int] = (1600, 1000), start_timeout_s: float = 90.0) -> None:
        self._profile = tempfile.TemporaryDirectory(prefix="dslp-chromium-")
        port = free_port()
        self._proc = subprocess.Popen(
            [binary, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--window-size={size[0]},{size[1]}", f"--remote-debugging-port={port}", "--remote-allow-origins=*",
             f"--user-data-dir={self._profile.name}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        tab = self._page_tab(port, start_timeout_s)
        self._ws = websocket.create_connection(tab["webSocketDebuggerUrl"], timeout=60, suppress_origin=True)
        self._ids = itertools.count(1)

    def _page_tab(self, port: int, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2) as r:
                    tabs = json.load(r)
                return next(t for t in tabs if t["type"] == "page")
            except (OSError, StopIteration, ValueError):
                if self._proc.poll() is not None or time.monotonic() > deadline:
                    self.close()
                    raise RuntimeError(f"chromium did not open its DevTools port within {timeout_s:.0f} s "
                                       f"(exit code {self._proc.poll()})") from None
                time.sleep(0.3)

    def _call(self, method: str, **params) -> dict:
        msg_id = next(self._ids)
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        while True:  # events arrive in between; the reply carries our id
            msg = json.loads(self._ws.recv())
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise RuntimeError(f"chromium {method}: {msg['error']}")
                return msg.get("result", {})

    def open(self, url: str, timeout_s: float = 120.0) -> None:
        """Navigate the tab to `url` and wait for its load event; the page then runs in real time.

        A screenshot before the load event is refused ("Not attached to an active page").
        """
        self._call("Page.enable")
        self._call("Page.navigate", url=url)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._ws.settimeout(max(deadline - time.monotonic(), 0.1))
            if json.loads(self._ws.recv()).get("method") == "Page.loadEventFired":
                self._ws.settimeout(60)
                return
        raise RuntimeError(f"{url} did not load within {timeout_s:.0f} s")

    def screenshot(self, path: Path) -> Path:
        """What the tab shows now, as a PNG at `path`."""
        path.write_bytes(base64.b64decode(self._call("Page.captureScreenshot", format="png")["data"]))
        return path

    def close(self) -> None:
        """End chromium and remove its profile."""
        if getattr(self, "_ws", None) is not None:
            self._ws.close()
        self._proc.terminate()
        try:
            self._proc.wait(30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(10)
        self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
