"""Source `zenoh`: real zenoh on a private loopback port, synthetic sweeps at the sensor edge."""

import dataclasses
import json
import threading
import time

import numpy as np
import pytest
import zenoh

from agent.sources.inbox import DETECTIONS, DETECTIONS_PER_SWEEP, LIDAR, Inbox
from agent.sources.pairing import StampPairer
from agent.sources.zenoh import ZenohSource, ZenohSourceConfig
from core.bus import open_session
from core.config import BusConfig
from core.errors import SensorError
from replay.codec import encode
from replay.schema import (
    SENSORS_ALIVE,
    SENSORS_DETECTIONS,
    SENSORS_LIDAR,
    SENSORS_TAKEN,
    Detection,
    Detections,
    SimTruth,
    Sweep,
    key,
)
from tests.support import free_port


def sweep(stamp_ns: int, n: int = 50) -> Sweep:
    rng = np.random.default_rng(stamp_ns)
    return Sweep(stamp_ns, rng.normal(0, 10, (n, 3)), np.linspace(0, 0.1, n), np.full(n, 0.5, np.float32),
                 np.zeros(n, np.uint8), np.zeros((n, 3), np.uint8), np.full(n, np.nan, np.float32))


def boxes(stamp_ns: int, k: int, truth: SimTruth | None = None) -> Detections:
    det = Detection(np.array([5.0, 1.0, 0.8]), np.array([4.5, 1.8, 1.5]), 0.3, "car", 0.9)
    return Detections(stamp_ns, (det,) * k, truth)


def test_pairer_matches_by_stamp_in_order_and_lets_a_sweep_go_after_its_wait() -> None:
    pairer = StampPairer(wait_s=1.0)
    pairer.add_sweep(sweep(10), now_s=0.0)
    pairer.add_sweep(sweep(20), now_s=0.1)
    pairer.add_detections(boxes(20, 2))
    assert pairer.pop(0.5) == []  # 20 is paired but waits behind 10
    pairer.add_detections(boxes(10, 1))
    assert [(s.stamp_ns, len(d.boxes)) for s, d in pairer.pop(0.6)] == [(10, 1), (20, 2)]
    pairer.add_sweep(sweep(30), now_s=1.0)
    assert pairer.pop(1.9) == []
    ((s, d),) = pairer.pop(2.0)
    assert s.stamp_ns == 30 and d is None and pairer.stats.unpaired == 1
    pairer.add_sweep(sweep(25), now_s=2.0)  # older than the last handed on
    pairer.add_detections(boxes(30, 1))  # its sweep went without it
    assert len(pairer) == 0 and pairer.stats.late == 2


def test_inbox_bounds_each_kind_and_counts_what_it_drops() -> None:
    inbox = Inbox(bound=2)
    for blob in (b"a", b"b", b"c"):
        inbox.offer(LIDAR, blob)
    inbox.offer(DETECTIONS, b"d")  # detections have their own bound, DETECTIONS_PER_SWEEP times larger
    assert inbox.dropped == {LIDAR: 1, DETECTIONS: 0}
    assert inbox.take(0.1) == (LIDAR, b"a")
    inbox.offer(LIDAR, b"e")  # room again
    assert [inbox.take(0.1) for _ in range(3)] == [(LIDAR, b"b"), (DETECTIONS, b"d"), (LIDAR, b"e")]
    assert inbox.take(0.01) is None and inbox.dropped[LIDAR] == 1
    for _ in range(2 * DETECTIONS_PER_SWEEP + 1):
        inbox.offer(DETECTIONS, b"d")
    assert inbox.dropped[DETECTIONS] == 1


def test_no_publisher_within_the_start_timeout_is_an_error_with_the_fix() -> None:
    bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{free_port()}")
    source = ZenohSource(ZenohSourceConfig(start_timeout_s=0.3), "t2", bus, threading.Event())
    with pytest.raises(SensorError, match="tools/publish_sim.py"):
        next(iter(source))
    source.close()


class Robot:
    """A stand-in robot on the bus: a session that publishes on the sensor keys and watches `taken`."""

    def __init__(self, bus: BusConfig, robot_id: str) -> None:
        self.session = open_session(bus)
        self.robot_id = robot_id
        self.taken = -1
        self._sub = self.session.declare_subscriber(key(SENSORS_TAKEN, robot=robot_id), self._on_taken)
        self.token = self.session.liveliness().declare_token(key(SENSORS_ALIVE, robot=robot_id))

    def _on_taken(self, sample: zenoh.Sample) -> None:
        self.taken = max(self.taken, json.loads(sample.payload.to_string())["frames"])

    def wait_taken(self, frames: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.taken < frames:
            assert time.monotonic() < deadline, f"the agent took {self.taken} frames, not {frames}"
            time.sleep(0.02)

    def put(self, which: str, blob: bytes) -> None:
        self.session.put(key(which, robot=self.robot_id), blob)


@pytest.mark.timeout(60)
def test_malformed_messages_are_counted_and_dropped_and_the_stream_ends_when_the_robot_leaves(tmp_path) -> None:
    bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{free_port()}")
    cfg = ZenohSourceConfig(detections_wait_s=5.0, idle_timeout_s=30.0)
    source = ZenohSource(cfg, "t1", bus, threading.Event(), gt_dir=tmp_path / "gt")
    frames: list = []
    reader = threading.Thread(target=lambda: frames.extend(source), daemon=True)
    reader.start()
    robot = Robot(bus, "t1")
    robot.wait_taken(0)  # the source is subscribed
    truth = SimTruth(np.eye(4), ("v1",), np.array([[3.0, 4.0, 0.5]]))
    robot.put(SENSORS_DETECTIONS, encode(boxes(100, 2, truth)))
    robot.put(SENSORS_LIDAR, encode(sweep(100)))
    robot.put(SENSORS_LIDAR, b"\x93garbage bytes")
    robot.put(SENSORS_LIDAR, encode(boxes(150, 1).boxes[0]))  # a Detection record on the lidar key
    robot.put(SENSORS_LIDAR, encode(sweep(150))[:-7])  # truncated
    robot.put(SENSORS_LIDAR, encode(dataclasses.replace(sweep(150), intensity=np.zeros(3, np.float32))))
    robot.put(SENSORS_DETECTIONS, encode(sweep(150)))  # a Sweep on the detections key
    robot.put(SENSORS_DETECTIONS, encode(boxes(200, 1, truth)))
    robot.put(SENSORS_LIDAR, encode(sweep(200)))
    robot.wait_taken(2)
    robot.token.undeclare()  # the robot leaves: the stream ends
    reader.join(timeout=20)
    assert not reader.is_alive()
    source.close()
    robot.session.close()
    assert [(f.seq, f.stamp_ns, len(f.detections)) for f in frames] == [(0, 100, 2), (1, 200, 1)]
    np.testing.assert_array_equal(frames[1].sweep.points, sweep(200).points)
    assert frames[1].truth is not None and frames[1].truth.vehicle_ids == ("v1",)
    summary = source.summary()
    assert summary.malformed_by_key == {"dslp/t1/sensors/lidar": 4, "dslp/t1/sensors/detections": 1}
    assert summary.malformed_messages == 5 and summary.end_of_stream == "publisher left"
    assert summary.dropped_frames == summary.unpaired_sweeps == summary.late_messages == 0
    assert source.counts().to_json() == {"frames": 2, "dropped": 0, "points": 50, "malformed": 5, "unpaired": 0,
                                         "late": 0}
    assert len((tmp_path / "gt" / "poses.tum").read_text().splitlines()) == 2
