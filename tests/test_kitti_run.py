"""KITTI end to end: `dslp-agent run --kitti DIR --sequence NN` on a sequence tools/kitti_from_sim.py wrote.

The lidar alone makes the samples (docs/method.md §2): no camera colours or road values, no detections
from the source, so the BEV's lidar layers and the lidar vehicle detector carry the run; its own
learner publishes a version that goes live. The flag checks run the CLI in-process.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
from typer.testing import CliRunner

from agent.cli import app
from agent.perception.bev.input import UNOBSERVED
from core.bus import zenoh_config
from core.config import BusConfig
from replay.schema import LAYERS, to_unit_u8
from replay.store import ReplayReader
from tests.agent_process import Watch, start, stop, tiny_learner, version
from tests.support import private_bus_toml

ROOT = Path(__file__).resolve().parents[1]
# held-out places of 20 m and no geometric augmentation keep the split's guard band short, so a 150 m drive has both
AUGMENT = """
[learner.augment]
geometric = false
"""


def run_cli(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["run", *args])
    return result.exit_code, result.output


def test_the_kitti_flags_are_checked_before_anything_starts(tmp_path) -> None:
    code, out = run_cli("--sequence", "00")
    assert code == 2 and "--sequence goes with --kitti" in out
    code, out = run_cli("--kitti", str(tmp_path))
    assert code == 2 and "--kitti needs --sequence" in out
    code, out = run_cli("--kitti", str(tmp_path), "--sequence", "7")
    assert code == 2 and f"{tmp_path}/sequences/07/velodyne" in out and "ROOT/poses/NN.txt" in out
    code, out = run_cli("--kitti", str(tmp_path), "--sequence", "x1")
    assert code == 2 and "a KITTI sequence is a number" in out
    code, out = run_cli("--kitti", str(tmp_path), "--bag", str(tmp_path), "--sequence", "0")
    assert code == 2 and "give one" in out


@pytest.mark.timeout(300)
def test_a_kitti_sequence_runs_the_whole_loop_from_the_lidar_alone(tmp_path) -> None:
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    # seed 3's ego drives off without a stop: 150 m in 13 s
    tool = [sys.executable, str(ROOT / "tools" / "kitti_from_sim.py"), str(tmp_path / "kitti"), "--world", "grid",
            "--seed", "3", "--duration", "50s", "--sequence", "0"]
    proc = subprocess.run(tool, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(list((tmp_path / "kitti" / "sequences" / "00" / "velodyne").glob("*.bin"))) == 500
    bus_toml = private_bus_toml()
    endpoint = bus_toml.split('"')[1]
    config = tmp_path / "config.toml"
    config.write_text(bus_toml + tiny_learner("val_region_m = 20.0", "gate_graph_samples = 0") + AUGMENT)
    out, agent_log = tmp_path / "run", tmp_path / "agent.log"
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--kitti", str(tmp_path / "kitti"),
           "--sequence", "0", "--weights", "untrained", "--out", str(out)]
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session:
        agent = start(cmd, env, agent_log)
        try:
            # the run's own learner trains on the lidar-only samples; its first version goes live
            Watch(session, agent, agent_log).until("a live version", lambda s: version(s) >= 1, timeout_s=240)
            assert stop(agent) == 0, agent_log.read_text()[-3000:]
        finally:  # SIGTERM, so that a failing test still has the agent stop its children
            if agent.poll() is None:
                stop(agent)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"] == "kitti" and summary["sequence_dir"] == str(tmp_path / "kitti" / "sequences" / "00")
    assert [e["version"] for e in summary["versions_live"]][0] == "untrained" and len(summary["versions_live"]) > 1
    assert summary["ate_rmse_m"] < 1.0  # the ground truth came from DIR/poses/00.txt
    assert summary["tracks"] > 0 and summary["samples"] > 0 and summary["samples_unacked"] == 0
    reader = ReplayReader(out / "replay")
    try:
        samples = [reader.get(i) for i in range(len(reader))]
    finally:
        reader.close()
    assert len(samples) == summary["samples"]
    # the lidar vehicle detector's boxes, tracked, are the other vehicles' trajectories (track ids; the ego is -1)
    assert any(t.track_id >= 0 for s in samples for t in s.trajectories)
    fills = to_unit_u8(UNOBSERVED)
    for s in samples:
        for maps, count in ((s.present, s.present_count), (s.full, s.full_count)):
            seen = count > 0
            assert np.all(maps[LAYERS.index("r")] == fills[LAYERS.index("r")])  # no camera: r at its fill
            assert np.array_equal(maps[LAYERS.index("density")] > 0, seen)  # the lidar layers observed the cells
