"""The rerun dashboard: a saved recording verifies and holds the expected entities."""

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from agent.config import VizConfig
from agent.lanes.graph import LaneGraph
from agent.lanes.lane_map import MapLane
from agent.lanes.raster import Grid
from agent.live.inference import InferenceResult, Job
from agent.live.viz import NullViz, RerunViz, dp_wheel, make_viz
from agent.perception.bev.map import BevConfig, BevMap
from agent.status_view import LearnerProgress
from core.errors import ConfigError
from tests.support import free_port

RERUN = Path(sys.executable).with_name("rerun")


def result(seq: int) -> InferenceResult:
    n = 16
    lane = MapLane(0, np.array([[0.0, 0.0], [5.0, 1.0]]), (), 0.3, "v1")
    return InferenceResult(Job(seq, seq * 10**8, np.eye(4), np.zeros((9, n, n), np.float32), 0.0),
                           np.full((n, n), 0.7, np.float32), np.full((36, n, n), 1 / 36, np.float32),
                           LaneGraph(Grid(n, 0.2), (), (), ()), [lane], (lane,), "v1", {"dslp_ms": 1.0})


def test_off_is_the_null_object(tmp_path) -> None:
    assert type(make_viz(VizConfig(), tmp_path, "r1")) is NullViz


def test_dp_wheel_hue_follows_the_direction() -> None:
    dp = np.zeros((36, 1, 2), np.float32)
    dp[0, 0, 0] = 1.0  # east
    dp[18, 0, 1] = 1.0  # west
    rgb = dp_wheel(np.ones((1, 2), np.float32), dp)
    east, west = rgb[0, 0].astype(int), rgb[0, 1].astype(int)
    assert east[0] == 255 and east[2] == 0 and east[1] < 30  # red (bin 0 is centred half a bin past east)
    assert west[0] == 0 and min(west[1], west[2]) > 200  # cyan


def test_saved_recording_verifies_and_holds_the_entities(tmp_path) -> None:
    viz = make_viz(VizConfig(rerun="save"), tmp_path, "r1")
    assert isinstance(viz, RerunViz)
    for seq in range(3):
        viz.log_frame(seq * 10, seq * 10**8, np.eye(4), np.random.default_rng(seq).normal(size=(50, 3)), np.eye(4),
                      {7: np.array([1.0, 2.0])})
        viz.log_inference(result(seq))
        viz.log_metrics(seq * 10**8, {"frame_hz": 10.0})
    viz.close()
    rrd = tmp_path / "recording.rrd"
    proc = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    entities = {ch.entity_path for ch in RrdReader(str(rrd)).stream()}
    assert {"/world/sweep", "/world/ego", "/world/ego_path", "/world/tracks", "/world/lane_graph",
            "/world/lane_map", "/field/slp", "/field/dp", "/metrics/dslp_ms", "/metrics/frame_hz"} <= entities


def test_bev_map_and_learning_curve_entities(tmp_path) -> None:
    viz = make_viz(VizConfig(rerun="save"), tmp_path, "r1")
    bev = BevMap(BevConfig(), None)  # nothing accumulated: a dark image, still logged
    viz.log_inference(result(0))  # the lane map drawn over the BEV image
    for seq in range(3):
        viz.log_bev(seq * 10**9, np.eye(4), bev)  # every 5 s of sensor time: the first and the last
        viz.log_learning(seq * 10**9, LearnerProgress(0, seq, 10, 0.5, "training"), ("untrained", 0.1))
    viz.close()
    chunks = list(RrdReader(str(tmp_path / "recording.rrd")).stream())
    entities = {ch.entity_path for ch in chunks}
    assert {"/bev/map", "/bev/lane_map", "/bev/ego", "/learning/loss", "/learning/lane_map_geo_f1"} <= entities


def test_spawn_without_a_display_fails_at_start(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError, match="--viz serve"):
        make_viz(VizConfig(rerun="spawn"), tmp_path, "r1")


def test_serve_binds_the_configured_address_and_port(tmp_path) -> None:
    port = free_port()
    viz = make_viz(VizConfig(rerun="serve", address="127.0.0.1", port=port), tmp_path, "r1")
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # a viewer's gRPC connection would land here
    finally:
        viz.close()
    assert (tmp_path / "recording.rrd").exists()  # serve records too
