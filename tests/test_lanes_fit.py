"""The maximum-likelihood lane graph on synthetic and ground-truth-derived fields (docs/method.md §9)."""

import numpy as np
import pytest
import shapely

from agent.eval import synthetic
from agent.eval.baselines import gt_field
from agent.eval.field_metrics import graph_scores
from agent.lanes.config import LaneGraphConfig, PixelParams
from agent.lanes.entries import find_border_points
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import Lanes
from agent.lanes.paths import cubic
from agent.lanes.raster import Grid, metric_to_pixel, pixel_to_metric
from agent.lanes.ridge import snap_to_ridge
from agent.lanes.support import unsupported_m

GRID = Grid()
CFG = LaneGraphConfig()
FITTER = LaneGraphFitter(CFG, GRID)


def one_way(*polylines: np.ndarray) -> Lanes:
    return Lanes(tuple(polylines), tuple(() for _ in polylines))


def max_deviation_m(xy: np.ndarray, truth: np.ndarray) -> float:
    return float(shapely.distance(shapely.points(xy), shapely.LineString(truth)).max())


def test_entries_and_exits_of_a_two_way_road() -> None:
    f = gt_field(synthetic.straight(), GRID)
    border = find_border_points(np.where(f.feasible, f.slp, 0), f.dp, CFG, PixelParams.of(CFG, GRID))
    # eastbound lane at y = -1.6 m enters on the left, westbound at y = +1.6 m enters on the right
    want_entries = metric_to_pixel(np.array([[-25.5, -1.6], [25.5, 1.6]]), GRID)
    want_exits = metric_to_pixel(np.array([[25.5, -1.6], [-25.5, 1.6]]), GRID)
    for got, want in ((border.entries_rc, want_entries), (border.exits_rc, want_exits)):
        assert len(got) == 2
        got = got[np.argsort(got[:, 1])]
        want = want[np.argsort(want[:, 1])]
        np.testing.assert_allclose(got[:, 0], want[:, 0], atol=2.0)  # along the border: one search cell
        np.testing.assert_allclose(got[:, 1], want[:, 1], atol=4.0)  # across it: inside the 0.8 m strip


def test_a_border_point_can_be_both_entry_and_exit() -> None:
    east = np.array([[-40.0, 0.0], [40.0, 0.0]])
    f = gt_field(Lanes((east, east[::-1]), ((), ())), GRID)  # one line driven both ways
    border = find_border_points(np.where(f.feasible, f.slp, 0), f.dp, CFG, PixelParams.of(CFG, GRID))
    assert len(border.entries_rc) == 2 and len(border.exits_rc) == 2
    np.testing.assert_allclose(np.sort(border.entries_rc[:, 1]), np.sort(border.exits_rc[:, 1]))


def test_a_known_curve_is_recovered_within_half_a_metre() -> None:
    truth = cubic(
        np.array([[-12.0, -40.0], [20.0, -10.0], [18.0, 10.0], [-8.0, 40.0]]), np.linspace(0, 1, 200)
    )
    graph = FITTER.fit(*_arrays(gt_field(one_way(truth), GRID)))
    assert len(graph.paths) == 1
    assert max_deviation_m(graph.paths[0].xy_m, truth) < 0.5


def test_the_fit_is_seeded_and_exact() -> None:
    f = gt_field(synthetic.t_junction(), GRID)
    a, b = FITTER.fit(*_arrays(f)), LaneGraphFitter(CFG, GRID).fit(*_arrays(f))
    assert [p.nll for p in a.paths] == [p.nll for p in b.paths]
    assert all(np.array_equal(p.xy_m, q.xy_m) for p, q in zip(a.paths, b.paths, strict=True))


def test_u_turns_between_neighbouring_lanes_are_removed() -> None:
    # a hairpin: in along y = 0 from the left border, back out along y = 14 m (ends 14 m apart)
    road = cubic(np.array([[-40.0, 0.0], [0.0, 0.0], [0.0, 14.0], [-40.0, 14.0]]), np.linspace(0, 1, 300))
    f = gt_field(one_way(road), GRID)
    assert FITTER.fit(*_arrays(f)).paths == ()
    keep_u_turns = LaneGraphFitter(CFG.model_copy(update={"u_turn_angle_deg": 180.0}), GRID)
    (path,) = keep_u_turns.fit(*_arrays(f)).paths
    assert path.xy_m[0, 0] < -25 and path.xy_m[-1, 0] < -25  # in and out through the left border


