"""tools/bag_from_sim.py: a simulated drive written as a ROS 2 bag reads back through the `rosbag` source.

The simulator, the bag writer and the bag reader are the real ones; the tool runs as a user runs it. The
bag must give back the very points and times the simulator hands an in-process run: kiss-icp turns a
micrometre of difference into a different trajectory (docs/libraries.md §4).
"""

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from agent.config import AgentSection, load_agent_settings
from agent.sources.factory import make_source
from agent.sources.sim.source import SimSource
from core.config import BusConfig

ROOT = Path(__file__).resolve().parents[1]
MOUNT_HEIGHT_M = 1.6  # not the rosbag source's default mount, so the one read back is /tf_static's


def _tool(tmp_path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", HOME=str(tmp_path / "home"))
    return subprocess.run([sys.executable, str(ROOT / "tools" / "bag_from_sim.py"), *args], env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.timeout(180)
def test_a_simulated_drive_reads_back_as_a_bag(tmp_path) -> None:
    config, bag = tmp_path / "config.toml", tmp_path / "bag"
    config.write_text(f"[agent.sim.lidar]\nmount_height_m = {MOUNT_HEIGHT_M}\n")
    proc = _tool(tmp_path, str(bag), "--config", str(config), "--world", "grid", "--seed", "3", "--duration", "5s")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"wrote 50 frames to {bag}" in proc.stdout and (bag / "bag.mcap").exists()

    cfg = AgentSection.model_validate({"source": "rosbag", "rosbag": {"path": str(bag)}})
    source = make_source(cfg, tmp_path / "run", BusConfig(), threading.Event(), None)
    frames = list(source)
    summary = source.summary()
    source.close()
    assert len(frames) == 50 and summary.frames == 50 and summary.lidar_mount == "tf_static"
    np.testing.assert_allclose(frames[0].T_base_lidar, np.array(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, MOUNT_HEIGHT_M], [0, 0, 0, 1]]), atol=1e-12)
    # rebased to the first cloud's header stamp (its sweep's start): one sweep after another at 10 Hz
    np.testing.assert_allclose(np.diff([f.stamp_ns for f in frames]), 100_000_000, atol=1_000)
    assert all(len(f.sweep.points) > 1000 and f.sweep.point_time_s.max() > 0.09 for f in frames)
    assert summary.detections == sum(len(f.detections) for f in frames)

    # the in-process drive of `dslp-agent run --set agent.sim.camera.enabled=false` in the same world
    sim = load_agent_settings(config, {"agent.sim.world": "grid", "agent.sim.seed": 3, "agent.sim.pace": "lockstep",
                                       "agent.sim.camera.enabled": False}).agent.sim
    own = SimSource(sim, tmp_path / "home" / ".cache" / "dslp" / "worlds")
    for f, g in zip(own, frames, strict=False):
        np.testing.assert_array_equal(g.sweep.points, f.sweep.points)
        np.testing.assert_array_equal(g.sweep.point_time_s, f.sweep.point_time_s)
        assert [d.label for d in g.detections] == [d.label for d in f.detections]
        np.testing.assert_allclose([(*d.center_m, d.yaw_rad) for d in g.detections],  # yaw via a quaternion
                                   [(*d.center_m, d.yaw_rad) for d in f.detections], rtol=0, atol=1e-12)
        if f.seq == len(frames) - 1:
            break
    own.close()

    again = _tool(tmp_path, str(bag), "--duration", "1s")
    assert again.returncode == 1 and f"{bag} exists" in again.stderr
