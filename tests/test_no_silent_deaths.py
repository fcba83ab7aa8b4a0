"""Threads and children that meet an error log and count it and carry on, or end the run with the reason."""

import dataclasses
import threading
import time

import numpy as np
import pytest
from test_inference import CFG, GRID_PX, job, small_net

from agent.lanes.config import LaneGraphConfig, LaneMapConfig, LanesSection
from agent.lanes.raster import Grid
from agent.live.inference import MAX_FAILED_IN_A_ROW, Inference, LiveModel, predict
from agent.live.lane_worker import Field, LaneWorker
from core.errors import ReplayError, WorkerError

pytestmark = pytest.mark.timeout(180)
LANES = LanesSection(graph=LaneGraphConfig(control_points=50), map=LaneMapConfig(tile_m=6.4))


def bad(seq: int):
    """A job the lane child cannot fit: its pose is no 4x4 transform."""
    return dataclasses.replace(job(seq), T_world_base=np.eye(3))


def wait(cond, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_a_failed_call_leaves_the_lane_child_serving() -> None:
    lanes = LaneWorker(LANES, Grid(GRID_PX, CFG.resolution_m), CFG.lane_map_max_refits, 0)
    n = GRID_PX
    slp, dp = predict(small_net(0), job(0).bev)
    field = Field(slp, dp, np.ones((n, n), bool), np.ones((n, n), bool), np.eye(4), 0, None, "")
    try:
        with pytest.raises(WorkerError, match="carries on"):
            lanes.fit(dataclasses.replace(field, T_world_base=np.eye(3)), True)
        assert lanes.fit(field, True).graph is not None  # the same child answers the next call
    finally:
        lanes.close()


def test_inference_skips_a_failed_frame_and_ends_the_run_with_the_reason_after_a_run_of_them() -> None:
    lanes = LaneWorker(LANES, Grid(GRID_PX, CFG.resolution_m), CFG.lane_map_max_refits, 0)
    results: list = []
    stop = threading.Event()
    inference = Inference(CFG, lanes, LiveModel(small_net(0), "", None), results.append, stop)
    try:
        inference.offer(job(0))
        wait(lambda: len(results) == 1)
        inference.offer(bad(1))
        wait(lambda: inference.failed == 1)
        inference.offer(job(2))
        wait(lambda: len(results) == 2)  # the thread carried on
        assert not stop.is_set() and inference.failure is None
        assert inference.recent_crops()[0] is not None  # the newest crop, for the weights probe
        for i in range(MAX_FAILED_IN_A_ROW):
            wait(lambda: not inference.waiting)
            inference.offer(bad(3 + i))
            wait(lambda i=i: inference.failed == 2 + i or stop.is_set())
        wait(stop.is_set)
        assert "inference thread failed: WorkerError" in inference.failure  # what summary.json's error says
    finally:
        inference.close()
        lanes.close()


class FlakySink:
    """Test double of the replay client that refuses its first sample as the real one refuses a stranger's."""

    def __init__(self) -> None:
        self.samples: list = []
        self.refused = 0

    def put(self, sample) -> None:
        if not self.refused:
            self.refused += 1
            raise ReplayError("a sample of 'r1' sent through the client of 'r2'")
        self.samples.append(sample)


def test_a_sample_that_fails_to_finalise_is_counted_and_the_builder_carries_on() -> None:
    from test_samples import STEP_NS, ground_sweep

    from agent.perception.bev.map import BevConfig, BevMap
    from agent.perception.trajectories import WorldPath
    from agent.samples.builder import SampleBuilder, SamplesConfig
    from agent.slam.pose_graph import Anchor
    from agent.slam.poses import planar_pose

    frames = 70
    bev, sink = BevMap(BevConfig(), spill_dir=None), FlakySink()
    builder = SampleBuilder(SamplesConfig(), "r1", sink)
    poses = [planar_pose(float(i), 0.0, 0.0) for i in range(frames)]
    stamps = np.arange(frames, dtype=np.int64) * STEP_NS
    for i in range(frames):
        sweep, pts = ground_sweep(float(i))
        bev.accumulate(sweep, pts, np.zeros(len(pts), np.int8), poses[i], Anchor(0, poses[i]), pts[:, 2])
        ego = WorldPath(-1, "ego", stamps[: i + 1], np.stack(poses[: i + 1])[:, :2, 3], np.zeros(i + 1))
        builder.advance(i, int(stamps[i]), float(i), poses[i], bev, poses.__getitem__, lambda t0, t1, e=ego: [e])
    builder.close()  # raised what the worker raised before, ending the drive
    assert builder.failed == 1 and len(sink.samples) >= 1
