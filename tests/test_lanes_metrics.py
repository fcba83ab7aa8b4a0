"""Field, raster and map metrics against hand-computed cases (docs/method.md §6, 10; UrbanLaneGraph GEO/TOPO)."""

import numpy as np
import pytest

from agent.eval.apls import apls
from agent.eval.field_metrics import directional_accuracy, graph_scores, nll_dp, nll_slp, raster_scores
from agent.eval.map_metrics import map_scores
from agent.lanes.graph import Lanes
from agent.lanes.raster import Grid

GRID = Grid()


def test_raster_scores_by_hand() -> None:
    p = np.zeros((4, 4), bool)
    g = np.zeros((4, 4), bool)
    d = np.zeros((4, 4), bool)
    p[0, :3] = True  # 3 predicted cells
    g[0, 1:] = True  # 3 GT cells, 2 shared
    d[:2, :] = True  # D: the top two rows (8 cells): TP 2, FP 1, FN 1, TN 4
    s = raster_scores(p, g, d)
    assert s.iou == pytest.approx(2 / 4)
    assert s.f1 == pytest.approx(2 * 2 / (2 * 2 + 1 + 1))
    assert s.f1_paper == pytest.approx(2 * 6 / (2 * 6 + 1 + 1))  # the reference's TN-as-TP quirk


def test_paper_f1_rewards_predicting_nothing_and_standard_f1_does_not() -> None:
    p = np.zeros((8, 8), bool)
    g = np.zeros((8, 8), bool)
    g[3, :2] = True  # a little GT inside a large drivable area, nothing predicted
    d = np.ones((8, 8), bool)
    s = raster_scores(p, g, d)
    assert s.f1 == 0.0 and s.iou == 0.0
    assert s.f1_paper == pytest.approx(2 * 62 / (2 * 62 + 2))
    empty = raster_scores(p, np.zeros_like(g), d)
    assert np.isnan(empty.iou) and np.isnan(empty.f1) and empty.f1_paper == 1.0


def test_rasters_must_be_two_dimensional() -> None:
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        raster_scores(np.zeros((1, 4, 4), bool), np.zeros((1, 4, 4), bool), np.zeros((1, 4, 4), bool))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        graph_scores([], [], np.ones((1, 256, 256), bool), GRID)


def test_graph_scores_of_a_perfect_axis_aligned_prediction() -> None:
    lane = [np.array([[-30.0, 0.1], [30.0, 0.1]])]  # on cell centres (row 127)
    s = graph_scores(lane, lane, np.ones((256, 256), bool), GRID)
    assert (s.iou, s.f1, s.f1_paper) == (1.0, 1.0, 1.0)  # opencv's 7 px line covers 9 rows, as G does


def test_the_protocol_caps_a_perfect_diagonal_prediction() -> None:
    # G's 3x3 dilations grow a diagonal line by sqrt(2) more than P's round 7 px pen (docs/method.md §10):
    # the GT drawn as the prediction scores IoU 0.76 at 45 deg; no fit can beat the protocol there
    lane = [np.array([[-20.1, -20.1], [20.1, 20.1]])]
    s = graph_scores(lane, lane, np.ones((256, 256), bool), GRID)
    assert s.iou == pytest.approx(0.7616, abs=1e-4) and s.f1 == pytest.approx(0.8647, abs=1e-4)


def test_nll_slp_by_hand() -> None:
    grid = Grid(size_px=2)
    y = np.array([[0.9, 0.2], [0.5, 0.5]], np.float32)
    g = np.array([[1, 0], [0, 1]], np.uint8)
    d = np.array([[1, 1], [0, 0]], bool)
    total = -(np.log(0.9) + np.log(0.8) + np.log(0.5) + np.log(0.5))
    per_obs, per_cell = nll_slp(y, g, d, grid)
    assert per_obs == pytest.approx(total / 2, rel=1e-6)  # over N_obs = 2
    assert per_cell == pytest.approx(total / 4, rel=1e-6)  # NLL_SLP*, over all cells


def test_nll_dp_by_hand() -> None:
    w = np.zeros((4, 1, 2), np.float32)
    w[0, 0, 0] = 1.0
    w[[1, 2], 0, 1] = 0.5
    pred = np.full((4, 1, 2), 0.25, np.float32)
    pred[:, 0, 1] = [0.1, 0.6, 0.2, 0.1]
    mask = np.array([[True, True]])
    want = (-np.log(0.25) + -(0.5 * np.log(0.6) + 0.5 * np.log(0.2))) / 2
    assert nll_dp(pred, w, mask) == pytest.approx(want, rel=1e-6)
    assert np.isnan(nll_dp(pred, w, np.zeros_like(mask)))


