"""The main job end to end: `dslp-agent run` with its own replay daemon and learner, and the faults.

Real processes on loopback, a tiny learner config so that versions come within a minute or two on
2 cores. The test is the zenoh hub and watches `dslp/r1/status`. In one drive, phase by phase:
the learner child publishes and the agent swaps; `kill -9` of the learner leaves the agent driving
on its weights with the learner reported gone; `kill -9` of the replay daemon makes the agent spool;
a restarted daemon receives every pending sample once; a restarted learner resumes from its
checkpoint and its next version goes live. Then the run's outputs are checked: summary, store,
lane graphs, the recording.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from rerun.chunk import RrdReader

from core.bus import zenoh_config
from core.config import BusConfig
from learner.weights import WeightsDir
from replay.store import ReplayReader
from replay.verify import verify
from tests.agent_process import Watch, start, stop, tiny_learner, version
from tests.support import private_bus_toml

RERUN = Path(sys.executable).with_name("rerun")
EXTRA = """
[viz]
rerun = "save"

[agent.inference]
rate_hz = 1.0  # the lockstep drive runs 2-3x faster than real time: 2 Hz of sensor time would be 5 of wall time

[agent.samples]
region_size_m = 20.0  # a short drive spans several regions, so the learner has held-out ones
"""


@pytest.mark.timeout(1800)
def test_main_job_learns_survives_faults_and_records(tmp_path) -> None:
    bus_toml = private_bus_toml()
    endpoint = bus_toml.split('"')[1]
    config = tmp_path / "config.toml"
    config.write_text(bus_toml + EXTRA + tiny_learner())
    out, agent_log = tmp_path / "run", tmp_path / "agent.log"
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    cmd = [sys.executable, "-m", "agent.cli", "run", "--config", str(config), "--world", "grid", "--seed", "1",
           "--duration", "600s", "--pace", "lockstep", "--weights", "untrained", "--out", str(out)]
    helpers: list[subprocess.Popen] = []
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session:
        agent = start(cmd, env, agent_log)
        watch = Watch(session, agent, agent_log)
        try:
            # 1. the agent started its own learner; its first version goes live
            s = watch.until("a live version", lambda s: version(s) >= 1 and s["learner"]["state"] == "up")
            # 2. kill -9 the learner: the agent keeps driving on its weights and says the learner is gone
            learner_pid = s["learner"]["child_pid"]
            os.kill(learner_pid, signal.SIGKILL)
            s = watch.until("learner gone", lambda s: s["learner"]["state"] == "gone")
            v_killed, frames = version(s), s["frames"]
            s = watch.until("frames after the kill", lambda s: s["frames"] >= frames + 10)
            assert version(s) == v_killed and s["learner"]["learners"] == 0
            # 3. kill -9 the replay daemon: samples finalised meanwhile wait in the spool
            os.kill(s["replay"]["child_pid"], signal.SIGKILL)
            watch.until("the replay daemon down", lambda s: not s["replay"]["daemon_up"])
            s = watch.until("samples spooled", lambda s: s["replay"]["pending"] >= 3)
            # 4. restart the daemon on the same store: the spool drains into it
            serve = [sys.executable, "-m", "replay.cli", "serve", "--replay", str(out / "replay"), "--config",
                     str(out / "replay" / "config.toml")]
            helpers.append(start(serve, env, tmp_path / "replay.log"))
            watch.until("the spool drained", lambda s: s["replay"]["daemon_up"] and s["replay"]["pending"] == 0)
            # 5. restart the learner on the same output: it resumes from its checkpoint, its next version goes live
            base = WeightsDir(out / "learner" / "weights").latest()  # the newest the killed learner saved
            learn = [sys.executable, "-m", "learner.cli", "--replay", str(out / "replay"), "--out",
                     str(out / "learner"), "--config", str(out / "learner" / "config.toml")]
            helpers.append(start(learn, env, tmp_path / "learner.log"))
            watch.until("a version from the restarted learner", lambda s: version(s) > base.version)
            # 6. end the run: children stopped, summary printed
            assert stop(agent) == 0, agent_log.read_text()[-3000:]
            received = list(watch.graphs)
        finally:  # SIGTERM, so that a failing test still has the agent stop its children
            if agent.poll() is None:
                stop(agent)
            codes = [stop(p) for p in helpers]
    assert codes == [0, 0], [p.args for p in helpers]
    with pytest.raises(ProcessLookupError):  # the killed learner's data-loader workers went with the agent
        os.killpg(learner_pid, 0)
    log = agent_log.read_text()
    assert "distance driven" in log and "GEO P/R/F1" in log  # the printed summary
    summary = json.loads((out / "summary.json").read_text())
    names = [e["version"] for e in summary["versions_live"]]
    live = [int(v[1:]) for v in names[1:]]
    assert names[0] == "untrained" and live == sorted(live) and live[-1] > base.version
    assert summary["dropped_frames"] == 0 and summary["frames"] > 0 and summary["distance_m"] > 0
    assert summary["learner"]["state"] == "up" and summary["learner"]["child_exit_code"] == -signal.SIGKILL
    scored = [e["version"] for e in summary["lane_map_by_version"]]  # a version live for no inference has none
    assert scored[0] == "untrained" and scored == [v for v in names if v in scored]
    assert all(e["gt_lanes"] > 0 and e["area_m2"] > 0 and e["inferences"] > 0 for e in summary["lane_map_by_version"])
    # the restarted learner resumed: parent, step and optimiser state carry on from the version it found
    weights = WeightsDir(out / "learner" / "weights")
    resumed = weights.manifest(base.version + 1)
    assert resumed.parent == base.version and resumed.step == base.step + 2
    assert f"resuming from weights v{base.version}" in (tmp_path / "learner.log").read_text()
    # every sample the agent built is in the store exactly once
    assert summary["samples_unacked"] == 0 and summary["samples_dropped"] == 0
    reader = ReplayReader(out / "replay")
    state = reader.state()
    assert state.count == state.inserted == summary["samples"] and state.robots["r1"] == [state.count, state.count - 1]
    assert all(reader.load("r1", seq).seq == seq for seq in range(state.count))
    reader.close()
    assert verify(out / "replay") == []
    # lane graphs on the bus are GeoJSON; the recording verifies and holds the dashboard
    graphs, bad = [], []
    for raw in received:
        try:
            graphs.append(json.loads(raw))
        except ValueError:
            bad.append(raw[:160])
    assert not bad, f"{len(bad)} of {len(received)} lane graphs are not JSON, e.g. {bad[:2]}"
    assert graphs and all(g["type"] == "FeatureCollection" for g in graphs)
    assert all(f["geometry"]["type"] == "LineString" for g in graphs for f in g["features"])
    rrd = out / "recording.rrd"
    proc = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    entities = {ch.entity_path for ch in RrdReader(str(rrd)).stream()}
    assert {"/world/sweep", "/world/ego", "/world/lane_graph", "/field/slp", "/field/dp",
            "/metrics/frame_hz"} <= entities
