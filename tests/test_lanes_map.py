"""The global lane map: fusion of overlapping fields, stable ids, loop closures, GeoJSON."""

import json

import numpy as np
import pytest
import shapely

from agent.eval import synthetic
from agent.eval.apls import apls
from agent.eval.baselines import gt_field
from agent.eval.gt_lanes import GroundTruthLanes
from agent.eval.map_metrics import lanes_within, map_scores
from agent.lanes.config import LaneGraphConfig, LaneMapConfig
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.geojson import geojson_to_lanes, graph_lanes, lanes_to_geojson
from agent.lanes.graph import Lanes
from agent.lanes.lane_map import LaneMap
from agent.lanes.raster import Grid, T_world_grid
from agent.lanes.world_field import rotate_bins
from agent.slam.poses import planar_pose
from agent.sources.sim.network import Lane, RoadNetwork
from core.errors import ConfigError

GRID = Grid()
FITTER = LaneGraphFitter(LaneGraphConfig(), GRID)
ROAD = np.array([[-200.0, 3.0], [200.0, 3.0]])  # one eastbound lane along world y = 3 m


def pose(x: float, y: float, heading_rad: float) -> np.ndarray:
    """T_world_sample as samples and the inference carry it: the ego pose, x along the heading."""
    return planar_pose(x, y, heading_rad)


def field_at(T_world_sample: np.ndarray, world_lanes: Lanes | None = None):
    """The GT field of world lanes (default: ROAD) seen from a sample pose, heading up (docs/method.md §1)."""
    world_lanes = world_lanes or Lanes((ROAD,), ((),))
    inv = np.linalg.inv(T_world_grid(T_world_sample))
    local = tuple(p @ inv[:2, :2].T + inv[:2, 3] for p in world_lanes.xy_m)
    f = gt_field(Lanes(local, world_lanes.successors), GRID)
    return f.slp, f.dp, f.feasible


def lanes_near(lane_map: LaneMap, point: np.ndarray, radius_m: float = 1.0) -> int:
    return sum(shapely.distance(shapely.Point(point), shapely.LineString(lane.xy_m)) < radius_m
               for lane in lane_map.lanes())  # fmt: skip


def fused_map(*poses) -> LaneMap:
    lane_map = LaneMap(LaneMapConfig(), FITTER)
    for T in poses:
        lane_map.accumulate(*field_at(T), T, anchor=0, T_world_anchor=np.eye(4), model_version="v1")
    lane_map.update()
    return lane_map


def test_rotate_bins_turns_headings() -> None:
    dp = np.zeros(36)
    dp[3] = 1.0
    np.testing.assert_allclose(rotate_bins(dp, np.radians(20), axis=0)[5], 1.0)
    half = rotate_bins(dp, np.radians(15), axis=0)
    np.testing.assert_allclose(half[[4, 5]], [0.5, 0.5])


def test_two_overlapping_frames_give_one_lane_not_two() -> None:
    # two views of the road from 6 m apart, one driving east and one turned 30 deg
    lane_map = fused_map(pose(0.0, 0.0, 0.0), pose(6.0, 1.0, np.radians(30)))
    lanes = lane_map.lanes()
    assert lanes
    for lane in lanes:  # every lane lies on the road and runs east
        assert shapely.distance(shapely.points(lane.xy_m), shapely.LineString(ROAD)).max() < 0.5
        assert lane.xy_m[-1, 0] > lane.xy_m[0, 0]
        assert lane.model_version == "v1"
    for x in np.arange(-15.0, 20.0, 2.5) + 1.25:  # exactly one lane at every point of the overlap
        assert lanes_near(lane_map, np.array([x, 3.0])) == 1  # (x stays 1 m off the tile border at 0)
    xs = np.concatenate([lane.xy_m[:, 0] for lane in lanes])
    seen = Lanes((np.array([[xs.min(), 3.0], [xs.max(), 3.0]]),), ((),))  # the part of the road in view
    scores = map_scores(lane_map.as_lanes(), seen)
    assert scores.geo_precision > 0.97 and scores.geo_recall > 0.97  # piece ends double up at tile borders
    assert scores.topo_precision > 0.95 and scores.topo_recall > 0.95  # tile pieces are joined


def test_lane_ids_are_stable_across_updates() -> None:
    T = pose(0.0, 0.0, 0.0)
    lane_map = fused_map(T)
    ids = [lane.id for lane in lane_map.lanes()]
    assert lane_map.update() is False  # nothing new: no refit
    lane_map.accumulate(*field_at(T), T)  # the same view again: the fused field does not move
    assert lane_map.update() is False
    ahead = pose(8.0, 0.0, 0.0)  # 8 m further east: new ground ahead, the tiles there are refitted
    lane_map.accumulate(*field_at(ahead), ahead)
    assert lane_map.update() is True
    kept = [lane.id for lane in lane_map.lanes() if lane.id in ids]
    assert kept == ids  # every lane still there keeps its id; new ground gets new ones


def test_a_loop_closure_moves_lanes_and_keeps_their_ids() -> None:
    lane_map = fused_map(pose(0.0, 0.0, 0.0))
    before = {lane.id: lane.xy_m for lane in lane_map.lanes()}
    shift = np.eye(4)
    shift[1, 3] = 2.0  # the pose graph moves anchor 0 two metres north
    lane_map.reanchor({0: shift})
    assert lane_map.update() is True
    after = lane_map.lanes()
    moved = shapely.LineString(ROAD + [0.0, 2.0])
    assert all(shapely.distance(shapely.points(lane.xy_m), moved).max() < 0.5 for lane in after)
    kept = {lane.id for lane in after} & set(before)
    assert len(kept) >= len(before) - 1  # tile borders move too: at most one piece is new


