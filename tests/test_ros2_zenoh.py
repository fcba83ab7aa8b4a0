"""Source `ros2_zenoh`: CDR messages on zenoh-bridge-ros2dds' keys and liveliness tokens, real zenoh on loopback.

The bridge itself is the boundary faked here: a session that declares its publisher tokens and puts the CDR
bytes of PointCloud2 and Detection3DArray messages written by rosbags, as the bridge forwards a DDS sample.
"""

import threading
import time

import numpy as np
import pytest
import zenoh

from agent.sources.ros2_zenoh import Ros2ZenohConfig, Ros2ZenohSource, topic_key
from agent.sources.ros_messages import DETECTION3D_ARRAY, POINTCLOUD2, ros_typestore
from agent.sources.rosbag_writer import cloud, detection_array
from core.bus import open_session
from core.config import BusConfig
from core.errors import SensorError
from tests.rosbag_support import car_ahead
from tests.support import free_port
from tests.synthetic_town import frames_along, make_town, straight


class Bridge:
    """What zenoh-bridge-ros2dds shows of a ROS 2 robot: a publisher token per topic and the CDR samples."""

    def __init__(self, bus: BusConfig, topics: dict[str, str], namespace: str = "") -> None:
        self.session = open_session(bus)
        zid = str(self.session.info.zid())
        self.tokens = {t: self.session.liveliness().declare_token(
            f"@ros2_lv/{zid}/MP/{topic_key(t, namespace).replace('/', '§')}/{typ.replace('/', '§')}/:::")
            for t, typ in topics.items()}
        # reliable ROS 2 topics: the bridge blocks rather than drop (zenoh's default for a put is to drop)
        self.pubs = {t: self.session.declare_publisher(topic_key(t, namespace),
                                                       congestion_control=zenoh.CongestionControl.BLOCK)
                     for t in topics}

    def wait_matched(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not all(p.matching_status.matching for p in self.pubs.values()):
            assert time.monotonic() < deadline, "the source never subscribed"
            time.sleep(0.02)


@pytest.fixture(scope="module")
def frames():
    return frames_along(make_town(seed=2), straight(8.0), 4, columns=256, detections=car_ahead)


@pytest.mark.timeout(60)
def test_clouds_and_boxes_from_the_bridge_become_frames_and_the_stream_ends_with_the_route(frames) -> None:
    bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{free_port()}")
    bridge = Bridge(bus, {"/ouster/points": POINTCLOUD2, "/objects": DETECTION3D_ARRAY}, namespace="/robot1")
    cfg = Ros2ZenohConfig(lidar_topic="/ouster/points", detections_topic="/objects", namespace="/robot1",
                          detections_wait_s=5.0)
    source = Ros2ZenohSource(cfg, bus, threading.Event())
    got: list = []
    reader = threading.Thread(target=lambda: got.extend(source), daemon=True)
    reader.start()
    bridge.wait_matched()
    store = ros_typestore()
    for f in frames:
        bridge.pubs["/objects"].put(bytes(store.serialize_cdr(detection_array(store, f), DETECTION3D_ARRAY)))
        bridge.pubs["/ouster/points"].put(bytes(store.serialize_cdr(cloud(store, f, "t"), POINTCLOUD2)))
    bridge.pubs["/ouster/points"].put(b"\x00\x01\x00\x00not a cloud")
    deadline = time.monotonic() + 20.0
    while source.counts().to_json() != {"frames": 4, "dropped": 0, "points": len(frames[-1].sweep.points),
                                         "malformed": 1, "unpaired": 0}:
        assert time.monotonic() < deadline, source.counts()
        time.sleep(0.02)
    bridge.tokens["/ouster/points"].undeclare()  # the robot's publisher went: the bridge drops the route
    reader.join(timeout=20)
    assert not reader.is_alive()
    source.close()
    bridge.session.close()
    assert len(got) == len(frames), (source.summary(), source.counts())
    for f, g in zip(frames, got, strict=True):
        assert g.stamp_ns == f.stamp_ns - frames[0].stamp_ns + 100_000_000  # from the first header stamp
        np.testing.assert_allclose(g.sweep.points, f.sweep.points, atol=1e-5)
        np.testing.assert_allclose(g.sweep.point_time_s, f.sweep.point_time_s, atol=1e-9)
        assert [d.label for d in g.detections] == ["car"]
        np.testing.assert_allclose(g.detections[0].center_m, f.detections[0].center_m, atol=1e-9)
    summary = source.summary()
    assert summary.lidar_key == "robot1/ouster/points" and summary.end_of_stream == "publisher left"
    assert summary.malformed_messages == 1 and summary.unpaired_sweeps == 0


@pytest.mark.timeout(60)
def test_a_topic_the_bridge_does_not_offer_fails_at_start_with_the_list() -> None:
    bus = BusConfig(hub_endpoint=f"tcp/127.0.0.1:{free_port()}")
    bridge = Bridge(bus, {"/points": POINTCLOUD2, "/imu": "sensor_msgs/msg/Imu"})
    time.sleep(0.3)
    with pytest.raises(SensorError, match=r"lidar topic '/velodyne_points' is not there.*"
                                          r"/imu \(sensor_msgs/msg/Imu\), /points \(sensor_msgs/msg/PointCloud2\)"):
        Ros2ZenohSource(Ros2ZenohConfig(lidar_topic="/velodyne_points"), bus, threading.Event())
    with pytest.raises(SensorError, match="lidar topic '/imu' has type sensor_msgs/msg/Imu"):
        Ros2ZenohSource(Ros2ZenohConfig(lidar_topic="/imu"), bus, threading.Event())
    bridge.session.close()


def test_topic_keys_follow_the_bridge() -> None:
    assert topic_key("/points") == "points" and topic_key("/ns/points", "/bot") == "bot/ns/points"
