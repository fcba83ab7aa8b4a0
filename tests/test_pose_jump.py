"""A pose that jumps splits the run: no loop closure, no sample, no BEV crop, no lane-map fusion and no
metric spans the jump."""

import json
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import shapely

from agent.config import AgentSection
from agent.eval.slam import ate_rmse
from agent.eval.version_maps import make_version_maps
from agent.lanes.config import LaneMapConfig, LanesSection
from agent.lanes.geojson import lanes_to_geojson
from agent.lanes.graph import Lanes
from agent.lanes.segments import SegmentedLaneMap
from agent.live.inference import LiveModel
from agent.mapping import Mapping
from agent.perception.bev.map import SUMS, BevMap
from agent.slam.continuity import ContinuityConfig, PoseLimits
from agent.slam.loop_closure import LoopResult
from agent.slam.poses import planar_pose
from replay.schema import Frame
from tests.synthetic_town import frames_along, make_town, straight
from tests.test_inference import job, make_inference, small_net, wait_for
from tests.test_lanes_map import FITTER, GRID, field_at, pose
from tests.test_odometry import ListSink, relative_to_first
from tests.test_version_maps import gt_file, result

FRAMES, JUMP_AT, JUMP_M = 80, 40, 60.0


class JumpingSource:
    """Wraps a drive down the synthetic street and sets the car down JUMP_M further on at frame JUMP_AT,
    as SUMO's teleport did to the simulated ego; yields frames like any source."""

    def __init__(self) -> None:
        drive = straight(8.0)

        def pose_at(t: float) -> np.ndarray:
            return planar_pose(JUMP_M, 0.0, 0.0) @ drive(t) if t > JUMP_AT * 0.1 + 1e-9 else drive(t)

        self.frames = relative_to_first(frames_along(make_town(seed=4), pose_at, FRAMES))

    def __iter__(self) -> Iterator[Frame]:
        yield from self.frames


def bev_points(bev: BevMap) -> float:
    """Points summed into the BEV map's tiles (kept returns and static-vehicle counts)."""
    counted = [SUMS.index("n"), SUMS.index("n_static")]
    return sum(float(bev.tiles.get(k)["sums"][counted].sum()) for k in bev.tiles.keys())


def test_limits_pass_driving_and_catch_a_jump() -> None:
    limits = PoseLimits(ContinuityConfig())
    drive = straight(8.0, yaw_rate=0.2)
    assert all(limits.check(int(i * 1e8), drive(i * 0.1)) is None for i in range(50))
    assert "moved" in limits.check(int(50 * 1e8), planar_pose(30.0, 0.0, 0.0) @ drive(5.0))


def test_a_pose_jump_splits_the_run(tmp_path) -> None:
    source = JumpingSource()
    cfg = AgentSection.model_validate({"pose_graph": {"loop_closure": {"enabled": False}}})
    sink = ListSink()
    mapping = Mapping(cfg, "r1", sink, tmp_path)
    for i, frame in enumerate(source):
        mapping.step(frame)
        if i == JUMP_AT - 1:
            assert bev_points(mapping.bev) > 10 * len(frame.sweep.points)  # the first segment's sweeps
            T_before = mapping.graph.world_pose(mapping.graph.anchors[-1])
        if i == JUMP_AT:
            # the BEV map holds the jump frame's sweep only: no crop after the jump sees the segment before it,
            # not even one around the last pose before the jump (where the odometry still places the car)
            assert bev_points(mapping.bev) <= len(frame.sweep.points)
            assert mapping.bev.crop_layers(T_before, 256, 0.2).count.sum() <= len(frame.sweep.points)
            assert mapping.bev.reanchor([0], mapping.graph.T_world_node) == 0  # a closure in segment 0 renders nothing
    # a closure between the first node and the last one (across the jump) is refused
    first, last = 0, mapping.graph.num_nodes - 1
    across = LoopResult(first, last, np.eye(4), 100, 0.9, True, "")
    assert mapping.graph.close_loops([across]) == {}
    summary = mapping.finish()
    est, gt = mapping.graph.world_poses(), np.stack([f.truth.T_world_base for f in source.frames])

    jump_ns = source.frames[JUMP_AT].stamp_ns
    assert summary.pose_jumps >= 1 and summary.jumps[0]["stamp_ns"] == jump_ns
    assert summary.jumps[0]["what"] in ("odometry", "registration", "truth")
    assert summary.segments == summary.pose_jumps + 1
    assert summary.loop_closures_refused_across_jumps == 1 and summary.loop_closures_accepted == 0
    # metrics per segment: each side aligned on its own, so the 60 m jump is not charged to every frame
    # (after it, kiss-icp's new map of one sweep slides along the synthetic street: the second segment is poor)
    assert len(summary.truth.ate_rmse_segments_m) == summary.segments
    assert summary.truth.ate_rmse_segments_m[0] < 0.5
    assert summary.truth.ate_rmse_m < ate_rmse(est, gt) / 2
    # samples on both sides, none whose past or future reaches over the jump
    assert sink.samples
    horizon_s = 10.0 / 8.0 + 0.2  # [agent.samples] past and future horizons at 8 m/s
    assert all(abs(s.stamp_ns - jump_ns) * 1e-9 > horizon_s for s in sink.samples)
    for s in sink.samples:
        ego = next(t for t in s.trajectories if t.track_id == -1)
        assert np.max(np.linalg.norm(np.diff(ego.xy_m, axis=0), axis=1)) < 5.0


