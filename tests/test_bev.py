"""BEV map: channel values on a known cloud, crop geometry, re-render after a closure, disk spill."""

import math

import numpy as np
import pytest

from agent.perception.bev.input import UNOBSERVED, road_evidence, stored_bev
from agent.perception.bev.map import (
    _LOCAL_BITS,
    _LOCAL_MASK,
    _TILE_OFFSET,
    KEEP,
    MOVING,
    STATIC,
    BevConfig,
    BevMap,
    _cell_sums,
    _merge_cells,
    _tile_cell_sums,
    classify_points,
)
from agent.perception.bev.store import SpillStore
from agent.perception.ground import estimate_ground
from agent.slam.pose_graph import Anchor
from agent.slam.poses import planar_pose
from replay.schema import Detection, Sweep, to_unit_u8

N = 256
RES = 0.2


def sweep_of(points: np.ndarray, road: np.ndarray, intensity: np.ndarray, rgb: np.ndarray) -> Sweep:
    n = len(points)
    return Sweep(stamp_ns=0, points=points, point_time_s=np.zeros(n), intensity=intensity.astype(np.float32),
                 ring=np.zeros(n, np.uint8), rgb=rgb.astype(np.uint8), road_prob=road.astype(np.float32))


def known_cloud() -> tuple[Sweep, np.ndarray]:
    """Cell x in [1.0, 1.2), y in [0.0, 0.2): 3 road points, 1 other, 1 the camera did not label; one too high."""
    pts = np.array([[1.05, 0.05, 0.0], [1.1, 0.1, 0.0], [1.15, 0.15, 0.0], [1.1, 0.05, 0.5],
                    [1.1, 0.1, 3.5], [1.1, 0.1, 0.1]])
    road = np.array([1.0, 0.9, 0.8, 0.1, 1.0, np.nan])
    intensity = np.array([0.3, 0.6, 0.6, 0.9, 0.9, 0.9])
    rgb = np.array([[60, 60, 60], [60, 60, 60], [60, 60, 60], [200, 100, 0], [0, 0, 0], [0, 0, 0]])
    return sweep_of(pts, road, intensity, rgb), pts


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + np.exp(-x))


def test_layer_values_on_a_known_cloud() -> None:
    cfg = BevConfig()
    bev = BevMap(cfg, spill_dir=None)
    sweep, pts = known_cloud()
    bev.accumulate(sweep, pts, np.full(len(pts), KEEP, np.int8), np.eye(4), Anchor(0, np.eye(4)), pts[:, 2])
    crop = bev.crop_layers(planar_pose(0.0, 0.0, np.pi / 2), N, RES)  # heading up = world +y
    # the cell's centre (1.1, 0.1) is 5.5 px right of and 0.5 px above the centre
    row, col = N // 2 - 1, N // 2 + 5
    # every kept return counts, the one the camera did not label too
    assert crop.count[row, col] == 5 and crop.count.sum() == 5
    # the camera's layers over its 4 labelled points (3 road), the lidar's over all 5: 4 within 0.2 m of the
    # ground (height = z here), their intensity 2.4, heights 0, 0, 0, 0.5, 0.1
    expected = [4 / 6, sigmoid(24.0 * (1.5 / 4 - 0.15)), *(np.array([380, 280, 180]) / 4 / 255),
                5 / 7, sigmoid(24.0 * (2.4 / 5 - 0.15)), 0.6 / 5 / 3.0, 1 - np.exp(-5 / 8)]
    # stored as samples keep them, k/255 (replay/schema.py)
    np.testing.assert_array_equal(crop.maps[:, row, col], to_unit_u8(np.array(expected)))
    empty = np.ones((N, N), bool)
    empty[row, col] = False
    fills = to_unit_u8(UNOBSERVED)  # r and ground 0.5, eps and intensity 0.027, the rest 0
    np.testing.assert_array_equal(crop.maps[:, empty], np.repeat(fills[:, None], empty.sum(), axis=1))
    assert to_unit_u8(np.array(sigmoid(-24.0 * 0.15))) == fills[1] == fills[6]