def test_geojson_round_trip() -> None:
    lane_map = fused_map(pose(0.0, 0.0, 0.0))
    text = lanes_to_geojson(lane_map.lanes())
    doc = json.loads(text)
    assert doc["type"] == "FeatureCollection"
    props = doc["features"][0]["properties"]
    assert set(props) == {"id", "successors", "nll_per_m", "model_version", "segment"}
    back = geojson_to_lanes(text)
    assert back.successors == lane_map.as_lanes().successors
    np.testing.assert_allclose(back.xy_m[0], lane_map.lanes()[0].xy_m, atol=1e-3)


def test_tiles_larger_than_half_a_field_are_refused() -> None:
    with pytest.raises(ConfigError, match="tile_m"):
        LaneMap(LaneMapConfig(tile_m=30.0), FITTER)


def test_fusion_weighs_observation_and_recency() -> None:
    cfg = LaneMapConfig(half_life_updates=1.0, unobserved_weight=0.25)  # old evidence halves per update
    lane_map = LaneMap(cfg, FITTER)
    n = GRID.size_px
    dp = np.full((36, n, n), 1 / 36, np.float32)
    ones, zeros = np.ones((n, n), np.float32), np.zeros((n, n), np.float32)
    observed = np.zeros((n, n), bool)
    observed[:, n // 2 :] = True  # the east half was seen, the west half predicted
    T = pose(0.0, 0.0, np.pi / 2)  # heading north: the sample frame is the world frame
    lane_map.accumulate(ones, dp, ones > 0, T, observed=observed)
    lane_map.accumulate(zeros, dp, ones > 0, T, observed=observed)
    slp, _, _, weight = lane_map.field.fused(np.array([-25.6, 25.6]), n)
    # SLP = (0.5 w * 1 + w * 0) / (0.5 w + w) = 1/3 for any cell weight w
    np.testing.assert_allclose(slp[10:-10, 10:-10], 1 / 3, atol=1e-5)
    np.testing.assert_allclose(weight[100, [60, 200]], [1.5 * 0.25, 1.5], atol=1e-5)


def test_a_local_graph_goes_to_world_geojson() -> None:
    T = pose(10.0, 0.0, 0.0)  # heading east
    graph = FITTER.fit(*field_at(T))
    lanes = geojson_to_lanes(lanes_to_geojson(graph_lanes(graph, T, "v7")))
    assert len(lanes.xy_m) == len(graph.edges) == 1
    assert shapely.distance(shapely.points(lanes.xy_m[0]), shapely.LineString(ROAD)).max() < 0.5
    assert lanes.xy_m[0][-1, 0] > lanes.xy_m[0][0, 0]  # still eastbound in the world


def test_a_drive_of_heading_up_crops_fuses_onto_the_world_lanes() -> None:
    # samples carry the ego pose (x ahead) while their crops are heading up (y ahead); a map that fuses them
    # as if the pose were the crop's axes is 90 deg off and scores next to nothing on a sim drive
    town = synthetic.four_way()
    R, t = np.array([[np.cos(0.35), -np.sin(0.35)], [np.sin(0.35), np.cos(0.35)]]), np.array([300.0, -120.0])
    world = Lanes(tuple(p @ R.T + t for p in town.xy_m), town.successors)
    gt = GroundTruthLanes(_network(world), np.eye(4))  # the simulator's crops of its lanes, as samples get them
    lane_map = LaneMap(LaneMapConfig(), FITTER)
    # eastbound through the junction, then north; the frames stay inside the town's 40 m reach (its lanes end there)
    poses = [pose(*(R @ [x, -1.6] + t), 0.35) for x in (-12.0, 0.0, 12.0)]
    poses += [pose(*(R @ [1.6, y] + t), 0.35 + np.pi / 2) for y in (6.0, 14.0)]
    for T in poses:
        local = Lanes(tuple(p.xy_m.astype(np.float64) for p in gt.crop(T, GRID.extent_m / 2)), ())
        f = gt_field(local, GRID)
        lane_map.accumulate(f.slp, f.dp, f.feasible, T)
    lane_map.update()
    h = GRID.extent_m / 2 - 2.0  # the fused windows end inside each frame's border strip
    area = shapely.union_all([frame(T, h) for T in poses])
    pred, truth = lanes_within(lane_map.as_lanes(), area), lanes_within(world, area)
    scores = map_scores(pred, truth)
    assert scores.geo_precision > 0.9 and scores.geo_recall > 0.9
    # edges meeting at a junction's split and merge nodes are linked whatever their end headings
    assert scores.topo_f1 > 0.85 and apls(pred, truth).apls > 0.85


def frame(T_world_sample: np.ndarray, half_m: float) -> shapely.Polygon:
    """The square of half side `half_m` of a sample's heading-up frame, in the world."""
    T = T_world_grid(T_world_sample)
    return shapely.Polygon(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half_m @ T[:2, :2].T + T[:2, 3])


def _network(lanes: Lanes) -> RoadNetwork:
    """World lanes as a drivable network record (what `RoadNetwork.load` reads from SUMO)."""
    records = {
        str(i): Lane(str(i), str(i), 0, False, xy, 3.2, 13.9, tuple(str(s) for s in lanes.successors[i]))
        for i, xy in enumerate(lanes.xy_m)
    }
    pts = np.concatenate(lanes.xy_m)
    return RoadNetwork(records, {}, {}, (), (*pts.min(axis=0), *pts.max(axis=0)))
