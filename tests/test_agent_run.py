"""`dslp-agent run` end to end on the simulated world, as a user runs it (real SUMO, real files)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from agent.config import AgentSettings
from agent.slam.tum import read_tum
from core.config import load
from replay.store import ReplayReader
from replay.verify import verify
from tests.support import private_bus_toml

AGENT = [sys.executable, "-c", "from agent.cli import main; main()"]


def _env(tmp_path) -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", HOME=str(tmp_path / "home"))


def _config(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text(private_bus_toml())
    return path


def test_run_writes_the_run_directory(sim_run) -> None:
    out = sim_run
    lanes = json.loads((out / "gt" / "lanes.geojson").read_text())["features"]
    assert len([f for f in lanes if f["properties"]["successors"]]) >= 50
    stamps, poses = read_tum(out / "gt" / "poses.tum")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 250 and summary["stopped_by"] == "duration"
    assert len(stamps) == 250 and np.allclose(np.diff(stamps), 0.1)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)  # the world frame is the first pose
    assert summary["points_per_sweep_median"] > 10_000
    assert load(AgentSettings, out / "config.toml").agent.sim.seed == 1
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert all("frame_ms" in json.loads(line) for line in lines)
    for name in ("poses_odom.tum", "poses.tum"):
        assert len(read_tum(out / name)[0]) == 250


def test_run_stores_its_samples_in_its_own_replay(sim_run) -> None:
    summary = json.loads((sim_run / "summary.json").read_text())
    reader = ReplayReader(sim_run / "replay")
    assert summary["samples"] > 20 and len(reader) == summary["samples"]
    sample = reader.get(0)
    assert sample.robot_id == "r1" and sample.trajectories
    reader.close()  # one LMDB handle per path and process (docs/libraries.md §3)
    assert summary["samples_unacked"] == 0 and verify(sim_run / "replay") == []


@pytest.mark.timeout(240)
def test_sigterm_ends_the_run_cleanly(tmp_path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen([*AGENT, "run", "--config", str(_config(tmp_path)), "--world", "grid", "--out", str(out)],
                            env=_env(tmp_path),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    while not (out / "gt" / "poses.tum").exists() or (out / "gt" / "poses.tum").stat().st_size < 500:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped_by"] == "signal" and summary["frames"] > 0


def test_config_typo_exits_2_with_the_key(tmp_path) -> None:
    bad = tmp_path / "c.toml"
    bad.write_text("[agent.sim]\nwrold = 'grid'\n")
    proc = subprocess.run([*AGENT, "run", "--config", str(bad), "--out", str(tmp_path / "r")],
                          env=_env(tmp_path), capture_output=True, text=True)
    assert proc.returncode == 2
    assert "c.toml:2" in proc.stderr and "agent.sim.wrold" in proc.stderr


def test_help_of_every_command() -> None:
    for mod in ("agent", "replay"):
        proc = subprocess.run([sys.executable, "-c", f"from {mod}.cli import main; main()", "--help"],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and "Usage" in proc.stdout, proc.stderr


@pytest.mark.timeout(240)
def test_a_failure_while_starting_up_leaves_no_child_behind(tmp_path) -> None:
    # [agent.lanes.map] tile_m is checked only when the lane map is built, after the sim and replay daemon
    # children have started: they must go with the agent (a left-over daemon held the pipes open for ever)
    conf = tmp_path / "c.toml"
    conf.write_text(private_bus_toml() + "[agent.lanes.map]\ntile_m = 40.0\n")
    proc = subprocess.run([*AGENT, "run", "--config", str(conf), "--world", "grid", "--no-learner",
                           "--out", str(tmp_path / "r")], env=_env(tmp_path), capture_output=True, text=True,
                          timeout=200)
    assert proc.returncode == 2 and "tile_m" in proc.stderr, proc.stderr
