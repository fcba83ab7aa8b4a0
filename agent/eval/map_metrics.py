"""Map-level GEO and TOPO precision/recall/F1 of a lane graph against ground-truth lanes.

After the UrbanLaneGraph evaluator (Buechner et al., CVPR 2023; its code follows Sat2Graph's
TOPO metric), which works in pixels: both graphs are interpolated every ~2 px, points are matched
one-to-one and greedily by increasing distance under an 8 px radius, GEO P/R = matched share of
predicted / GT points; TOPO takes every 10th match (in matching order) as a seed, collects the
points reachable within 400 px of travel from the seed in each graph, matches those two sets the
same way, and TOPO P/R = GEO P/R x the mean per-seed P/R. We use the same numbers on our 0.2 m/px
evaluation grid (0.4 m interpolation, 1.6 m radius, 80 m reach) and two changes for directed lanes:
a match also needs headings within 45 deg, and reachability follows the driving direction
(lane successors), where ULG propagates undirected. APLS lives in apls.py.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from scipy.spatial import cKDTree

from agent.lanes.graph import Lanes, resample

log = logging.getLogger(__name__)

# the UrbanLaneGraph numbers on the 0.2 m/px evaluation grid, shared with APLS (module docstring)
POINT_STEP_M = 0.4  # point-graph interpolation, ~2 px
MATCH_RADIUS_M = 1.6  # one-to-one match radius, 8 px
TOPO_REACH_M = 80.0  # TOPO reach from a seed, 400 px of travel
MATCH_HEADING_DEG = 45.0  # ours: a match also needs headings this close


@dataclass(frozen=True, slots=True)
class MapScores:
    """GEO and TOPO precision/recall/F1 of one lane map; NaN where a graph is empty."""

    geo_precision: float
    geo_recall: float
    geo_f1: float
    topo_precision: float
    topo_recall: float
    topo_f1: float
    matched: int  # matched point pairs
    pred_points: int
    gt_points: int


@dataclass(frozen=True, slots=True)
class PointGraph:
    """A lane graph sampled densely: points, their headings and the directed travel graph over them."""

    xy_m: np.ndarray  # (K, 2) float64
    heading_rad: np.ndarray  # (K,) float64, driving direction at each point
    graph: nx.DiGraph  # nodes 0..K-1, edge attribute "length" in metres


def point_graph(lanes: Lanes, step_m: float) -> PointGraph:
    """Interpolate every lane every `step_m` and link lane ends to their successors' starts."""
    xy, heading, g = [], [], nx.DiGraph()
    first, last, base = [], [], 0
    for poly in lanes.xy_m:
        pts = resample(np.asarray(poly, dtype=np.float64), step_m)
        d = np.diff(pts, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0]) if len(d) else np.zeros(0)
        xy.append(pts)
        heading.append(np.append(h, h[-1] if len(h) else 0.0))
        seg = np.linalg.norm(d, axis=1)
        g.add_nodes_from(range(base, base + len(pts)))
        g.add_weighted_edges_from(((base + i, base + i + 1, s) for i, s in enumerate(seg)), weight="length")
        first.append(base)
        last.append(base + len(pts) - 1)
        base += len(pts)
    pts = np.vstack(xy) if xy else np.zeros((0, 2))
    for i, succ in enumerate(lanes.successors):
        for j in succ:
            g.add_edge(last[i], first[j], length=float(np.linalg.norm(pts[first[j]] - pts[last[i]])))
    return PointGraph(pts, np.concatenate(heading) if heading else np.zeros(0), g)


def greedy_match(
    a: PointGraph, ia: np.ndarray, b: PointGraph, ib: np.ndarray, radius_m: float, max_angle_rad: float
) -> list[tuple[int, int]]:
    """One-to-one pairs (point of a, point of b) within radius and heading, nearest first (ULG order)."""
    if len(ia) == 0 or len(ib) == 0:
        return []
    dist = cKDTree(a.xy_m[ia]).sparse_distance_matrix(cKDTree(b.xy_m[ib]), radius_m, output_type="coo_matrix")
    i, j, d = ia[dist.row], ib[dist.col], dist.data
    turn = np.abs(np.angle(np.exp(1j * (a.heading_rad[i] - b.heading_rad[j]))))
    ok = (d < radius_m) & (turn <= max_angle_rad)
    i, j, d = i[ok], j[ok], d[ok]
    pairs, used_a, used_b = [], set(), set()
    for k in np.lexsort((j, i, d)):
        if i[k] not in used_a and j[k] not in used_b:
            used_a.add(i[k])
            used_b.add(j[k])
            pairs.append((int(i[k]), int(j[k])))
    return pairs