def test_a_lidar_only_sweep_fills_the_lidar_layers_and_leaves_the_camera_ones_unobserved() -> None:
    sweep, pts = known_cloud()
    lidar_only = sweep_of(pts, np.full(len(pts), np.nan), sweep.intensity, np.zeros((len(pts), 3)))
    bev = BevMap(BevConfig(), spill_dir=None)
    bev.accumulate(lidar_only, pts, np.full(len(pts), KEEP, np.int8), np.eye(4), Anchor(0, np.eye(4)), pts[:, 2])
    crop = bev.crop_layers(planar_pose(0.0, 0.0, np.pi / 2), N, RES)
    row, col = N // 2 - 1, N // 2 + 5
    assert crop.count[row, col] == 5
    # the camera's layers hold their fill bytes everywhere, and r reads exactly 0.5 (never road) where the lidar saw
    np.testing.assert_array_equal(crop.maps[:5], np.broadcast_to(to_unit_u8(UNOBSERVED[:5])[:, None, None], (5, N, N)))
    assert np.all(stored_bev(crop.maps, crop.count)[0] == 0.5)  # as the learner and the live agent read it
    np.testing.assert_array_equal(crop.maps[5:, row, col], to_unit_u8(np.array(
        [5 / 7, sigmoid(24.0 * (2.4 / 5 - 0.15)), 0.6 / 5 / 3.0, 1 - np.exp(-5 / 8)])))


def test_height_comes_from_the_ground_grid_and_is_clipped_to_the_layer_range() -> None:
    cfg = BevConfig()
    xy = np.stack(np.meshgrid(np.arange(-20.0, 20.0, 0.5), np.arange(-20.0, 20.0, 0.5)), -1).reshape(-1, 2)
    ground_pts = np.c_[xy, np.full(len(xy), -1.9)]  # the road 1.9 m below the base
    wall = np.array([[10.3, 10.3, z] for z in (-1.0, 0.0, 0.5)])  # one cell of a wall, 0.9-2.4 m up
    pit = np.array([[1.3, 1.3, -2.5]])  # within min_range_m, so not in the grid: 0.6 m below the ground
    pts = np.vstack([ground_pts, wall, pit])
    grid = estimate_ground(pts, reach_m=80.0, min_range_m=2.5, cell_m=1.0, window_m=7.0, max_slope=0.1)
    height = pts[:, 2] - grid.at(pts[:, :2])
    np.testing.assert_allclose(height[:len(xy)], 0.0)
    np.testing.assert_allclose(height[len(xy):], [0.9, 1.9, 2.4, -0.6])
    bev = BevMap(cfg, spill_dir=None)
    sweep = sweep_of(pts, np.full(len(pts), np.nan), np.zeros(len(pts)), np.zeros((len(pts), 3)))
    bev.accumulate(sweep, pts, np.full(len(pts), KEEP, np.int8), np.eye(4), Anchor(0, np.eye(4)), height)
    crop = bev.crop_layers(planar_pose(0.0, 0.0, np.pi / 2), N, RES)
    r, c = N // 2 - 1 - 51, N // 2 + 51  # the wall's cell (10.3, 10.3), no ground return in it
    assert crop.count[r, c] == 3 and crop.maps[5, r, c] == to_unit_u8(np.array(1 / 5))
    assert crop.maps[7, r, c] == to_unit_u8(np.array((0.9 + 1.9 + 2.4) / 3 / 3.0))
    r, c = N // 2 - 1 - 6, N // 2 + 6  # the pit's cell (1.3, 1.3): below the ground reads 0, not |h|
    assert crop.count[r, c] == 1 and crop.maps[7, r, c] == 0


def test_moving_points_are_dropped_and_static_ones_form_the_layer() -> None:
    pts = np.array([[5.0, 0.0, 0.5], [5.5, 0.3, 1.0], [-5.0, 0.0, 0.5], [0.0, 8.0, 0.0]])
    boxes = (Detection(np.array([5.0, 0.0, 0.8]), np.array([4.5, 1.9, 1.6]), 0.0, "car", 0.9),
             Detection(np.array([-5.0, 0.0, 0.8]), np.array([4.5, 1.9, 1.6]), 0.0, "car", 0.9))
    cls = classify_points(pts, boxes, np.array([True, False]), margin_m=0.3)
    assert cls.tolist() == [MOVING, MOVING, STATIC, KEEP]
    bev = BevMap(BevConfig(), spill_dir=None)
    sweep = sweep_of(pts, np.ones(4), np.zeros(4), np.zeros((4, 3)))
    bev.accumulate(sweep, pts, cls, np.eye(4), Anchor(0, np.eye(4)), pts[:, 2])
    crop = bev.crop_layers(planar_pose(0.0, 0.0, np.pi / 2), N, RES)
    assert crop.count.sum() == 1
    assert crop.static.max() == 255 and np.count_nonzero(crop.static) == 1


