"""Sample builder: waits for the horizon, holds past and future trajectories, polylines match rasters."""

import numpy as np

from agent.perception.bev.map import BevConfig, BevMap
from agent.perception.trajectories import WorldPath
from agent.samples.builder import SampleBuilder, SamplesConfig, span_m
from agent.slam.pose_graph import Anchor
from agent.slam.poses import planar_pose
from replay.codec import decode, encode
from replay.schema import Sample, Sweep, from_unit_u8

STEP_NS = 100_000_000
CANVAS = 512
RES = 0.2


class ListSink:
    """Test double of the replay client: keeps what it is given."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []

    def put(self, sample: Sample) -> None:
        self.samples.append(sample)


def ground_sweep(x_ego: float) -> tuple[Sweep, np.ndarray]:
    """Ground points 20 m around the ego, one per 0.2 m cell; road where |y| < 4 m."""
    g = np.arange(-20.0, 20.0, 0.2) + 0.1
    X, Y = np.meshgrid(g, g)
    pts = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    road = (np.abs(pts[:, 1]) < 4.0).astype(np.float32)
    n = len(pts)
    return Sweep(0, pts, np.zeros(n), np.full(n, 0.05, np.float32), np.zeros(n, np.uint8),
                 np.full((n, 3), 80, np.uint8), road), pts


def drive(frames: int, parked: WorldPath | None = None):
    """Ego along +x at 1 m per frame; a car overtakes at y = +2 m (left of the ego); `parked` tracked too."""
    bev, sink = BevMap(BevConfig(), spill_dir=None), ListSink()
    builder = SampleBuilder(SamplesConfig(), "r1", sink)
    poses = [planar_pose(float(i), 0.0, 0.0) for i in range(frames)]
    stamps = np.arange(frames, dtype=np.int64) * STEP_NS
    car = WorldPath(3, "car", stamps, np.column_stack([2.0 * np.arange(frames) - 15.0, np.full(frames, 2.0)]),
                    np.zeros(frames))
    counts = []
    for i in range(frames):
        sweep, pts = ground_sweep(float(i))
        bev.accumulate(sweep, pts, np.zeros(len(pts), np.int8), poses[i], Anchor(0, poses[i]), pts[:, 2])
        def paths(t0, t1, i=i):
            ego = WorldPath(-1, "ego", stamps[: i + 1], np.stack(poses[: i + 1])[:, :2, 3], np.zeros(i + 1))
            k = car.stamps_ns <= stamps[i]
            return [ego, WorldPath(3, "car", car.stamps_ns[k], car.xy_m[k], car.heading_rad[k]),
                    *([] if parked is None else [parked])]
        builder.advance(i, int(stamps[i]), float(i), poses[i], bev, poses.__getitem__, paths)
        builder.flush()  # the samples this frame started are made on the builder's worker
        counts.append(len(sink.samples))
    builder.close()
    return builder, sink, counts


def test_finalisation_waits_for_the_horizon_and_holds_past_and_future() -> None:
    builder, sink, counts = drive(26)
    assert counts[19] == 0 and counts[20] == 1  # opened at 10 m, finalised after 10 m more
    assert builder.finalised == len(sink.samples) == 6
    s = sink.samples[0]
    assert s.stamp_ns == 10 * STEP_NS and s.present.shape == (9, CANVAS, CANVAS) and s.region == "run0/0_0"
    ego = next(t for t in s.trajectories if t.track_id == -1)
    car = next(t for t in s.trajectories if t.track_id == 3)
    assert ego.t_s.min() < 0 < ego.t_s.max() and car.t_s.min() < 0 < car.t_s.max()
    at_t0 = int(np.argmin(np.abs(ego.t_s)))
    np.testing.assert_allclose(ego.xy_m[at_t0], [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(ego.heading_rad, np.pi / 2, atol=1e-6)  # heading-up
    assert np.all(car.xy_m[:, 0] == -2.0)  # left of the ego
    # the future is unseen in the present crop and seen in the full one
    ahead = np.s_[CANVAS // 2 - 140:CANVAS // 2 - 110, CANVAS // 2 - 5:CANVAS // 2 + 5]  # 22-28 m ahead
    assert s.present_count[ahead].max() == 0 and s.full_count[ahead].min() > 0
    assert decode(encode(s), expect=Sample).trajectories[0].track_id == s.trajectories[0].track_id


def test_a_parked_cars_wandering_track_labels_nothing() -> None:
    rng = np.random.default_rng(0)
    stamps = np.arange(26, dtype=np.int64) * STEP_NS
    wander = np.array([12.0, -3.0]) + rng.uniform(-1.5, 1.5, (26, 2))  # boxes completed from whatever faces show
    parked = WorldPath(4, "car", stamps, wander, rng.uniform(-np.pi, np.pi, 26))
    _, sink, _ = drive(26, parked)
    ids = {t.track_id for s in sink.samples for t in s.trajectories}
    assert ids == {-1, 3}
    assert span_m(np.array([[0.0, 0.0], [3.0, 1.0], [1.0, 4.0]])) == 5.0 and span_m(np.zeros((0, 2))) == 0.0


def test_polylines_lie_on_the_road_raster() -> None:
    _, sink, _ = drive(26)
    s = sink.samples[-1]
    road = from_unit_u8(s.full[0])
    for t in s.trajectories:
        inside = np.all(np.abs(t.xy_m) < CANVAS * RES / 2, axis=1)
        col = np.floor(t.xy_m[inside, 0] / RES + CANVAS / 2).astype(int)
        row = np.floor(CANVAS / 2 - t.xy_m[inside, 1] / RES).astype(int)
        seen = s.full_count[row, col] > 0
        assert seen.any() and np.all(road[row[seen], col[seen]] > 0.5)
    off_road = road[CANVAS // 2, CANVAS // 2 + 30]  # 6 m right of the ego: observed, not road
    assert s.full_count[CANVAS // 2, CANVAS // 2 + 30] > 0 and off_road < 0.5


def test_ground_truth_lanes_are_cut_to_the_canvas_in_the_sample_frame() -> None:
    from agent.eval.gt_lanes import GroundTruthLanes
    from agent.sources.sim.network import Lane, RoadNetwork

    # one lane along network +x at y = 3; the world frame is the network turned by +90 degrees
    lane = Lane("e_0", "e", 0, False, np.array([[-500.0, 3.0], [500.0, 3.0]]), 3.2, 13.9, ("f_0",))
    far = Lane("g_0", "g", 0, False, np.array([[0.0, 400.0], [10.0, 400.0]]), 3.2, 13.9, ())
    net = RoadNetwork({"e_0": lane, "g_0": far}, {}, {}, (), (-500.0, 3.0, 500.0, 400.0))
    T_world_net = planar_pose(0.0, 0.0, np.pi / 2)
    # in the world the lane runs along +y at x = -3; a sample there heading +y sees it 3 m to the left
    (piece,) = GroundTruthLanes(net, T_world_net).crop(planar_pose(0.0, 10.0, np.pi / 2), 51.2)
    assert piece.lane_id == "e_0" and piece.successors == ("f_0",)
    np.testing.assert_allclose(piece.xy_m[:, 0], -3.0, atol=1e-4)
    np.testing.assert_allclose(piece.xy_m[[0, -1], 1], [-51.2, 51.2], atol=1e-3)  # clipped, in driving order