NORTH = Lanes((np.array([[10.0, -200.0], [10.0, 200.0]]),), ((),))  # a northbound street at x = 10 m


def test_lane_fields_after_a_jump_never_fuse_into_the_segment_before() -> None:
    # after the jump the odometry still places the car where it was, but the lidar sees another street
    lane_map = SegmentedLaneMap(LaneMapConfig(), FITTER)
    T = pose(0.0, 0.0, 0.0)
    lane_map.accumulate(0, *field_at(T), T, anchor=0, T_world_anchor=np.eye(4), model_version="v1")
    lane_map.update()
    before = lane_map.lanes()
    versions = {k: t.version for k, t in lane_map.maps[0].field.tiles.items()}
    lane_map.accumulate(1, *field_at(T, NORTH), T, anchor=1, T_world_anchor=np.eye(4), model_version="v1")
    lane_map.update()
    after = lane_map.lanes()
    # segment 0's tiles took no field of segment 1, and its lanes are the same lanes
    assert {k: t.version for k, t in lane_map.maps[0].field.tiles.items()} == versions
    assert before and {lane.segment for lane in before} == {0}
    assert [(lane.id, lane.xy_m.tolist()) for lane in after if lane.segment == 0] == [
        (lane.id, lane.xy_m.tolist()) for lane in before]
    north = [lane for lane in after if lane.segment == 1]
    assert north and all(shapely.distance(shapely.points(lane.xy_m), shapely.LineString(NORTH.xy_m[0])).max() < 0.5
                         for lane in north)
    # ids stay unique, successors stay in their segment, and every feature says its segment
    segment = {lane.id: lane.segment for lane in after}
    assert len(segment) == len(after)
    assert all(segment[s] == lane.segment for lane in after for s in lane.successors)
    features = json.loads(lanes_to_geojson(after))["features"]
    assert [f["properties"]["segment"] for f in features] == [lane.segment for lane in after]


def test_the_live_inference_hands_each_field_its_segment() -> None:
    inference = make_inference(LiveModel(small_net(0), "", None), [])
    j = job(0)
    inference.offer(j)
    wait_for(lambda: inference.done == 1)
    maps = inference._lanes._map.maps
    versions = {k: t.version for k, t in maps[0].field.tiles.items()}
    inference.offer(replace(job(1), segment=1))  # the loop's Job carries mapping.continuity.segment
    wait_for(lambda: inference.done == 2)
    inference.close()
    assert sorted(maps) == [0, 1] and {k: t.version for k, t in maps[0].field.tiles.items()} == versions


def test_lane_maps_are_scored_per_segment_and_pooled(tmp_path) -> None:
    maps = make_version_maps(LanesSection(), GRID, gt_file(tmp_path))
    first = result("v1", 0.0, lane_field=True)
    maps.add(first)
    maps.add(replace(first, job=replace(result("v1", 60.0, lane_field=True).job, segment=1)))
    (entry,) = maps.close()
    assert entry["inferences"] == 2 and [s["segment"] for s in entry["segments"]] == [0, 1]
    for part in entry["segments"]:  # each segment in the area of its own crop
        assert part["area_m2"] == round(GRID.extent_m**2, 1) and part["geo_precision"] > 0.95
    assert entry["area_m2"] == round(2 * GRID.extent_m**2, 1) and entry["lanes"] == sum(
        s["lanes"] for s in entry["segments"])