def map_scores(
    pred: Lanes,
    gt: Lanes,
    *,
    step_m: float = POINT_STEP_M,
    radius_m: float = MATCH_RADIUS_M,
    reach_m: float = TOPO_REACH_M,
    max_heading_deg: float = MATCH_HEADING_DEG,
    seed_every: int = 10,
) -> MapScores:
    """GEO and TOPO scores of `pred` against `gt`, both in one metric frame (see the module docstring)."""
    p, g = point_graph(pred, step_m), point_graph(gt, step_m)
    angle = np.radians(max_heading_deg)
    pairs = greedy_match(p, np.arange(len(p.xy_m)), g, np.arange(len(g.xy_m)), radius_m, angle)
    n_p, n_g = len(p.xy_m), len(g.xy_m)
    geo_p = len(pairs) / n_p if n_p else float("nan")
    geo_r = len(pairs) / n_g if n_g else float("nan")
    seed_p, seed_r = [], []
    for i, j in pairs[::seed_every]:
        reach_p = np.fromiter(nx.single_source_dijkstra_path_length(p.graph, i, reach_m, "length"), int)
        reach_g = np.fromiter(nx.single_source_dijkstra_path_length(g.graph, j, reach_m, "length"), int)
        sub = greedy_match(p, reach_p, g, reach_g, radius_m, angle)
        seed_p.append(len(sub) / len(reach_p))
        seed_r.append(len(sub) / len(reach_g))
    topo_p = geo_p * float(np.mean(seed_p)) if seed_p else 0.0 * geo_p
    topo_r = geo_r * float(np.mean(seed_r)) if seed_r else 0.0 * geo_r
    return MapScores(
        geo_p, geo_r, _f1(geo_p, geo_r), topo_p, topo_r, _f1(topo_p, topo_r), len(pairs), n_p, n_g
    )


def crop_lanes(lanes: Lanes, lo_xy: np.ndarray, hi_xy: np.ndarray) -> Lanes:
    """The parts of `lanes` inside the box [lo, hi] (e.g. one sample's frame), successors kept."""
    return lanes_within(lanes, shapely.box(lo_xy[0], lo_xy[1], hi_xy[0], hi_xy[1]))


def lanes_within(lanes: Lanes, area: shapely.Geometry) -> Lanes:
    """The parts of `lanes` inside `area` (e.g. what a run observed), successors kept.

    A lane cut into several pieces becomes a chain of them; the last piece takes the lane's
    successors that kept any part.
    """
    parts: list[list[np.ndarray]] = []
    for poly in lanes.xy_m:
        clipped = shapely.intersection(shapely.LineString(poly), area)
        pieces = [shapely.get_coordinates(p) for p in shapely.get_parts(shapely.line_merge(clipped))
                  if p.geom_type == "LineString" and p.length > 0]  # fmt: skip
        parts.append(_in_driving_order(pieces, np.asarray(poly, np.float64)))
    first, xy, succ = {}, [], []
    for i, ps in enumerate(parts):
        first[i] = len(xy)
        xy += ps
        succ += [[len(xy) - len(ps) + k + 1] for k in range(len(ps) - 1)] + ([[]] if ps else [])
    for i, ps in enumerate(parts):
        if ps:
            succ[first[i] + len(ps) - 1] = [first[j] for j in lanes.successors[i] if parts[j]]
    return Lanes(tuple(xy), tuple(tuple(s) for s in succ))


def _in_driving_order(pieces: list[np.ndarray], poly: np.ndarray) -> list[np.ndarray]:
    """Pieces of `poly` oriented and ordered along it (shapely may reverse or reorder them)."""
    line = shapely.LineString(poly)
    out = []
    for piece in pieces:
        a, b = line.project(shapely.Point(piece[0])), line.project(shapely.Point(piece[-1]))
        out.append((min(a, b), piece if a <= b else piece[::-1]))
    return [p for _, p in sorted(out, key=lambda t: t[0])]


def _f1(p: float, r: float) -> float:
    return 2 * p * r / (p + r) if p + r > 0 else (float("nan") if np.isnan(p + r) else 0.0)
