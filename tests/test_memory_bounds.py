"""Bounded per-frame state: compact truth, appendable arrays, far BEV tiles spilled or dropped."""

import numpy as np

from agent.eval.truth_log import TruthLog
from agent.perception.bev.map import BevConfig, BevMap
from agent.slam.pose_graph import Anchor
from agent.slam.poses import planar_pose
from core.growable import Growable
from replay.schema import SimTruth, Sweep


def test_growable_keeps_every_row_across_reallocations() -> None:
    g = Growable((2,), np.int64)
    for k in range(200):
        g.append([k, -k])
    assert len(g) == 200
    np.testing.assert_array_equal(g.view(), np.stack([np.arange(200), -np.arange(200)], 1))


def test_truth_log_keeps_the_ego_pose_and_only_vehicles_near_it() -> None:
    log = TruthLog(range_m=40.0)
    for k in range(3):
        T = planar_pose(10.0 * k, 0.0, 0.0)
        ids = (f"car{0}", f"car{1}", "far")
        pose = np.array([[10.0 * k + 5.0, 0.0, 0.1], [10.0 * k, 39.0, 0.2], [500.0, 0.0, 0.0]])
        log.add(SimTruth(T, ids, pose))
    assert len(log) == 3
    np.testing.assert_array_equal(log.poses()[:, 0, 3], [0.0, 10.0, 20.0])
    assert log.vehicle_ids == [("car0", "car1")] * 3
    np.testing.assert_array_equal(log.vehicle_pose[2], [[25.0, 0.0, 0.1], [20.0, 39.0, 0.2]])
    assert log.vehicle_ids[0][0] is log.vehicle_ids[2][0]  # one string per id


def _drive(bev: BevMap) -> None:
    """Two sweeps 600 m apart, each with road, other, paint and a static vehicle point."""
    pts = np.array([[5.0, 0.0, 0.0], [6.0, 1.0, 0.5], [7.0, -1.0, 0.0], [8.0, 0.0, 0.3]])
    sweep = Sweep(0, pts, np.zeros(4), np.array([0.05, 0.2, 0.7, 0.1], np.float32), np.zeros(4, np.uint8),
                  np.array([[80, 80, 80], [10, 200, 30], [250, 250, 250], [5, 5, 5]], np.uint8),
                  np.array([0.9, 0.2, 0.8, 0.1], np.float32))
    cls = np.array([0, 0, 0, 1], np.int8)
    for node, x in ((0, 0.0), (1, 600.0)):
        bev.accumulate(sweep, pts, cls, planar_pose(x, 0.0, 0.0), Anchor(node, np.eye(4)), pts[:, 2])


def test_far_tiles_spilled_to_disk_come_back_identical(tmp_path) -> None:
    bev = BevMap(BevConfig(keep_radius_m=250.0, spill="disk"), tmp_path)
    _drive(bev)
    view = planar_pose(6.0, 0.0, 0.0)
    before = bev.crop_layers(view, 64, 0.2)
    nodes = {0: np.eye(4), 1: planar_pose(600.0, 0.0, 0.0)}
    assert bev.evict(np.array([600.0, 0.0]), nodes.__getitem__) > 0
    assert bev.tiles.in_memory() < len(bev.tiles.keys())  # the tiles around x = 0 went to disk
    after = bev.crop_layers(view, 64, 0.2)
    for a, b in ((before.maps, after.maps), (before.count, after.count), (before.static, after.static)):
        np.testing.assert_array_equal(a, b)
    assert before.count.sum() == 3 and before.static.max() > 0  # road, other, paint; the parked car is static


def test_far_tiles_are_forgotten_with_drop(tmp_path) -> None:
    bev = BevMap(BevConfig(keep_radius_m=250.0, spill="drop"), tmp_path)
    _drive(bev)
    nodes = {0: np.eye(4), 1: planar_pose(600.0, 0.0, 0.0)}
    assert bev.evict(np.array([600.0, 0.0]), nodes.__getitem__) > 0
    assert bev.crop_layers(planar_pose(6.0, 0.0, 0.0), 64, 0.2).count.sum() == 0
    assert bev.crop_layers(planar_pose(606.0, 0.0, 0.0), 64, 0.2).count.sum() == 3
    assert not list(tmp_path.iterdir())  # nothing was written