@pytest.mark.parametrize("yaw", [0.0, 0.5, np.pi / 2, 2.8, -2.0])
def test_a_world_point_lands_at_the_expected_pixel(yaw: float) -> None:
    bev = BevMap(BevConfig(), spill_dir=None)
    T_center = planar_pose(37.3, -12.1, yaw)
    local = np.array([2.1, 4.1])  # 2.1 m right of and 4.1 m ahead of the centre pose
    fwd, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    p = T_center[:2, 3] + local[1] * fwd - local[0] * left
    # snap to the centre of its world cell so that nearest sampling picks it from every rotation
    p = (np.floor(p / RES) + 0.5) * RES
    sweep = sweep_of(np.array([[p[0], p[1], 0.0]]), np.ones(1), np.zeros(1), np.zeros((1, 3)))
    bev.accumulate(sweep, sweep.points, np.zeros(1, np.int8), np.eye(4), Anchor(0, np.eye(4)), sweep.points[:, 2])
    count = bev.crop_layers(T_center, N, RES).count
    rows, cols = np.nonzero(count)
    d = p - T_center[:2, 3]
    x, y = -d @ left, d @ fwd  # exact local coordinates of the snapped point
    expect_row, expect_col = N / 2 - y / RES, N / 2 + x / RES  # continuous pixel position
    assert len(rows) >= 1
    assert np.all(np.abs(rows + 0.5 - expect_row) < 1.0) and np.all(np.abs(cols + 0.5 - expect_col) < 1.0)


def test_reanchor_moves_the_map_with_its_node(tmp_path) -> None:
    bev = BevMap(BevConfig(), spill_dir=tmp_path)
    sweep, pts = known_cloud()
    nodes = {0: np.eye(4), 1: planar_pose(30.0, 0.0, 0.0)}
    bev.accumulate(sweep, pts, np.zeros(len(pts), np.int8), nodes[0], Anchor(0, np.eye(4)), pts[:, 2])
    bev.accumulate(sweep, pts, np.zeros(len(pts), np.int8), nodes[1], Anchor(1, np.eye(4)), pts[:, 2])
    view = planar_pose(15.0, 0.0, np.pi / 2)
    before = bev.crop_layers(view, N, RES).count
    nodes[1] = planar_pose(31.0, 0.0, 0.0)  # the closure moves node 1 by 1 m east
    assert bev.reanchor([1], nodes.__getitem__) >= 1
    assert bev.rebuild(np.zeros(2), nodes.__getitem__, math.inf) >= 1 and not bev.stale
    after = bev.crop_layers(view, N, RES).count
    assert before.sum() == after.sum() == 10  # 5 kept returns per node
    (r0, r1), (c0, c1) = np.nonzero(before)  # node 0's cell west of node 1's
    assert after[r0, c0] == before[r0, c0] == 5  # node 0 stays
    assert after[r1, c1 + 5] == before[r1, c1] == 5 and after[r1, c1] == 0  # node 1 moved 5 px east
    # far tiles go to disk and come back unchanged
    assert bev.evict(np.array([5000.0, 0.0]), nodes.__getitem__) > 0
    assert bev.tiles.in_memory() == 0
    np.testing.assert_array_equal(bev.crop_layers(view, N, RES).count, after)


def test_finished_node_rasters_leave_memory_and_come_back_for_a_closure(tmp_path) -> None:
    bev = BevMap(BevConfig(), tmp_path)
    pts = np.array([[5.0, 0.0, 0.0]])
    sweep = Sweep(0, pts, np.zeros(1), np.full(1, 0.05, np.float32), np.zeros(1, np.uint8),
                  np.full((1, 3), 80, np.uint8), np.ones(1, np.float32))
    for node in (0, 1, 2):
        T = planar_pose(20.0 * node, 0.0, 0.0)
        bev.accumulate(sweep, pts, np.zeros(1, np.int8), T, Anchor(node, np.eye(4)), pts[:, 2])
    assert bev.nodes.in_memory() == 0 and bev.nodes.keys() == {0, 1}  # node 2 is still open
    shifted = {0: planar_pose(0.0, 0.0, 0.0), 1: planar_pose(20.0, 2.0, 0.0), 2: planar_pose(40.0, 0.0, 0.0)}
    bev.reanchor([1], shifted.__getitem__)
    bev.rebuild(np.array([40.0, 0.0]), shifted.__getitem__, math.inf)
    view = planar_pose(25.0, 2.0, np.pi / 2)
    assert bev.crop_layers(view, 64, 0.2).count.sum() == 1
    assert bev.nodes.in_memory() == 1  # the re-rendered finished nodes went back to disk; the open one stays


