"""Odometry in its child process: the same steps as in process, in order, skips and errors handed over."""

import dataclasses

import numpy as np
import pytest

from agent.slam.odometry import Odometry, OdometryConfig
from agent.slam.odometry_worker import OdometryProcess
from core.errors import SensorError
from tests.synthetic_town import frames_along, make_town, straight


@pytest.fixture(scope="module")
def frames():
    return frames_along(make_town(seed=2), straight(8.0, yaw_rate=0.1), 12)


def test_steps_equal_in_process_odometry_and_a_sparse_sweep_is_skipped(frames) -> None:
    sparse = dataclasses.replace(frames[5], sweep=dataclasses.replace(
        frames[5].sweep, points=frames[5].sweep.points[:100], point_time_s=frames[5].sweep.point_time_s[:100]))
    feed = [*frames[:5], sparse, *frames[6:]]
    odometry = Odometry(OdometryConfig())
    expected = []
    for f in feed:
        try:
            expected.append(odometry.register(f))
        except SensorError as e:
            expected.append(e)
    process = OdometryProcess(OdometryConfig(), feed)
    got = list(process)
    process.close()
    assert [r.frame.seq for r in got] == [f.seq for f in feed]
    for r, e in zip(got, expected, strict=True):
        if isinstance(e, SensorError):
            assert isinstance(r.odometry, SensorError) and str(r.odometry) == str(e)
            continue
        assert r.odometry.stamp_ns == e.stamp_ns and r.cpu_ms > 0
        np.testing.assert_array_equal(r.odometry.T_odom_base, e.T_odom_base)
        np.testing.assert_array_equal(r.odometry.points_base, e.points_base)


def test_nothing_is_fed_past_the_last_frame(frames) -> None:
    pulled = []

    def source():
        for f in frames:
            pulled.append(f.seq)
            yield f

    process = OdometryProcess(OdometryConfig(), source(), is_last=lambda f: f.seq == frames[3].seq)
    assert [r.frame.seq for r in process] == [f.seq for f in frames[:4]]
    process.close()
    assert pulled == [f.seq for f in frames[:4]]


def test_close_stops_an_endless_source_and_a_source_error_reaches_the_loop(frames) -> None:
    def endless():
        while True:
            yield from frames

    process = OdometryProcess(OdometryConfig(), endless(), depth=2)
    for k, _ in enumerate(process):
        if k == 2:
            break
    process.close()

    def failing():
        yield from frames[:2]
        raise SensorError("sensor gone")

    process = OdometryProcess(OdometryConfig(), failing())
    with pytest.raises(SensorError, match="sensor gone"):
        list(process)
    process.close()
