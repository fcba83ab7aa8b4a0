"""APLS of a directed lane graph against ground-truth lanes (docs/method.md §10, Graph metrics).

After SpaceNet's APLS (Van Etten et al. 2018), as UrbanLaneGraph reports it: both graphs become
point graphs (map_metrics.point_graph, 0.4 m interpolation, edges along lanes and from lane ends
to their successors' starts); every `control_every`-th point (4 m) is a control point. For each
ordered pair (a, b) of the truth's control points with b reachable from a within `reach_m` of
travel, L = d(a, b) in the truth; a and b snap to the nearest proposal point within `radius_m`
with a heading within `max_heading_deg`, and L' = d(a', b') in the proposal, following the
driving direction. The pair costs min(1, |L - L'| / L), or 1 if either end finds no point or b'
is unreachable from a'. One half is 1 - the mean cost; APLS is the harmonic mean of the half with
the GT as truth and the half with the prediction as truth. Ours: directed travel, the heading
test, and pairs limited to `reach_m` (TOPO's 80 m), which keeps the sum local and linear in the
map's size; SpaceNet takes all pairs of an undirected road graph.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from agent.eval.map_metrics import (
    MATCH_HEADING_DEG,
    MATCH_RADIUS_M,
    POINT_STEP_M,
    TOPO_REACH_M,
    PointGraph,
    point_graph,
)
from agent.lanes.graph import Lanes

log = logging.getLogger(__name__)

_MIN_EDGE_M = 1e-6  # csgraph drops explicit zeros: coincident points (a lane end and its successor) stay linked


@dataclass(frozen=True, slots=True)
class AplsScores:
    """APLS and its two halves; NaN where a graph has no control point pair."""

    apls: float
    gt_to_pred: float  # GT control pairs, paths looked up in the prediction
    pred_to_gt: float  # prediction's pairs, looked up in the GT
    gt_pairs: int
    pred_pairs: int


def apls(
    pred: Lanes,
    gt: Lanes,
    *,
    step_m: float = POINT_STEP_M,
    control_every: int = 10,
    radius_m: float = MATCH_RADIUS_M,
    reach_m: float = TOPO_REACH_M,
    max_heading_deg: float = MATCH_HEADING_DEG,
) -> AplsScores:
    """APLS of `pred` against `gt`, both in one metric frame (see the module docstring)."""
    p, g = point_graph(pred, step_m), point_graph(gt, step_m)
    kw = {"control_every": control_every, "radius_m": radius_m, "reach_m": reach_m,
          "max_angle_rad": np.radians(max_heading_deg)}  # fmt: skip
    a, na = _half(g, p, **kw)
    b, nb = _half(p, g, **kw)
    if np.isnan(a) != np.isnan(b):  # one graph has no pair at all: it explains none of the other's
        a, b = np.nan_to_num(a), np.nan_to_num(b)
    both = 2 * a * b / (a + b) if a + b > 0 else (0.0 if np.isfinite(a + b) else float("nan"))
    return AplsScores(float(both), a, b, na, nb)


def _distances(pg: PointGraph, sources: np.ndarray, limit_m: float) -> np.ndarray:
    """(S, K) travel distances (m) from `sources` along the directed point graph; inf beyond `limit_m`."""
    k = len(pg.xy_m)
    edges = np.array([(a, b, max(d, _MIN_EDGE_M)) for a, b, d in pg.graph.edges(data="length")]).reshape(-1, 3)
    m = csr_matrix((edges[:, 2], (edges[:, 0].astype(int), edges[:, 1].astype(int))), shape=(k, k))
    return dijkstra(m, directed=True, indices=sources, limit=limit_m).reshape(len(sources), k)


def _half(
    truth: PointGraph, prop: PointGraph, *, control_every: int, radius_m: float, reach_m: float, max_angle_rad: float
) -> tuple[float, int]:
    """(1 - mean pair cost, pairs) with `truth`'s control points looked up in `prop`."""
    ctrl = np.arange(0, len(truth.xy_m), control_every)
    if len(ctrl) == 0:
        return float("nan"), 0
    d_truth = _distances(truth, ctrl, reach_m)[:, ctrl]  # (C, C)
    src, dst = np.nonzero(np.isfinite(d_truth) & (d_truth > 0))
    if len(src) == 0:
        return float("nan"), 0
    length = d_truth[src, dst]
    snap = _snap(truth, ctrl, prop, radius_m, max_angle_rad)  # (C,) proposal point or -1
    ok = (snap[src] >= 0) & (snap[dst] >= 0)
    other = np.full(len(src), np.inf)
    if ok.any():
        starts, row = np.unique(snap[src[ok]], return_inverse=True)
        # a path twice as long as the truth's already costs 1: no need to search further
        other[ok] = _distances(prop, starts, 2 * reach_m)[row, snap[dst[ok]]]
    cost = np.where(np.isfinite(other), np.minimum(1.0, np.abs(length - other) / length), 1.0)
    return float(1.0 - cost.mean()), int(len(src))


def _snap(truth: PointGraph, ctrl: np.ndarray, prop: PointGraph, radius_m: float, max_angle_rad: float) -> np.ndarray:
    """(C,) index of the nearest proposal point within radius and heading of each control point, -1 if none."""
    out = np.full(len(ctrl), -1)
    if len(prop.xy_m) == 0:
        return out
    tree = cKDTree(prop.xy_m)
    for i, c in enumerate(ctrl):
        near = np.asarray(tree.query_ball_point(truth.xy_m[c], radius_m), dtype=int)
        if len(near) == 0:
            continue
        turn = np.abs(np.angle(np.exp(1j * (prop.heading_rad[near] - truth.heading_rad[c]))))
        near = near[turn <= max_angle_rad]
        if len(near):
            out[i] = near[np.argmin(np.linalg.norm(prop.xy_m[near] - truth.xy_m[c], axis=1))]
    return out