def test_stale_tiles_keep_their_sums_until_rebuilt_and_sweeps_meanwhile_survive(tmp_path) -> None:
    bev = BevMap(BevConfig(), tmp_path)
    pts = np.array([[5.0, 0.0, 0.0]])
    sweep = Sweep(0, pts, np.zeros(1), np.full(1, 0.05, np.float32), np.zeros(1, np.uint8),
                  np.full((1, 3), 80, np.uint8), np.ones(1, np.float32))
    poses = {n: planar_pose(20.0 * n, 0.0, 0.0) for n in (0, 1, 2)}
    for n in (0, 1, 2):
        bev.accumulate(sweep, pts, np.zeros(1, np.int8), poses[n], Anchor(n, np.eye(4)), pts[:, 2])
    view = planar_pose(25.0, 0.0, np.pi / 2)
    before = bev.crop_layers(view, 256, 0.2).count
    poses[1] = planar_pose(20.0, 2.0, 0.0)  # a closure moves node 1 by 2 m north
    assert bev.reanchor([1], poses.__getitem__) > 0
    assert bev.rebuild(np.zeros(2), poses.__getitem__, budget_s=0.0) == 0  # no time this frame: old sums stay
    np.testing.assert_array_equal(bev.crop_layers(view, 256, 0.2).count, before)
    bev.accumulate(sweep, pts, np.zeros(1, np.int8), poses[2], Anchor(2, np.eye(4)), pts[:, 2])  # open node, meanwhile
    assert bev.rebuild(np.zeros(2), poses.__getitem__, math.inf) > 0 and not bev.stale
    after = bev.crop_layers(view, 256, 0.2).count
    assert after.sum() == before.sum() + 1
    # node 1's point moved 2 m north, 10 rows up in the heading-up crop; node 2's cell counts its new sweep
    _, (r1, c1), (r2, c2) = sorted(zip(*np.nonzero(before), strict=True), key=lambda rc: rc[1])  # nodes 0, 1, 2
    assert after[r1, c1] == 0 and after[r1 - 10, c1] == 1
    assert after[r2, c2] == before[r2, c2] + 1


def test_crops_from_one_shared_mosaic_equal_crops_made_apart() -> None:
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-60, 60, (20_000, 2)), rng.uniform(0, 2, 20_000)]
    sweep = sweep_of(pts, rng.uniform(0, 1, len(pts)), rng.uniform(0, 1, len(pts)), rng.integers(0, 255, (len(pts), 3)))
    bev = BevMap(BevConfig(), spill_dir=None)
    bev.accumulate(sweep, pts, np.full(len(pts), KEEP, np.int8), np.eye(4), Anchor(0, np.eye(4)), pts[:, 2])
    poses = [planar_pose(0.0, 0.0, 0.3), planar_pose(-9.0, 4.0, 2.0), planar_pose(7.0, -1.0, -1.2)]
    shared = bev.mosaics(poses, N, RES)
    assert all(m.storage is shared[0].storage for m in shared)
    for T, mosaic in zip(poses, shared, strict=True):
        apart = bev.crop_layers(T, N, RES)
        together = mosaic.layers()
        assert apart.count.sum() > 1000
        np.testing.assert_array_equal(together.count, apart.count)
        np.testing.assert_array_equal(together.maps, apart.maps)
        np.testing.assert_array_equal(together.static, apart.static)


def test_far_stale_tiles_wait_until_the_robot_comes_back(tmp_path) -> None:
    bev = BevMap(BevConfig(), tmp_path)
    pts = np.array([[5.0, 0.0, 0.0]])
    sweep = Sweep(0, pts, np.zeros(1), np.full(1, 0.05, np.float32), np.zeros(1, np.uint8),
                  np.full((1, 3), 80, np.uint8), np.ones(1, np.float32))
    poses = {0: planar_pose(0.0, 0.0, 0.0), 1: planar_pose(400.0, 0.0, 0.0)}
    for n in (0, 1):
        bev.accumulate(sweep, pts, np.zeros(1, np.int8), poses[n], Anchor(n, np.eye(4)), pts[:, 2])
    poses[0] = planar_pose(0.0, 2.0, 0.0)  # a closure moves node 0, 400 m behind the robot
    assert bev.reanchor([0], poses.__getitem__) > 0
    far = set(bev.stale)
    assert bev.rebuild(np.array([400.0, 0.0]), poses.__getitem__, math.inf) == 0 and bev.stale == far
    assert bev.rebuild(np.array([20.0, 0.0]), poses.__getitem__, math.inf) > 0 and not bev.stale  # back near it
    assert bev.crop_layers(planar_pose(5.0, 2.0, np.pi / 2), 64, 0.2).count.sum() == 1