def test_connections_are_rejected_by_nll_per_metre() -> None:
    f = gt_field(synthetic.straight(), GRID)
    scale = np.where(np.arange(256)[:, None] < 128, 0.1, 0.2)  # westbound (top) lane weaker than eastbound
    weak = ((f.slp * scale).astype(np.float32), f.dp, f.feasible)
    paths = LaneGraphFitter(CFG.model_copy(update={"max_nll_per_m": 10.0}), GRID).fit(*weak).paths
    east, west = sorted(paths, key=lambda p: p.xy_m[0, 0])  # eastbound starts on the left
    tau = CFG.model_copy(update={"max_nll_per_m": 1.5})  # between the two lanes' S-bar, whatever the default
    assert east.nll_per_m < tau.max_nll_per_m < west.nll_per_m
    assert [p.nll_per_m for p in LaneGraphFitter(tau, GRID).fit(*weak).paths] == [east.nll_per_m]  # S-bar <= tau_m
    strict = LaneGraphFitter(CFG.model_copy(update={"max_nll_per_m": east.nll_per_m - 1e-6}), GRID)
    assert strict.fit(*weak).paths == ()


def test_splits_and_merges_form_a_directed_graph() -> None:
    graph = FITTER.fit(*_arrays(gt_field(synthetic.t_junction(), GRID)))
    kinds = [n.kind for n in graph.nodes]
    assert kinds.count("entry") == 3 and kinds.count("exit") == 3
    assert kinds.count("split") == 3 and kinds.count("merge") == 3  # per arm: 1 in -> 2 ways, 2 ways -> 1 out
    succ = graph.successors()
    for e in graph.edges:  # every edge continues unless it ends at an exit, and edges join end to start
        end = graph.nodes[e.dst]
        assert (end.kind == "exit") == (succ[e.id] == ())
        for s in succ[e.id]:
            np.testing.assert_allclose(graph.edges[s].xy_m[0], e.xy_m[-1])
    assert all(e.length_m > 0 and np.isfinite(e.nll_per_m) for e in graph.edges)


@pytest.mark.parametrize("scene", sorted(synthetic.SCENES))
def test_gt_fields_meet_the_acceptance_bar(scene: str) -> None:
    lanes = synthetic.SCENES[scene]()
    f = gt_field(lanes, GRID)
    got = graph_scores(FITTER.fit(*_arrays(f)).edge_polylines_m(), lanes.xy_m, f.feasible, GRID)
    ceiling = graph_scores(lanes.xy_m, lanes.xy_m, f.feasible, GRID)  # the GT itself, drawn as a prediction
    # IoU >= 0.8 and F1 >= 0.85 (the acceptance bar), or near the protocol's own ceiling on diagonal roads
    assert got.iou >= min(0.8, 0.97 * ceiling.iou)
    assert got.f1 >= min(0.85, 0.97 * ceiling.f1)


def _arrays(f):
    return f.slp, f.dp, f.feasible


def test_the_fast_profile_keeps_the_method() -> None:
    # 128 px at 0.4 m/px: every pixel constant comes from metres, and edges are scored at 256 px
    fast = Grid(size_px=128, resolution_m=0.4)
    px = PixelParams.of(CFG, fast)
    assert (px.search_factor, px.strip_px, px.nms_half_px) == (1, 2, 6)
    assert px.pair_distance_px == pytest.approx(24.0) and px.sigma_px == pytest.approx(38.4)
    lanes = synthetic.four_way()
    f = gt_field(lanes, fast)
    graph = LaneGraphFitter(CFG, fast).fit(*_arrays(f))
    assert len(graph.paths) == 12
    full = gt_field(lanes, GRID)
    assert graph_scores(graph.edge_polylines_m(), lanes.xy_m, full.feasible, GRID).iou > 0.8