def test_directional_accuracy_needs_every_gt_mode() -> None:
    east = np.array([[-30.0, 0.1], [30.0, 0.1]])  # heading 0: bin b = 0, window 32..35, 0..4
    dp = np.zeros((36, 256, 256), np.float32)
    dp[0] = 1.0
    assert directional_accuracy(dp, [east], GRID) == 1.0
    assert directional_accuracy(dp, [east[::-1]], GRID) == 0.0
    both = directional_accuracy(dp, [east, east[::-1]], GRID)
    assert both < 0.01  # the second mode is missed (a few end cells carry only the first)
    dp[0], dp[18] = 0.5, 0.5
    assert directional_accuracy(dp, [east, east[::-1]], GRID) == 1.0
    uniform = np.full((36, 256, 256), 1 / 36, np.float32)  # 9/36 is not above the 0.25 threshold
    assert directional_accuracy(uniform, [east], GRID) == 0.0


def _lanes(*polys, successors=None) -> Lanes:
    return Lanes(tuple(np.asarray(p, float) for p in polys), successors or tuple(() for _ in polys))


def test_geo_and_topo_of_identical_and_shifted_maps() -> None:
    gt = _lanes([[0, 0], [40, 0]], [[40, 0], [80, 0]], successors=((1,), ()))
    s = map_scores(gt, gt)
    assert (s.geo_precision, s.geo_recall, s.topo_precision, s.topo_recall) == (1.0, 1.0, 1.0, 1.0)
    near = _lanes([[0, 1.0], [40, 1.0]], [[40, 1.0], [80, 1.0]], successors=((1,), ()))
    assert map_scores(near, gt).geo_f1 == 1.0  # 1 m off: inside the 1.6 m radius
    far = _lanes([[0, 2.0], [80, 2.0]])
    assert map_scores(far, gt).geo_f1 == 0.0


def test_geo_needs_the_driving_direction() -> None:
    gt = _lanes([[0, 0], [40, 0]])
    assert map_scores(_lanes([[40, 0], [0, 0]]), gt).geo_f1 == 0.0


def test_half_a_lane_has_full_precision_half_recall() -> None:
    gt = _lanes([[0, 0], [40, 0]])
    s = map_scores(_lanes([[0, 0], [20, 0]]), gt)
    assert s.geo_precision == 1.0
    assert s.geo_recall == pytest.approx(51 / 101)  # 0.4 m samples: 51 of 101 points


def test_topo_sees_a_missing_connection() -> None:
    gt = _lanes([[0, 0], [40, 0]], [[40, 0], [80, 0]], successors=((1,), ()))
    broken = _lanes([[0, 0], [40, 0]], [[40, 0], [80, 0]])  # same geometry, not linked
    s = map_scores(broken, gt)
    assert s.geo_f1 == 1.0
    assert s.topo_recall < 0.9 and s.topo_precision == pytest.approx(1.0)


def test_apls_by_hand() -> None:
    # 0.4 m points, control points every 4 m: lane 0 has 11 (x = 0, 4, .., 40), lane 1 has 10
    # (x = 43.6, .., 79.6); every one of the 21 * 20 / 2 = 210 forward pairs is within 80 m
    gt = _lanes([[0, 0], [40, 0]], [[40, 0], [80, 0]], successors=((1,), ()))
    same = apls(gt, gt)
    assert (same.apls, same.gt_pairs, same.pred_pairs) == (1.0, 210, 210)
    broken = apls(_lanes([[0, 0], [40, 0]], [[40, 0], [80, 0]]), gt)  # no link: 11 * 10 pairs lost
    assert broken.gt_to_pred == pytest.approx(1 - 110 / 210) and broken.pred_to_gt == 1.0
    assert broken.apls == pytest.approx(2 * (100 / 210) / (100 / 210 + 1))
    assert apls(_lanes([[80, 0], [0, 0]]), gt).apls == 0.0  # the wrong way: no heading matches
    empty = apls(_lanes(), gt)
    assert empty.apls == 0.0 and empty.pred_pairs == 0