def test_a_node_raster_read_back_unchanged_is_not_written_again(tmp_path) -> None:
    store = SpillStore(tmp_path, "node", replaced_only=True)
    store.put(7, {"keys": np.arange(4)})
    store.evict(lambda k: True)
    store.get(7)  # the write may still be in flight: then this copy counts as unsaved and is written again
    store.evict(lambda k: True)
    store._writer.submit(lambda: None).result()  # the writer is idle
    path = tmp_path / "node_7.npz"
    written = path.stat().st_mtime_ns
    np.testing.assert_array_equal(store.get(7)["keys"], np.arange(4))  # read from its file
    store.evict(lambda k: True)
    store._writer.submit(lambda: None).result()
    assert path.stat().st_mtime_ns == written and 7 in store
    store.put(7, {"keys": np.arange(5)})  # replaced: written again
    store.evict(lambda k: True)
    store._writer.submit(lambda: None).result()
    np.testing.assert_array_equal(store.get(7)["keys"], np.arange(5))


def test_merging_cell_sets_equals_summing_their_union() -> None:
    rng = np.random.default_rng(3)
    a = _cell_sums(rng.integers(-50, 50, (4000, 2)), rng.random((4000, 7)).astype(np.float32))
    b = _cell_sums(rng.integers(-20, 90, (900, 2)), rng.random((900, 7)).astype(np.float32))
    union = _cell_sums(np.vstack([a[0], b[0]]), np.vstack([a[1], b[1]]))
    keys, sums = _merge_cells(*a, *b)
    np.testing.assert_array_equal(keys, union[0])
    np.testing.assert_allclose(sums, union[1], rtol=1e-6)
    empty = _cell_sums(np.zeros((0, 2), np.int64), np.zeros((0, 7), np.float32))
    np.testing.assert_array_equal(_merge_cells(*a, *empty)[0], a[0])
    np.testing.assert_array_equal(_merge_cells(*empty, *b)[0], b[0])


def test_tile_cell_keys_group_each_tile_and_sum_like_cell_sums() -> None:
    rng = np.random.default_rng(4)
    cells = rng.integers(-600, 600, (5000, 2))  # cells of 25 tiles of 256 px, negative ones included
    vals = rng.random((5000, 7)).astype(np.float32)
    keys, sums = _tile_cell_sums(cells, 256, vals)
    tile = keys >> _LOCAL_BITS
    assert np.all(np.diff(tile) >= 0)  # sorted tile first: a tile's cells are one slice
    ti, tj = (tile >> _LOCAL_BITS) - _TILE_OFFSET, (tile & _LOCAL_MASK) - _TILE_OFFSET
    local = keys & _LOCAL_MASK
    decoded = np.stack([ti * 256 + local // 256, tj * 256 + local % 256], 1)
    expect_cells, expect_sums = _cell_sums(cells, vals)
    order = np.lexsort((decoded[:, 1], decoded[:, 0]))
    np.testing.assert_array_equal(decoded[order], expect_cells)
    np.testing.assert_allclose(sums.T[order], expect_sums, rtol=1e-6)


def test_a_crop_without_the_static_layer_has_the_same_channels() -> None:
    bev = BevMap(BevConfig(), spill_dir=None)
    sweep, pts = known_cloud()
    bev.accumulate(sweep, pts, np.array([KEEP, STATIC, KEEP, KEEP, KEEP, KEEP], np.int8), np.eye(4),
                   Anchor(0, np.eye(4)), pts[:, 2])
    mosaic = bev.mosaic(planar_pose(0.0, 0.0, 0.3), N, RES)
    full, present = mosaic.layers(), mosaic.layers(static=False)
    assert present.static is None and full.static.max() > 0
    np.testing.assert_array_equal(present.maps, full.maps)
    np.testing.assert_array_equal(present.count, full.count)


def test_road_evidence_reads_the_camera_where_it_saw_the_cell_and_the_ground_share_elsewhere() -> None:
    bev = np.tile(UNOBSERVED[:, None, None], (1, 1, 4)).astype(np.float32)
    bev[0, 0] = [0.9, 0.5, 0.5 + 1e-7, 0.2]  # camera road, camera unseen, unseen after resampling, camera non-road
    bev[5, 0] = [0.1, 0.8, 0.3, 0.9]  # the lidar's ground share
    np.testing.assert_array_equal(road_evidence(bev), np.array([[0.9, 0.8, 0.3, 0.2]], np.float32))