def test_a_heading_the_dp_does_not_support_is_measured_in_metres() -> None:
    n = GRID.size_px
    dp = np.zeros((36, n, n), np.float32)
    dp[0] = 1.0  # everything flows east (bin 0: 0-10 deg)
    dp[18, :, 100:110] = 1.0  # ... except columns 100-109, which flow west
    dp[0, :, 100:110] = 0.0
    east = np.stack([np.full(256, 128.0), np.arange(256.0)], axis=1)  # row 128, cols 0..255, eastbound
    got = unsupported_m(np.stack([east, east[::-1]]), dp, 1, GRID.resolution_m)
    # eastbound: the 10 westward columns less their outer ones, which see an eastward neighbour:
    # 8 cells (1.6 m); westbound: segments start at cols 255..111 before the westward columns (and
    # their neighbours 110 and 99) support it: 145 cells
    assert got[0] == pytest.approx(8 * GRID.resolution_m)
    assert got[1] == pytest.approx(145 * GRID.resolution_m)


def test_spurious_turns_of_a_multi_lane_junction_are_rejected() -> None:
    # 2 lanes per direction: left turns only from the inner lane, right turns only from the outer
    # one; an outer-lane left turn can still ride lane lines at a low S-bar, switching at crossings
    lanes = synthetic.four_way(lanes_per_dir=2)
    f = gt_field(lanes, GRID)
    lenient = LaneGraphFitter(CFG.model_copy(update={"max_unsupported_m": 1e3}), GRID).fit(*_arrays(f))
    spurious = [p for p in lenient.paths if _deviation_from_gt(p.xy_m, lanes) > 1.0]
    assert len(spurious) == 8 and all(p.nll_per_m < CFG.max_nll_per_m for p in spurious)
    paths = FITTER.fit(*_arrays(f)).paths
    assert len(paths) == 16  # 8 straight lanes, 4 left and 4 right turns
    assert all(_deviation_from_gt(p.xy_m, lanes) < 0.8 for p in paths)  # a quarter of a lane


def _deviation_from_gt(xy: np.ndarray, lanes: Lanes) -> float:
    """Max distance (m) of a path from the nearest GT chain: incoming lane, connection, outgoing lane."""
    chains = []
    for i, succ in enumerate(lanes.successors):
        for j in succ:
            for k in lanes.successors[j] or (None,):
                parts = [lanes.xy_m[i], lanes.xy_m[j]] + ([lanes.xy_m[k]] if k is not None else [])
                chains.append(np.vstack(parts))
    chains = chains or list(lanes.xy_m)
    return min(max_deviation_m(xy, chain) for chain in chains)


def test_a_flat_dp_leaves_no_border_points_to_pair() -> None:
    # a uniform DP passes the direction test on every strip cell (half the mass, 0.5 > 0.4), so
    # the method's rule finds entries and exits all along a road; none has direction support, so
    # none is paired (thousands of hopeless pairs made each field slow to fit)
    road = gt_field(synthetic.four_way(), GRID).feasible
    n = GRID.size_px
    slp, dp = np.full((n, n), 0.5, np.float32), np.full((36, n, n), 1 / 36, np.float32)
    border = find_border_points(np.where(road, slp, 0), dp, CFG, PixelParams.of(CFG, GRID))
    assert len(border.entries_rc) >= 8 and len(border.exits_rc) >= 8
    supported = FITTER._supported(border, dp)
    assert supported.entries_rc.shape == supported.exits_rc.shape == (0, 2)
    f = gt_field(synthetic.four_way(), GRID)  # the GT field's border points all have support
    border = find_border_points(np.where(f.feasible, f.slp, 0), f.dp, CFG, PixelParams.of(CFG, GRID))
    supported = FITTER._supported(border, f.dp)
    np.testing.assert_array_equal(supported.entries_rc, border.entries_rc)
    np.testing.assert_array_equal(supported.exits_rc, border.exits_rc)
    assert FITTER.fit(slp, dp, road).paths == ()


