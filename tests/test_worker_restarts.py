"""Worker children killed outright mid-run are started again, counted, and the run carries on (docs/reliability.md).

A real `dslp-agent run` (lockstep, no learner) on a private bus: once lane graphs come, the test SIGKILLs the
lane child and the loop-closure child, found by their kernel names (core/worker.py), and the drive must reach
its duration with lane graphs still coming and each restart in summary.json. The lane child is also killed under
`LaneWorker` itself, and the odometry child under `OdometryProcess` on synthetic sweeps: the frames in flight are
skipped and the new child's first step is a jump.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
import zenoh
from test_inference import CFG, GRID_PX, job, small_net
from test_no_silent_deaths import LANES

from agent.lanes.raster import Grid
from agent.live.inference import predict
from agent.live.lane_worker import Field, LaneWorker
from agent.slam.odometry import OdometryConfig
from agent.slam.odometry_worker import OdometryProcess
from core.bus import zenoh_config
from core.config import BusConfig
from core.errors import SensorError, WorkerError
from replay.schema import LANE_GRAPH, STATUS, key
from tests.support import private_bus_toml
from tests.synthetic_town import frames_along, make_town, straight

DURATION_S = 12


def child_named(pid: int, name: str) -> psutil.Process:
    """The child of `pid` whose kernel name is `name` (core/worker.py sets it)."""
    (child,) = [p for p in psutil.Process(pid).children() if p.name() == name]
    return child


@pytest.mark.timeout(300)
def test_the_lane_and_loop_children_killed_mid_run_are_restarted_and_the_drive_reaches_its_end(tmp_path) -> None:
    bus_toml = private_bus_toml()
    endpoint = bus_toml.split('"')[1]
    config = tmp_path / "config.toml"
    config.write_text(bus_toml)
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", "grid", "--seed", "1",
           "--duration", f"{DURATION_S}s", "--pace", "lockstep", "--no-learner", "--out", str(out)]
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session, \
            (tmp_path / "agent.log").open("wb") as log:
        graphs = session.declare_subscriber(key(LANE_GRAPH, robot="r1"))
        status = session.declare_subscriber(key(STATUS, robot="r1"))
        agent = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 200
            while graphs.try_recv() is None:  # the lane child is up and answering
                assert agent.poll() is None and time.monotonic() < deadline, "no lane graph before the kill"
                time.sleep(0.1)
            killed = {name: child_named(agent.pid, name) for name in ("dslp-lanes", "dslp-loops")}
            for child in killed.values():
                os.kill(child.pid, signal.SIGKILL)
            while graphs.try_recv() is not None:  # those sent before the kill
                pass
            agent.wait(timeout=240)
            after = 0
            while graphs.try_recv() is not None:
                after += 1
            last = None
            while (smp := status.try_recv()) is not None:
                last = json.loads(smp.payload.to_string())
        finally:
            agent.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert agent.returncode == 0, (tmp_path / "agent.log").read_text()[-3000:]
    assert summary["stopped_by"] == "duration" and summary["error"] is None
    assert summary["sim_time_s"] >= DURATION_S - 0.2
    assert summary["worker_restarts"] == {"dslp-odometry": 0, "dslp-loops": 1, "dslp-lanes": 1, "dslp-scorer": 0}
    assert after >= 1  # the new lane child fits the fields inferred after the kill
    assert last is not None and last["worker_restarts"]["dslp-lanes"] == 1


@pytest.mark.timeout(120)
def test_a_killed_lane_child_loses_the_field_in_flight_and_a_new_one_fits_the_next() -> None:
    lanes = LaneWorker(LANES, Grid(GRID_PX, CFG.resolution_m), CFG.lane_map_max_refits, 0)
    n = GRID_PX
    slp, dp = predict(small_net(0), job(0).bev)
    field = Field(slp, dp, np.ones((n, n), bool), np.ones((n, n), bool), np.eye(4), 0, None, "")
    try:
        assert lanes.fit(field, True).graph is not None
        os.kill(lanes._worker.pid, signal.SIGKILL)
        with pytest.raises(WorkerError, match="field in flight was lost"):  # the inference thread skips it
            lanes.fit(field, True)
        assert lanes.restarts == 1 and lanes.fit(field, True).graph is not None
        os.kill(lanes._worker.pid, signal.SIGKILL)
        assert isinstance(lanes.final_map(), tuple) and lanes.restarts == 2  # made again on a new child
    finally:
        lanes.close()


@pytest.mark.timeout(120)
def test_a_killed_odometry_child_is_restarted_its_frames_in_flight_skipped_and_a_jump_reported() -> None:
    frames = frames_along(make_town(seed=2), straight(8.0, yaw_rate=0.1), 12)
    process = OdometryProcess(OdometryConfig(), frames)
    got = []
    try:
        for registered in process:
            got.append(registered)
            if len(got) == 4:
                os.kill(process._worker.pid, signal.SIGKILL)
    finally:
        process.close()
    assert [r.frame.seq for r in got] == [f.seq for f in frames] and process.restarts == 1
    skipped = [i for i, r in enumerate(got) if isinstance(r.odometry, SensorError)]
    # the frames in flight: those the dead child had answered are still read, the rest skipped
    assert skipped and skipped[0] >= 4 and skipped == list(range(skipped[0], skipped[-1] + 1))
    first = got[skipped[-1] + 1].odometry
    assert "odometry process restarted" in first.health.failed  # agent/slam/continuity.py splits the run there
    assert abs(first.T_odom_base[0, 3]) < 1e-6  # a new odometry frame: its first pose is the origin
    assert got[-1].odometry.T_odom_base[0, 3] > 0.5  # the new child tracks on from there
