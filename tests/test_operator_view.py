"""What an operator sees of `dslp-agent run`: status lines when piped, the dashboard recording, the run's plot."""

import os
import re
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rerun.chunk import RrdReader

from agent.status_view import read_learner_progress
from tests.support import free_port, private_bus_toml
from tools.browser import Browser, chromium

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(scope="module")
def piped_run(tmp_path_factory):
    """`dslp-agent run --viz save --duration 30s`, its output captured by a pipe: (run dir, stderr)."""
    root = tmp_path_factory.mktemp("piped_run")
    config = root / "config.toml"
    config.write_text(private_bus_toml())
    out = root / "run"
    cmd = [sys.executable, "-c", "from agent.cli import main; main()", "run", "--config", str(config), "--world",
           "grid", "--duration", "30s", "--pace", "capped", "--viz", "save", "--no-learner", "--weights",
           "untrained", "--out", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, HOME=str(root / "home"), OMP_NUM_THREADS="1"),
                          capture_output=True, text=True, timeout=540)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stderr


@pytest.mark.timeout(600)
def test_piped_output_shows_a_status_line_every_10_s(piped_run) -> None:
    _, err = piped_run
    lines = [line for line in err.splitlines() if "agent.status_view" in line]
    assert len(lines) >= 2, err[-3000:]
    last = lines[-1]
    assert re.search(r"sim time \d+:\d\d of 0:30", last) and "ETA" in last
    assert re.search(r"samples \d+ \(acked \d+, pending \d+\)", last)
    assert "model untrained" in last and "frames" in last and "inference" in last and "lane F1" in last
    stamps = [int(h) * 3600 + int(m) * 60 + int(s) for h, m, s in (re.match(r"(\d+):(\d+):(\d+)", x).groups()
                                                                    for x in lines)]
    gaps = [(b - a) % 86400 for a, b in zip(stamps, stamps[1:], strict=False)]
    assert max(gaps) <= 12, gaps  # every 10 s of wall time, give or take a slow frame


@pytest.mark.timeout(600)
def test_viz_save_recording_verifies_and_holds_the_maps(piped_run) -> None:
    rrd = piped_run[0] / "recording.rrd"
    proc = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    printed = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=300)
    assert printed.returncode == 0, printed.stderr
    for entity in ("/bev/map", "/bev/lane_map", "/world/lane_map", "/field/slp", "/world/tracks"):
        assert entity in printed.stdout, entity  # rerun's own reading of the file
    assert {"/bev/map", "/world/lane_map"} <= {ch.entity_path for ch in RrdReader(str(rrd)).stream()}


@pytest.mark.timeout(600)
def test_plot_run_writes_a_png(piped_run, tmp_path) -> None:
    out = tmp_path / "run.png"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "plot_run.py"), str(piped_run[0]), "--out", str(out)],
                          capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_learner_progress_comes_from_its_log(tmp_path) -> None:
    log = tmp_path / "learner.log"
    assert read_learner_progress(log) is None
    log.write_text("12:00:00 I learner.runner: training on cpu\n"
                   "12:00:10 I learner.daemon: round 0: step 4 of 10, loss 0.8123\n")
    p = read_learner_progress(log)
    assert (p.round, p.step, p.steps, p.loss, p.outcome) == (0, 4, 10, 0.8123, "training")
    with log.open("a") as f:
        f.write("12:00:30 I learner.daemon: round 0: 10 steps to step 10, loss 0.7000, 1.20 samples/s, val loss "
                "0.9000 (live 1.0000), graph GEO F1 0.100 (live 0.050) -> published v1\n")
    p = read_learner_progress(log)
    assert (p.round, p.step, p.steps, p.outcome) == (0, 10, None, "published v1")


@pytest.mark.timeout(900)
def test_viz_serve_is_shown_in_a_headless_browser(tmp_path) -> None:
    """`--viz serve` seen live by rerun's own web viewer in headless chromium (software WebGL, no display)."""
    binary = chromium()
    if binary is None:
        pytest.skip("needs chromium on PATH (Debian: apt-get install chromium)")
    grpc, web = free_port(), free_port()
    config = tmp_path / "config.toml"
    config.write_text(private_bus_toml())
    err = (tmp_path / "agent.log").open("w")
    agent = subprocess.Popen([sys.executable, "-c", "from agent.cli import main; main()", "run", "--config",
                              str(config), "--world", "grid", "--duration", "60s", "--pace", "capped", "--viz", "serve",
                              "--viz-port", str(grpc), "--no-learner", "--out", str(tmp_path / "run")],
                             env=dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1"),
                             stdout=subprocess.DEVNULL, stderr=err)
    url = f"rerun+http://127.0.0.1:{grpc}/proxy"
    viewer = subprocess.Popen([sys.executable, "-c", "import time, rerun as rr; rr.serve_web_viewer(web_port="
                               f"{web}, open_browser=False, connect_to={url!r}); time.sleep(900)"])
    try:
        deadline = time.monotonic() + 300
        while f"serving on {url}" not in (tmp_path / "agent.log").read_text():
            assert agent.poll() is None and time.monotonic() < deadline, (tmp_path / "agent.log").read_text()[-2000:]
            time.sleep(1)
        page = f"http://127.0.0.1:{web}/?url={urllib.parse.quote(url, safe='')}&renderer=webgl"
        with Browser(binary) as browser:
            browser.open(page)
            loading = np.asarray(Image.open(browser.screenshot(tmp_path / "loading.png")).convert("L"), np.float32)
            # the viewer loads its bundle, connects, and draws the frames streamed meanwhile: its panels with the
            # run in them are far from a blank or loading page
            deadline = time.monotonic() + 180
            while True:
                time.sleep(5)
                shown = np.asarray(Image.open(browser.screenshot(tmp_path / "dashboard.png")).convert("L"), np.float32)
                if (shown.std() > 25 and np.abs(shown - loading).mean() > 5) or time.monotonic() > deadline:
                    break
        assert shown.std() > 25, f"screenshot std {shown.std():.1f}: the viewer shows nothing (see {tmp_path})"
        assert np.abs(shown - loading).mean() > 5, f"the viewer never left its loading page (see {tmp_path})"
    finally:
        for child in (viewer, agent):
            child.terminate()
            child.wait(60)
        err.close()
