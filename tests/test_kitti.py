"""KITTI layout source and odometry: files written by the test, from the synthetic town sensor."""

import numpy as np

from agent.slam.odometry import Odometry, OdometryConfig
from agent.slam.poses import pose_distance
from agent.sources.kitti import KittiConfig, KittiSource
from agent.sources.kitti_writer import KittiWriter
from tests.synthetic_town import MOUNT_HEIGHT, T_BASE_LIDAR, cast, make_town, straight


def write_sequence(root, n: int) -> np.ndarray:
    """n scans along a gentle curve in a KITTI folder with its own poses.txt; returns the (n, 4, 4) lidar poses."""
    town, pose_at = make_town(seed=5), straight(8.0, yaw_rate=0.05)
    writer, poses = KittiWriter(root, root / "poses.txt"), []
    for k in range(n):
        sweep, _ = cast(town, pose_at, k * 0.1, seed=k)
        T = pose_at(sweep.stamp_ns * 1e-9) @ T_BASE_LIDAR
        T[2, 3] += MOUNT_HEIGHT
        writer.write(sweep.stamp_ns, sweep.points, sweep.intensity, T)
        poses.append(T)
    writer.close()
    return np.stack(poses)


def test_kitti_layout_yields_frames_that_odometry_tracks(tmp_path) -> None:
    lidar_poses = write_sequence(tmp_path, 30)
    source = KittiSource(KittiConfig(sequence_dir=str(tmp_path)))
    frames = list(source)
    assert len(frames) == len(source) == 30
    f = frames[3]
    assert f.sweep.points.shape[1] == 3 and np.all(np.isnan(f.sweep.road_prob))
    assert 0.0 <= f.sweep.point_time_s.min() and f.sweep.point_time_s.max() <= 0.1
    truth = np.linalg.inv(lidar_poses[0]) @ lidar_poses
    np.testing.assert_allclose(frames[-1].truth.T_world_base, truth[-1], atol=1e-6)
    odom = Odometry(OdometryConfig())
    est = [odom.register(fr).T_odom_base for fr in frames]
    err_m, err_rad = pose_distance(est[-1], truth[-1])
    assert err_m < 0.05 * 8.0 * 2.9 and err_rad < 0.02  # under 5 % of the 23 m driven