def test_a_path_beside_its_lane_moves_onto_it_and_a_crossing_lane_does_not_pull() -> None:
    east = np.array([[-40.0, 0.1], [40.0, 0.1]])  # on cell centres (row 127), so the ridge is exact
    north = np.array([[6.1, -40.0], [6.1, 40.0]])  # crosses it at x = 6.1 m
    f = gt_field(one_way(east, north), GRID)
    x = np.arange(-20.0, 20.01, 0.5)
    beside = metric_to_pixel(np.stack([x, np.full_like(x, 0.6)], axis=1), GRID)  # 0.5 m to the left
    kw = {"half_width_px": 3.0, "smooth_px": 10.0, "half_bins": 1}
    (once,) = snap_to_ridge([beside], np.where(f.feasible, f.slp, 0), f.dp, iterations=1, **kw)
    (moved,) = snap_to_ridge([beside], np.where(f.feasible, f.slp, 0), f.dp, iterations=5, **kw)
    once, moved = pixel_to_metric(once, GRID), pixel_to_metric(moved, GRID)
    assert np.abs(once[:, 1] - 0.1).max() == pytest.approx(0.295, abs=0.01)  # a window off the ridge sees it lopsided
    assert np.abs(moved[:, 1] - 0.1).max() < 0.06
    assert np.abs(moved[:, 0] - x).max() < 0.03  # vertices move across the path only


def test_turns_through_a_junction_lie_on_their_lanes() -> None:
    # one Bezier from border to border cannot bend twice: a turn lies up to 0.7 m off its lanes on
    # both arms; moved onto the SLP ridge every path lies within a quarter of a lane of the GT
    lanes = synthetic.four_way()
    f = gt_field(lanes, GRID)
    bezier = LaneGraphFitter(CFG.model_copy(update={"ridge_iterations": 0}), GRID).fit(*_arrays(f))
    assert max(_deviation_from_gt(p.xy_m, lanes) for p in bezier.paths) > 0.6
    graph = FITTER.fit(*_arrays(f))
    assert len(graph.paths) == 12
    assert max(_deviation_from_gt(p.xy_m, lanes) for p in graph.paths) < 0.35
    assert graph_scores(graph.edge_polylines_m(), lanes.xy_m, f.feasible, GRID).iou > 0.97


def _smoothstep(y: np.ndarray, start_m: float, length_m: float) -> np.ndarray:
    s = np.clip((y - start_m) / length_m, 0, 1)
    return 3 * s**2 - 2 * s**3


def test_a_lane_that_jogs_before_its_turn_is_re_traced() -> None:
    # northbound, 3.2 m to the left over 8 m (a sim turn lane opening), then a left turn of radius 8 m:
    # no one Bezier follows both bends, so its heading goes unsupported; the trace follows the lane
    y = np.arange(-30.0, 2.0, 0.25)
    approach = np.stack([-1.6 - 3.2 * _smoothstep(y, -12.0, 8.0), y], axis=1)
    phi = np.linspace(0, np.pi / 2, 60)
    arc = np.stack([-12.8 + 8.0 * np.cos(phi), 2.0 + 8.0 * np.sin(phi)], axis=1)
    leave = np.stack([np.arange(-12.8, -30.0, -0.25), np.full(69, 10.0)], axis=1)
    lane = np.vstack([approach, arc, leave])
    f = gt_field(one_way(lane), GRID, drivable=np.ones((GRID.size_px,) * 2, bool))
    untraced = LaneGraphFitter(CFG.model_copy(update={"trace_half_width_m": 0.0}), GRID).fit(*_arrays(f))
    assert untraced.paths == ()
    (path,) = FITTER.fit(*_arrays(f)).paths
    assert max_deviation_m(path.xy_m, lane) < 0.3
    assert path.nll_per_m < CFG.max_nll_per_m


def test_a_lane_forking_into_a_turn_lane_keeps_both_ways() -> None:
    # one entry, two exits a lane apart: the fork is a split, not a lane change (fan_out_m < 3.2 m)
    y = np.arange(-30.0, 30.01, 0.5)
    through = np.stack([np.full_like(y, -1.6), y], axis=1)
    fork = np.stack([-1.6 - 3.2 * _smoothstep(y, 5.0, 8.0), y], axis=1)
    f = gt_field(one_way(through, fork), GRID)
    graph = FITTER.fit(*_arrays(f))
    assert len(graph.paths) == 2
    assert sorted(n.kind for n in graph.nodes) == ["entry", "exit", "exit", "split"]
    for p in graph.paths:
        assert min(max_deviation_m(p.xy_m, lane) for lane in (through, fork)) < 0.35
    strict = LaneGraphFitter(CFG.model_copy(update={"fan_out_m": 4.0}), GRID).fit(*_arrays(f))
    assert len(strict.paths) == 1
