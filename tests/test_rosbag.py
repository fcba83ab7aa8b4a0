"""Source `rosbag`: bags written with rosbags' own writers from synthetic frames, read back and mapped.

The only fake is the sensor (tests/synthetic_town.py); the bag files, their readers, kiss-icp, the loop
closer and gtsam are the real ones. One drive of 25 s circles a block once and a bit, so the run closes
loops; the bag's run must close the same ones as the in-process run and land within 5 % of its ATE.
"""

import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from agent.config import AgentSection
from agent.eval.slam import ate_rmse
from agent.mapping import Mapping
from agent.sources.factory import make_source
from agent.sources.ros_messages import DETECTION3D_ARRAY, POINTCLOUD2
from agent.sources.rosbag import RosbagConfig, RosbagSource, pick_topic
from agent.sources.rosbag_writer import PERIOD_NS, write_bag
from core.config import BusConfig
from core.errors import SensorError
from tests.rosbag_support import car_ahead
from tests.support import private_bus_toml
from tests.synthetic_town import frames_along, make_town, straight
from tests.test_odometry import ListSink, relative_to_first

LOOP_FRAMES = 250  # 25 s at 8 m/s on a 27 m radius: one lap (21 s) and a revisit
TIME_FIELD = {"sqlite3": "t", "mcap": "time", "ros1": "timestamp"}  # Ouster, Velodyne, Hesai


@pytest.fixture(scope="module")
def drive():
    """The circling drive's frames, with ground truth relative to the first pose (the run's world frame)."""
    return relative_to_first(frames_along(make_town(seed=1), straight(8.0, yaw_rate=0.3), LOOP_FRAMES,
                                          detections=car_ahead))


def _read(path, **cfg) -> list:
    source = RosbagSource(RosbagConfig(path=str(path), **cfg))
    frames = list(source)
    source.close()
    return frames


@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "ros1"])
def test_each_bag_format_gives_back_the_frames(tmp_path, drive, storage) -> None:
    frames = drive[:5]
    got = _read(write_bag(tmp_path / "bag", frames, storage, TIME_FIELD[storage]))
    assert len(got) == 5
    first_header = frames[0].stamp_ns - PERIOD_NS  # stamps count from the first cloud's header stamp
    for f, g in zip(frames, got, strict=True):
        assert abs(g.stamp_ns - (f.stamp_ns - first_header)) < 1_000  # float32 / float64-epoch times: < 1 us
        np.testing.assert_allclose(g.sweep.points, f.sweep.points, atol=1e-5)  # float32 on the wire
        np.testing.assert_allclose(g.sweep.point_time_s, f.sweep.point_time_s, atol=1e-6)
        np.testing.assert_allclose(g.sweep.intensity, f.sweep.intensity, atol=1e-6)
        np.testing.assert_array_equal(g.sweep.ring, f.sweep.ring)
        assert np.isnan(g.sweep.road_prob).all() and not g.sweep.rgb.any()
        np.testing.assert_allclose(g.T_base_lidar, f.T_base_lidar, atol=1e-12)  # from /tf_static
        (d,), (e,) = g.detections, f.detections
        assert d.label == e.label and d.score == e.score
        np.testing.assert_allclose([*d.center_m, *d.size_m, d.yaw_rad], [*e.center_m, *e.size_m, e.yaw_rad],
                                   atol=1e-9)


def test_a_cloud_without_time_field_is_not_deskewed_and_the_mount_falls_back_to_config(tmp_path, drive) -> None:
    path = write_bag(tmp_path / "bag", drive[:2], "mcap", None, with_tf=False)
    got = _read(path, lidar_mount_xyz_m=(0.5, 0.0, 1.7))
    assert not got[0].sweep.point_time_s.any() and got[0].stamp_ns == 0  # every point at the header stamp
    np.testing.assert_allclose(got[0].T_base_lidar[:3, 3], [0.5, 0.0, 1.7])


