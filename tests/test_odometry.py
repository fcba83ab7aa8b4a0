"""Odometry on synthetic sweeps, and the whole front end on a short drive with a tracked car."""

import json

import gtsam
import numpy as np
from kiss_icp.preprocess import Preprocessor

from agent.config import AgentSection
from agent.mapping import Mapping
from agent.slam.odometry import Odometry, OdometryConfig, deskew
from agent.slam.poses import pose_distance
from agent.slam.tum import read_tum
from replay.schema import Detection, Frame, SimTruth
from tests.synthetic_town import frames_along, make_town, straight


def relative_to_first(frames: list[Frame]) -> list[Frame]:
    """The run's world frame is the first pose (docs/architecture.md): re-express the synthetic truth so."""
    T0 = np.linalg.inv(frames[0].truth.T_world_base)
    return [Frame(f.seq, f.stamp_ns, f.sweep, f.detections, f.T_base_lidar,
                  SimTruth(T0 @ f.truth.T_world_base, f.truth.vehicle_ids, f.truth.vehicle_pose))
            for f in frames]


def test_odometry_follows_a_curved_drive() -> None:
    frames = relative_to_first(frames_along(make_town(seed=2), straight(8.0, yaw_rate=0.1), 30))
    odom = Odometry(OdometryConfig())
    steps = [odom.register(f) for f in frames]
    err_m, err_rad = pose_distance(steps[-1].T_odom_base, frames[-1].truth.T_world_base)
    # 23 m driven; the synthetic street is near-degenerate along the road
    assert err_m < 0.06 * 23.0 and err_rad < 0.02
    assert steps[-1].points_base.shape == frames[-1].sweep.points.shape  # every point kept, deskewed


class ListSink:
    def __init__(self) -> None:
        self.samples = []

    def put(self, sample) -> None:
        self.samples.append(sample)


def test_front_end_writes_poses_and_summary(tmp_path) -> None:
    def car(i: int, T_world_base: np.ndarray) -> tuple[Detection, ...]:
        p_world = np.array([30.0 + 10.0 * (i + 1) * 0.1, -2.5, 0.8, 1.0])
        c = (np.linalg.inv(T_world_base) @ p_world)[:3] - [0, 0, 1.9]
        return (Detection(c, np.array([4.5, 1.9, 1.6]), 0.0, "car", 0.9),)
    frames = relative_to_first(frames_along(make_town(seed=4), straight(8.0), 40, detections=car))
    cfg = AgentSection.model_validate({"pose_graph": {"loop_closure": {"enabled": False}}})
    sink = ListSink()
    fe = Mapping(cfg, "r1", sink, tmp_path)
    for f in frames:
        assert set(fe.step(f)) == {"odometry", "pose_graph", "tracker", "bev", "samples"}
    summary = fe.finish()
    stamps, poses = read_tum(tmp_path / "poses.tum")
    assert len(stamps) == 40 and abs(stamps[0] - frames[0].stamp_ns * 1e-9) < 1e-6
    assert summary.frames == 40 and summary.pose_graph_nodes == 2
    assert summary.truth.ate_rmse_m < 0.5 and summary.loop_closures_accepted == 0
    assert summary.tracks == 1
    (track,) = fe.tracker.all_tracks()
    assert track.moving and len(track.frames) == 40
    # 32 m driven: samples opened from 10 m on and finalised 10 m later, each with the ego and the car
    assert len(sink.samples) >= 5 and summary.samples == len(sink.samples)
    assert all({t.track_id for t in s.trajectories} == {-1, track.track_id} for s in sink.samples)
    assert json.loads((tmp_path / "slam_summary.json").read_text())["frames"] == 40


def test_odometry_keeps_track_across_dropped_frames() -> None:
    # a realtime source drops frames when the agent is late: the gaps below are 1-4 sensor periods
    frames = relative_to_first(frames_along(make_town(seed=2), straight(8.0, yaw_rate=0.1), 40))
    kept = [frames[i] for i in (0, 1, 2, 3, 5, 6, 9, 10, 14, 15, 16, 19, 20, 24, 25, 26, 29, 30, 33, 37, 38, 39)]
    odom = Odometry(OdometryConfig())
    steps = [odom.register(f) for f in kept]
    err_m, err_rad = pose_distance(steps[-1].T_odom_base, kept[-1].truth.T_world_base)
    assert err_m < 0.06 * 31.0 and err_rad < 0.02


def test_deskew_equals_kiss_icp_preprocessing() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-60.0, 60.0, (5000, 3))
    times = rng.uniform(0.0, 0.1, 5000)
    kiss = Preprocessor(max_range=np.inf, min_range=0.0, deskew=True, max_num_threads=1)
    for xi in (np.array([0.01, -0.02, 0.08, 1.4, 0.1, 0.02]), np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0])):
        expected = kiss.preprocess(points, times, gtsam.Pose3.Expmap(xi).matrix())
        np.testing.assert_allclose(deskew(points, times, xi), expected, rtol=0, atol=1e-9)
