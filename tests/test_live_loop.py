"""The live loop end to end: a real agent process on a short lockstep drive, real zenoh, a weights swap.

The test is the zenoh hub and plays the learner (a real `WeightsPublisher` over a real weights
directory): once the agent reports status it announces v1, and the agent must swap to it without
dropping frames, publish valid GeoJSON lane graphs, and save a recording that verifies.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import zenoh

from agent.live.config import InferenceConfig
from agent.models.dslp import DslpNet, ModelArgs
from core.bus import zenoh_config
from core.config import BusConfig
from learner.publisher import WeightsPublisher
from learner.weights import WeightsDir
from replay.schema import LANE_GRAPH, STATUS, key
from tests.support import private_bus_toml

RERUN = Path(sys.executable).with_name("rerun")


@pytest.mark.timeout(600)
def test_agent_swaps_weights_publishes_lane_graphs_and_records(tmp_path) -> None:
    bus_toml = private_bus_toml()
    endpoint = bus_toml.split('"')[1]
    config = tmp_path / "config.toml"
    config.write_text(bus_toml + '\n[viz]\nrerun = "save"\n')
    torch.manual_seed(1)
    weights = WeightsDir(tmp_path / "weights")
    grid = InferenceConfig()  # the learner's grid, which the agent crops
    v1 = weights.save(DslpNet(ModelArgs(encoder="1x8,1x8,1x16", decoder="1x8,1x8,1x8", features=8,
                                        grid_px=grid.grid_px, resolution_m=grid.resolution_m)).eval(),
                      parent=None, step=1)
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "from agent.cli import main; main()", "run", "--config", str(config), "--world",
           "grid", "--seed", "1", "--duration", "20s", "--pace", "lockstep", "--weights", "untrained", "--out",
           str(out)]
    env = dict(os.environ, HOME=str(tmp_path / "home"), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    with zenoh.open(zenoh_config(BusConfig(hub_endpoint=endpoint), listen=[endpoint], connect=[])) as session:
        graphs = session.declare_subscriber(key(LANE_GRAPH, robot="r1"))
        status = session.declare_subscriber(key(STATUS, robot="r1"))
        publisher = WeightsPublisher(session, weights)
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            first = status.recv()  # the agent is up and driving
            assert json.loads(first.payload.to_string())["model_version"] == "untrained"
            publisher.announce(v1)
            _, stderr = proc.communicate(timeout=540)
        finally:
            proc.kill()
        assert proc.returncode == 0, stderr[-3000:]
        received = []
        while (smp := graphs.try_recv()) is not None:
            received.append(json.loads(smp.payload.to_string()))
        publisher.close()
    assert received and all(g["type"] == "FeatureCollection" for g in received)
    assert all(f["geometry"]["type"] == "LineString" and {"id", "successors", "nll_per_m", "model_version"}
               <= f["properties"].keys() for g in received for f in g["features"])
    summary = json.loads((out / "summary.json").read_text())
    assert [e["version"] for e in summary["versions_live"]] == ["untrained", "v1"]
    assert summary["model_version"] == "v1" and summary["dropped_frames"] == 0 and summary["samples"] > 0
    assert summary["samples_unacked"] == 0 and summary["inferences"] >= 2
    lane_map = json.loads((out / "lane_map.geojson").read_text())
    assert lane_map["type"] == "FeatureCollection"
    assert all(f["properties"]["segment"] == 0 for f in lane_map["features"])  # the drive never jumped
    assert all([s["segment"] for s in e["segments"]] == [0] for e in summary["lane_map_by_version"])
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(out / "recording.rrd")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
