"""Screenshot of the rerun dashboard of a recording, for the README: the web viewer in headless chromium.

Serves `recording.rrd` with `rerun --serve-web` on loopback, points headless chromium at it
(tools/browser.py: software WebGL, no display and no GPU needed) and saves what the viewer shows
after `--wait-s` of real time. Needs a `chromium` on PATH (Debian: `apt-get install chromium`).

    python tools/screenshot_dashboard.py RUN_DIR/recording.rrd --out docs/dashboard.png
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.browser import Browser, chromium, free_port  # noqa: E402


def rerun_binary() -> Path:
    """The viewer binary itself (the `rerun` script runs it as a child, which a SIGTERM to the script would orphan)."""
    import rerun_cli

    return Path(rerun_cli.__file__).with_name("rerun")


def wait_http(url: str, timeout_s: float) -> None:
    """Until `url` answers (the web viewer is up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url, timeout=2).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd", type=Path, help="a recording (e.g. RUN_DIR/recording.rrd)")
    parser.add_argument("--out", type=Path, default=Path("docs/dashboard.png"))
    parser.add_argument("--size", default="1600,1000", help="window width,height in px")
    parser.add_argument("--wait-s", type=float, default=150.0, help="seconds the viewer gets to load "
                        "(a 130 MB recording took about 90 s on a busy 2-core machine)")
    args = parser.parse_args()
    binary = chromium()
    if binary is None:
        print("no chromium on PATH: install it (Debian: apt-get install chromium)", file=sys.stderr)
        return 2
    grpc, web = free_port(), free_port()
    viewer = subprocess.Popen([str(rerun_binary()), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
                               "--web-viewer-port", str(web), "--renderer", "webgl", str(args.rrd)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_http(f"http://127.0.0.1:{web}/", 60.0)
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        url = f"http://127.0.0.1:{web}/?url={source}&renderer=webgl"
        args.out.parent.mkdir(parents=True, exist_ok=True)
        width, height = (int(v) for v in args.size.split(","))
        with Browser(binary, (width, height)) as browser:
            browser.open(url)
            time.sleep(args.wait_s)
            browser.screenshot(args.out.resolve())
    finally:
        viewer.terminate()
        viewer.wait(10)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