@pytest.mark.parametrize("flag,topic,message", [
    ("lidar_topic", "/velodyne_points", "lidar topic '/velodyne_points' is not there"),
    ("lidar_topic", "/detections", "lidar topic '/detections' has type vision_msgs/msg/Detection3DArray"),
    ("detections_topic", "/objects", "detections topic '/objects' is not there"),
])
def test_a_wrong_topic_fails_at_start_with_the_bags_topics(tmp_path, drive, flag, topic, message) -> None:
    path = write_bag(tmp_path / "bag", drive[:1], "sqlite3", "t")
    with pytest.raises(SensorError, match=message) as err:
        RosbagSource(RosbagConfig(path=str(path), **{flag: topic}))
    for listed in ("/points (sensor_msgs/msg/PointCloud2)", "/detections (vision_msgs/msg/Detection3DArray)",
                   "/tf_static (tf2_msgs/msg/TFMessage)"):
        assert listed in str(err.value)


def test_an_empty_topic_is_the_only_one_of_its_type() -> None:
    topics = {"/a": POINTCLOUD2, "/b": POINTCLOUD2, "/d": DETECTION3D_ARRAY}
    assert pick_topic(topics, "/b", POINTCLOUD2, "lidar", required=True) == "/b"
    assert pick_topic(topics, "", DETECTION3D_ARRAY, "detections", required=False) == "/d"
    assert pick_topic({"/a": POINTCLOUD2}, "", DETECTION3D_ARRAY, "detections", required=False) == ""
    with pytest.raises(SensorError, match="2 sensor_msgs/msg/PointCloud2 topics.*--lidar-topic"):
        pick_topic(topics, "", POINTCLOUD2, "lidar", required=True)


@pytest.mark.timeout(600)
def test_a_bag_run_matches_the_in_process_run(tmp_path, drive) -> None:
    truth = np.stack([f.truth.T_world_base for f in drive])
    runs = {}
    bag = write_bag(tmp_path / "bag", drive, "mcap", "t")
    cfg = AgentSection.model_validate({"source": "rosbag", "rosbag": {"path": str(bag)}})
    for name in ("in_process", "bag"):
        source = None if name == "in_process" else make_source(cfg, tmp_path / name, BusConfig(), threading.Event(),
                                                                None)
        frames = drive if source is None else list(source)
        mapping = Mapping(cfg, "r1", ListSink(), tmp_path / name)
        for f in frames:
            mapping.step(f)
        summary = mapping.finish()
        runs[name] = ({(r.ref_id, r.query_id) for r in mapping.graph.accepted},
                      ate_rmse(mapping.graph.world_poses(), truth), summary.tracks)
        if source is not None:
            assert source.summary().frames == LOOP_FRAMES and source.summary().lidar_mount == "tf_static"
            source.close()
    (closures_a, ate_a, tracks_a), (closures_b, ate_b, tracks_b) = runs["in_process"], runs["bag"]
    assert closures_a and closures_b == closures_a
    assert abs(ate_b - ate_a) <= 0.05 * ate_a and tracks_b == tracks_a


AGENT = [sys.executable, "-c", "from agent.cli import main; main()"]


def _agent(tmp_path, *args: str) -> subprocess.CompletedProcess:
    config = tmp_path / "config.toml"
    config.write_text(private_bus_toml())
    env = dict(os.environ, OMP_NUM_THREADS="1", HOME=str(tmp_path / "home"))
    return subprocess.run([*AGENT, "run", "--config", str(config), "--no-learner", *args], env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.timeout(300)
def test_dslp_agent_runs_a_bag_and_a_wrong_topic_stops_it_at_start(tmp_path, drive) -> None:
    bag = write_bag(tmp_path / "bag", drive[:30], "sqlite3", "t")
    wrong = _agent(tmp_path, "--bag", str(bag), "--lidar-topic", "/velodyne_points", "--out", str(tmp_path / "w"))
    assert wrong.returncode == 1
    assert "'/velodyne_points' is not there" in wrong.stderr and "/points (sensor_msgs/msg/PointCloud2)" in wrong.stderr
    ok = _agent(tmp_path, "--bag", str(bag), "--lidar-topic", "/points", "--detections-topic", "/detections",
                "--out", str(tmp_path / "run"))
    assert ok.returncode == 0, ok.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["source"] == "rosbag" and summary["frames"] == 30 and summary["detections"] == 30
    assert summary["lidar_mount"] == "tf_static"
