"""Splits and merges: turn a bag of best paths into a directed graph (docs/method.md §9 (c)).

Paths from one entry share a prefix while they stay closer than `split_distance_m` with headings
within `split_angle_deg`; the sharing is a complete-linkage dendrogram over the shared prefix
lengths, so a group's trunk ends where its two most different members part. Each trunk is emitted
once, as the members' mean polyline, and a split node goes at its end. Merges are the same on
suffixes into one exit, restricted to what the prefixes left over. Crossings create no node.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.cluster.hierarchy import ClusterNode, linkage, to_tree

from agent.lanes.config import LaneGraphConfig
from agent.lanes.graph import LaneEdge, LaneNode, LanePath, arc_lengths, cut, pointwise, resample

log = logging.getLogger(__name__)

EdgeScores = Callable[[list[np.ndarray]], tuple[np.ndarray, np.ndarray]]  # (K_i, 2) metres -> S, length m
ToPixel = Callable[[np.ndarray], np.ndarray]


@dataclass
class _Builder:
    cfg: LaneGraphConfig
    to_pixel: ToPixel
    nodes: list[LaneNode] = field(default_factory=list)
    edges: list[tuple[int, int, np.ndarray]] = field(default_factory=list)  # src, dst, (K, 2) metres

    def node(self, kind: str, xy: np.ndarray) -> int:
        self.nodes.append(LaneNode(len(self.nodes), kind, xy.copy(), self.to_pixel(xy[None])[0]))
        return len(self.nodes) - 1

    def edge(self, src: int, dst: int, xy: np.ndarray) -> None:
        self.edges.append((src, dst, np.vstack([self.nodes[src].xy_m, xy[1:-1], self.nodes[dst].xy_m])))

    def scored_edges(self, score: EdgeScores) -> tuple[LaneEdge, ...]:
        """The edges, all scored in one call."""
        lines = [xy for _, _, xy in self.edges]
        nll, length = score(lines)
        rc = pointwise(self.to_pixel, lines)
        return tuple(
            LaneEdge(i, src, dst, xy, px, float(ln), float(s), float(s / max(ln, 1e-9)))
            for i, ((src, dst, xy), px, s, ln) in enumerate(zip(self.edges, rc, nll, length, strict=True))
        )


def build_topology(
    paths: list[LanePath], cfg: LaneGraphConfig, score: EdgeScores, to_pixel: ToPixel
) -> tuple[tuple[LaneNode, ...], tuple[LaneEdge, ...]]:
    """Nodes and edges of the kept paths; every path becomes a chain entry -> splits -> merges -> exit."""
    b = _Builder(cfg, to_pixel)
    step = cfg.edge_step_m
    fwd = [resample(p.xy_m, step) for p in paths]
    bwd = [resample(p.xy_m[::-1], step) for p in paths]
    length = np.array([arc_lengths(p.xy_m)[-1] for p in paths])
    # prefix trees: where (index into fwd) and from which node each path's rest starts
    start_idx, start_node = np.zeros(len(paths), int), np.zeros(len(paths), int)
    for entry in sorted({p.entry for p in paths}):
        members = [i for i, p in enumerate(paths) if p.entry == entry]
        root = b.node("entry", fwd[members[0]][0])
        _grow(b, fwd, members, None, root, "split", start_idx, start_node, reverse=False)
    end_idx, end_node = np.zeros(len(paths), int), np.zeros(len(paths), int)
    cap = np.floor(length / step).astype(int) - start_idx - 1  # suffixes stay inside what prefixes left
    for exit_ in sorted({p.exit for p in paths}):
        members = [i for i, p in enumerate(paths) if p.exit == exit_]
        root = b.node("exit", bwd[members[0]][0])
        _grow(b, bwd, members, np.maximum(cap, 0), root, "merge", end_idx, end_node, reverse=True)
    for i, p in enumerate(paths):  # the middle of each path is its own
        s0, s1 = start_idx[i] * step, length[i] - end_idx[i] * step
        b.edge(start_node[i], end_node[i], cut(p.xy_m, s0, max(s1, s0 + 1e-6)))
    log.debug("topology: %d paths -> %d nodes, %d edges", len(paths), len(b.nodes), len(b.edges))
    return tuple(b.nodes), b.scored_edges(score)


def shared_prefixes(lines: list[np.ndarray], max_dist: float, max_angle_rad: float) -> np.ndarray:
    """(k, k) int: index of the last point up to which resampled polylines u, v stay together.

    Together means closer than `max_dist` with segment headings within `max_angle_rad`; 0 means
    only the start (and -1 not even that).
    """
    n = np.array([len(line) for line in lines])
    pad = np.full((len(lines), n.max() + 1, 2), np.nan)  # NaN past each end never counts as together
    for u, line in enumerate(lines):
        pad[u, : len(line)] = line
    d = np.diff(pad, axis=1)  # (k, L, 2)
    norm = np.linalg.norm(d, axis=2)
    cos = np.einsum("uld,vld->uvl", d, d) / np.maximum(norm[:, None] * norm[None, :], 1e-12)
    gap = np.linalg.norm(pad[:, None, :-1] - pad[None, :, :-1], axis=3)  # (k, k, L)
    apart = ~((gap < max_dist) & (cos > np.cos(max_angle_rad)))
    first = np.argmax(apart, axis=2)  # the NaN padding guarantees one
    return np.where(np.minimum(n[:, None], n[None, :]) < 2, 0, first - 1)


def _grow(b: _Builder, lines, members, cap, root, kind, out_idx, out_node, *, reverse: bool) -> None:
    """Emit the shared trunks of `members` (dendrogram of shared prefixes of `lines`) from `root`."""
    if len(members) == 1:
        out_idx[members[0]], out_node[members[0]] = 0, root
        return
    k = len(members)
    shared = shared_prefixes([lines[i] for i in members], b.cfg.split_distance_m, np.radians(b.cfg.split_angle_deg))
    if cap is not None:
        c = cap[members]
        shared = np.minimum(shared, np.minimum(c[:, None], c[None, :]))
    np.fill_diagonal(shared, 0)
    top = shared.max() + 1
    condensed = (top - shared)[np.triu_indices(k, 1)].astype(float)
    tree = to_tree(linkage(condensed, method="complete"))

    def walk(node: ClusterNode, idx: int, parent: int) -> None:
        if node.is_leaf():
            out_idx[members[node.id]], out_node[members[node.id]] = idx, parent
            return
        h = int(round(top - node.dist))
        if h > idx:
            group = [lines[members[m]] for m in node.pre_order()]
            trunk = np.mean([g[idx : h + 1] for g in group], axis=0)
            split = b.node(kind, trunk[-1])
            if reverse:
                b.edge(split, parent, trunk[::-1])
            else:
                b.edge(parent, split, trunk)
            idx, parent = h, split
        walk(node.get_left(), idx, parent)
        walk(node.get_right(), idx, parent)

    walk(tree, 0, root)
