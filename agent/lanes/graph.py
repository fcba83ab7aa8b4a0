"""The directed lane graph of one field: nodes, edges and the raw bag of paths (docs/method.md §9 (c))."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.lanes.raster import Grid


@dataclass(frozen=True, slots=True)
class Lanes:
    """Directed lane centrelines with successors: ground truth, a lane graph or the lane map."""

    xy_m: tuple[np.ndarray, ...]  # each (K, 2) float64 in driving direction, one frame for all
    successors: tuple[tuple[int, ...], ...]  # indices into xy_m


@dataclass(frozen=True, slots=True)
class LanePath:
    """The best path of one kept entry/exit pair: the reference's bag-of-paths element."""

    entry: int  # index into the fit's entries
    exit: int  # index into the fit's exits
    xy_m: np.ndarray  # (K, 2) float64 sample frame, vertices every edge_step_m
    nll: float  # S, nats
    length_m: float

    @property
    def nll_per_m(self) -> float:
        """S-bar = S / L, nats/m (docs/method.md §9 (b))."""
        return self.nll / max(self.length_m, 1e-9)


@dataclass(frozen=True, slots=True)
class LaneNode:
    """An entry, exit, split or merge point."""

    id: int
    kind: str  # "entry" | "exit" | "split" | "merge"
    xy_m: np.ndarray  # (2,) float64 sample frame
    rc_px: np.ndarray  # (2,) float64 (row, col), full grid


@dataclass(frozen=True, slots=True)
class LaneEdge:
    """A directed lane piece between two nodes, scored on the field it was fitted to."""

    id: int
    src: int  # node id
    dst: int  # node id
    xy_m: np.ndarray  # (K, 2) float64 sample frame, in driving direction
    rc_px: np.ndarray  # (K, 2) float64 (row, col), full grid
    length_m: float
    nll: float  # S along the edge, nats
    nll_per_m: float  # S-bar, nats/m


@dataclass(frozen=True, slots=True)
class LaneGraph:
    """The maximum-likelihood lane graph of one field, in that field's sample frame."""

    grid: Grid
    nodes: tuple[LaneNode, ...]
    edges: tuple[LaneEdge, ...]
    paths: tuple[LanePath, ...]  # every kept best path, before splits and merges

    def successors(self) -> dict[int, tuple[int, ...]]:
        """Edge id -> ids of the edges that leave its end node."""
        leaving: dict[int, list[int]] = {}
        for e in self.edges:
            leaving.setdefault(e.src, []).append(e.id)
        return {e.id: tuple(leaving.get(e.dst, ())) for e in self.edges}

    def lanes(self) -> Lanes:
        """The edges as `Lanes` (edge i is lane i)."""
        succ = self.successors()
        return Lanes(tuple(e.xy_m for e in self.edges), tuple(succ[e.id] for e in self.edges))

    def edge_polylines_m(self) -> list[np.ndarray]:
        """(K, 2) sample-frame polylines of the edges."""
        return [e.xy_m for e in self.edges]


def arc_lengths(xy: np.ndarray) -> np.ndarray:
    """(K,) cumulative arc length of a (K, 2) polyline, from 0."""
    dx, dy = xy[1:, 0] - xy[:-1, 0], xy[1:, 1] - xy[:-1, 1]
    s = np.zeros(max(len(xy), 1))
    s[1:] = np.cumsum(np.sqrt(dx * dx + dy * dy))  # np.linalg.norm(np.diff(xy, axis=0), axis=1), bit for bit
    return s


def resample(xy: np.ndarray, step: float) -> np.ndarray:
    """(M, 2) points at arc length 0, step, 2 step, ... along `xy`, plus its end point."""
    s = arc_lengths(xy)
    if s[-1] <= 0:
        return xy[:1].copy()
    targets = np.arange(0.0, s[-1], step)
    if s[-1] - targets[-1] > 1e-9:
        targets = np.append(targets, s[-1])
    out = np.empty((len(targets), 2))
    out[:, 0], out[:, 1] = np.interp(targets, s, xy[:, 0]), np.interp(targets, s, xy[:, 1])
    return out


def pointwise(fn: Callable[[np.ndarray], np.ndarray], lines: list[np.ndarray]) -> list[np.ndarray]:
    """[fn(xy) for xy in lines] for an fn of each point alone (the pixel/metre conversions), in one call."""
    if not lines:
        return []
    return np.split(fn(np.concatenate(lines)), np.cumsum([len(xy) for xy in lines])[:-1])


def cut(xy: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of polyline `xy` between arc lengths s0 < s1, with interpolated end points."""
    s = arc_lengths(xy)
    inside = (s > s0) & (s < s1)
    ends = [np.array([np.interp(v, s, xy[:, 0]), np.interp(v, s, xy[:, 1])]) for v in (s0, s1)]
    return np.vstack([ends[0], xy[inside], ends[1]])
