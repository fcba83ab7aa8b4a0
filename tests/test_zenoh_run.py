"""Acceptance: `dslp-agent run` fed over zenoh by tools/publish_sim.py equals the in-process run, same seed.

Both runs are real processes (SUMO, kiss-icp, gtsam, LMDB, zenoh on a private loopback port) on a small
town for 6 s of lockstep driving; during the zenoh run the test also puts malformed messages on the
sensor keys, which must be counted and dropped without changing a single pose or sample.
"""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from agent.slam.tum import read_tum
from core.bus import open_session
from core.config import BusConfig
from replay.codec import encode
from replay.schema import SENSORS_DETECTIONS, SENSORS_LIDAR, SENSORS_TAKEN, Pose, key
from replay.store import ReplayReader
from tests.support import free_port, private_bus_toml

AGENT = [sys.executable, "-c", "from agent.cli import main; main()"]
PUBLISH = [sys.executable, "-c", "from tools.publish_sim import main; main()"]
RUN = ["--world", "grid", "--seed", "3", "--duration", "6s", "--pace", "lockstep"]
# the same for both runs: a small town, fewer rays and fewer inferences keep the test short on 2 cores;
# loop closure runs asynchronously in a child process, so it is off where runs must match bit for bit
SMALL = """
[agent.sim.netgen]
grid_junctions = 4
[agent.sim.traffic]
vehicles = 30
[agent.sim.lidar]
azimuth_steps = 512
[agent.pose_graph.loop_closure]
enabled = false
[agent.inference]
rate_hz = 0.5
"""
INJECTED = {SENSORS_LIDAR: [b"\x93garbage", encode(Pose(1, np.eye(4)))], SENSORS_DETECTIONS: [b""]}


def _inject_malformed(hub: str, robot: str, after_frames: int, deadline_s: float) -> None:
    """Once the agent has taken `after_frames` frames, put INJECTED on the sensor keys from a third session."""
    session = open_session(BusConfig(hub_endpoint="", listen=("tcp/127.0.0.1:0",), connect=(hub,)))
    taken = [-1]

    def on_taken(sample: zenoh.Sample) -> None:
        taken[0] = max(taken[0], json.loads(sample.payload.to_string())["frames"])

    sub = session.declare_subscriber(key(SENSORS_TAKEN, robot=robot), on_taken)
    while taken[0] < after_frames:
        assert time.monotonic() < deadline_s, f"the agent took {taken[0]} frames"
        time.sleep(0.05)
    for which, blobs in INJECTED.items():
        for blob in blobs:
            session.put(key(which, robot=robot), blob)
    sub.undeclare()
    session.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(in-process run dir, zenoh run dir) on the same seed and config."""
    root = tmp_path_factory.mktemp("zenoh_run")
    env = dict(os.environ, OMP_NUM_THREADS="1", HOME=str(root / "home"))  # one world cache for both runs
    sim_cfg = root / "sim.toml"
    sim_cfg.write_text(private_bus_toml() + SMALL)
    proc = subprocess.run([*AGENT, "run", "--config", str(sim_cfg), *RUN, "--out", str(root / "sim")], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    hub = f"tcp/127.0.0.1:{free_port()}"
    z_cfg = root / "zenoh.toml"
    z_cfg.write_text(f'[bus]\nhub_endpoint = "{hub}"\n{SMALL}\n[agent]\nsource = "zenoh"\n'
                     "[agent.zenoh_source]\nstart_timeout_s = 300.0\n")
    agent = subprocess.Popen([*AGENT, "run", "--config", str(z_cfg), "--out", str(root / "zenoh")], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    publisher = subprocess.Popen([*PUBLISH, "--config", str(z_cfg), *RUN], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _inject_malformed(hub, "r1", after_frames=10, deadline_s=time.monotonic() + 400)
        _, pub_err = publisher.communicate(timeout=400)
        _, agent_err = agent.communicate(timeout=120)
    finally:
        for p in (publisher, agent):
            if p.poll() is None:
                p.kill()
    assert publisher.returncode == 0, pub_err[-3000:]
    assert agent.returncode == 0, agent_err[-3000:]
    return root / "sim", root / "zenoh"


def _summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


@pytest.mark.timeout(900)
def test_same_frames_and_poses(runs) -> None:
    sim, zen = runs
    a, b = _summary(sim), _summary(zen)
    assert a["frames"] == b["frames"] == 60 and b["source"] == "zenoh" and b["end_of_stream"] == "publisher left"
    assert b["dropped_frames"] == b["unpaired_sweeps"] == b["late_messages"] == 0
    assert b["malformed_by_key"] == {key(k, robot="r1"): len(v) for k, v in INJECTED.items()}
    for name in ("poses.tum", "poses_odom.tum", "gt/poses.tum"):
        (ta, Ta), (tb, Tb) = read_tum(sim / name), read_tum(zen / name)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_allclose(Tb, Ta, atol=1e-6)  # TUM files hold 6 decimals (µm)
    assert b["ate_rmse_m"] == a["ate_rmse_m"] and b["tracks"] == a["tracks"]


@pytest.mark.timeout(900)
def test_same_samples(runs) -> None:
    sim, zen = runs
    n = _summary(sim)["samples"]
    assert n > 5 and _summary(zen)["samples"] == n
    ra, rb = ReplayReader(sim / "replay"), ReplayReader(zen / "replay")
    for seq in range(n):
        a, b = ra.load("r1", seq), rb.load("r1", seq)
        assert (a.stamp_ns, a.region) == (b.stamp_ns, b.region)
        np.testing.assert_allclose(b.T_world_sample, a.T_world_sample, atol=1e-9)
        for name in ("present", "full", "present_count", "full_count", "static_vehicles"):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
        assert [t.track_id for t in b.trajectories] == [t.track_id for t in a.trajectories]
        for ta, tb in zip(a.trajectories, b.trajectories, strict=True):
            np.testing.assert_allclose(tb.xy_m, ta.xy_m, atol=1e-5)
        # gt lanes: full-precision GeoJSON, moved into the agent's world by a transform within 1e-15 of identity
        assert a.gt_lanes and [g.lane_id for g in b.gt_lanes] == [g.lane_id for g in a.gt_lanes]
        for ga, gb in zip(a.gt_lanes, b.gt_lanes, strict=True):
            np.testing.assert_allclose(gb.xy_m, ga.xy_m, atol=1e-5)
    ra.close()
    rb.close()
