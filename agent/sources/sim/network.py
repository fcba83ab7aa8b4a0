"""The drivable part of a SUMO network as plain records: lanes, successors, junction shapes.

Coordinates are SUMO's network frame (metres, x east, y north). Only lanes that allow passenger
cars are kept (multimodal OSM nets also carry rail and foot lanes, docs/libraries.md §8).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

STOP_JUNCTIONS = {"traffic_light", "traffic_light_right_on_red", "traffic_light_unregulated",
                  "allway_stop", "priority_stop"}


@dataclass(frozen=True, slots=True)
class Lane:
    """One drivable SUMO lane, normal or internal (inside a junction)."""

    id: str
    edge_id: str
    index: int  # 0 = rightmost lane of its edge
    internal: bool  # junction connection lane (id starts with ':')
    shape: np.ndarray  # (K, 2) float64 centreline, network frame, in driving direction
    width_m: float
    speed_mps: float
    successors: tuple[str, ...]  # lanes a vehicle may enter next (through internal lanes where they exist)


@dataclass(frozen=True, slots=True)
class Edge:
    """A normal (non-internal) road edge: its drivable lanes right to left."""

    id: str
    from_node: str
    to_node: str
    lane_ids: tuple[str, ...]
    stops_at_end: bool  # ends at a signalised or stop-controlled junction (stop lines)


@dataclass(frozen=True, slots=True)
class RoadNetwork:
    """The drivable network: lanes, edges, junction outlines and the reverse of each two-way edge."""

    lanes: dict[str, Lane]
    edges: dict[str, Edge]
    reverse: dict[str, str]  # edge id -> the edge running the other way alongside it (two-way streets)
    junctions: tuple[np.ndarray, ...]  # (M, 2) float64 outlines of junctions with drivable lanes
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the drivable lanes

    @staticmethod
    def load(path: Path) -> RoadNetwork:
        """Read a .net.xml with sumolib (internal lanes included)."""
        import sumolib

        net = sumolib.net.readNet(str(path), withInternal=True)
        lanes: dict[str, Lane] = {}
        for edge in net.getEdges(withInternal=True):
            for lane in edge.getLanes():
                if not lane.allows("passenger") or len(lane.getShape()) < 2:
                    continue
                successors = tuple(
                    (c.getViaLaneID() or c.getToLane().getID()) for c in lane.getOutgoing()
                    if c.getToLane().allows("passenger")
                )
                lanes[lane.getID()] = Lane(
                    id=lane.getID(), edge_id=edge.getID(), index=lane.getIndex(),
                    internal=edge.getFunction() == "internal", shape=np.asarray(lane.getShape(), np.float64),
                    width_m=float(lane.getWidth()), speed_mps=float(lane.getSpeed()), successors=successors,
                )
        lanes = {k: _keep_known_successors(v, lanes) for k, v in lanes.items()}
        edges = {}
        for edge in net.getEdges(withInternal=False):
            ids = tuple(ln.getID() for ln in edge.getLanes() if ln.getID() in lanes)
            if ids:
                edges[edge.getID()] = Edge(edge.getID(), edge.getFromNode().getID(), edge.getToNode().getID(), ids,
                                           edge.getToNode().getType() in STOP_JUNCTIONS)
        reverse = _opposites(edges, lanes)
        used = {n for e in edges.values() for n in (e.from_node, e.to_node)}
        junctions = tuple(np.asarray(node.getShape(), np.float64) for node in net.getNodes()
                          if node.getID() in used and len(node.getShape()) >= 3)
        pts = np.concatenate([ln.shape for ln in lanes.values()])
        bounds = (*pts.min(axis=0), *pts.max(axis=0))
        log.info("network %s: %d drivable lanes (%d internal), %d edges", path.name, len(lanes),
                 sum(ln.internal for ln in lanes.values()), len(edges))
        return RoadNetwork(lanes, edges, reverse, junctions, tuple(float(b) for b in bounds))


def _left_edge_samples(lane: Lane, step_m: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step_m` along a lane's left border, and the lane's heading there."""
    seg = np.diff(lane.shape, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-6
    seg, length, start = seg[keep], length[keep], lane.shape[:-1][keep]
    s = np.r_[0, np.cumsum(length)]
    t = np.arange(step_m / 2, s[-1], step_m)
    k = np.clip(np.searchsorted(s, t, side="right") - 1, 0, len(seg) - 1)
    direction = seg[k] / length[k, None]
    centre = start[k] + direction * (t - s[k])[:, None]
    left = np.c_[-direction[:, 1], direction[:, 0]]
    return centre + left * lane.width_m / 2, np.arctan2(direction[:, 1], direction[:, 0])


def _opposites(edges: dict[str, Edge], lanes: dict[str, Lane]) -> dict[str, str]:
    """Pair each edge with the edge whose leftmost lane shares its left border, running the other way.

    Node pairs do not identify them: generated turn lanes split each direction at its own node.
    """
    from scipy.spatial import cKDTree

    ids, points, heading = [], [], []
    for k, edge in enumerate(edges.values()):
        p, h = _left_edge_samples(lanes[edge.lane_ids[-1]])
        ids.append(np.full(len(p), k))
        points.append(p)
        heading.append(h)
    owner, pts, hdg = np.concatenate(ids), np.concatenate(points), np.concatenate(heading)
    names = list(edges)
    tree = cKDTree(pts)
    out: dict[str, str] = {}
    votes: dict[tuple[int, int], int] = {}
    for i, near in enumerate(tree.query_ball_point(pts, r=1.0)):
        for j in near:
            if owner[j] != owner[i] and np.cos(hdg[i] - hdg[j]) < -0.9:
                votes[(owner[i], owner[j])] = votes.get((owner[i], owner[j]), 0) + 1
    counts = np.bincount(owner, minlength=len(names))
    for (a, b), v in sorted(votes.items(), key=lambda kv: -kv[1]):
        if v >= 0.5 * counts[a] and names[a] not in out:
            out[names[a]] = names[b]
    return out


def _keep_known_successors(lane: Lane, lanes: dict[str, Lane]) -> Lane:
    kept = tuple(s for s in lane.successors if s in lanes)
    if kept == lane.successors:
        return lane
    return Lane(lane.id, lane.edge_id, lane.index, lane.internal, lane.shape, lane.width_m, lane.speed_mps, kept)
