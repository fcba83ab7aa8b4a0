"""The lane map of a run split by pose jumps: one `LaneMap` per segment, lane ids unique across them.

A jump (agent/slam/continuity.py) puts the poses after it in a frame that no longer matches the one
before, so a field fuses only into the tiles of its own segment's map, and lanes link only to lanes
of their segment (docs/architecture.md, "The agent, stage by stage"). Each lane carries its segment.
"""

from __future__ import annotations

import logging

import numpy as np

from agent.lanes.config import LaneMapConfig
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import Lanes
from agent.lanes.lane_map import LaneIds, LaneMap, MapLane

log = logging.getLogger(__name__)


class SegmentedLaneMap:
    """Verbs: `accumulate` a field into its segment's map, `reanchor`, `update`; `lanes` of every segment."""

    def __init__(self, cfg: LaneMapConfig, fitter: LaneGraphFitter) -> None:
        self._cfg, self._fitter = cfg, fitter
        self._ids = LaneIds()
        # segment 0's map is built now, so its config is checked at start-up, not at the first fit
        self.maps: dict[int, LaneMap] = {0: LaneMap(cfg, fitter, 0, self._ids)}  # segment -> map, in order

    def accumulate(self, segment: int, slp, dp, feasible, T_world_sample, **where) -> None:
        """Fuse one field into its segment's map (a new segment starts a new map); see `LaneMap.accumulate`."""
        if segment not in self.maps:  # segment 0's map exists from the start
            log.info("lane map: segment %d starts at a pose jump; segment %d's tiles take no more fields",
                     segment, max(self.maps))
            self.maps[segment] = LaneMap(self._cfg, self._fitter, segment, self._ids)
        self.maps[segment].accumulate(slp, dp, feasible, T_world_sample, **where)

    def reanchor(self, T_world_anchor: dict[int, np.ndarray]) -> None:
        """Follow a loop closure: each map moves the tiles whose anchors moved (anchors belong to one segment)."""
        for lane_map in self.maps.values():
            lane_map.reanchor(T_world_anchor)

    def update(self, max_refits: int | None = None) -> bool:
        """Refit what changed in each segment's map (at most `max_refits` tiles each); True if any lane changed."""
        changed = [lane_map.update(max_refits) for lane_map in self.maps.values()]
        return any(changed)

    def lanes(self) -> tuple[MapLane, ...]:
        """Every segment's lanes, by id."""
        return tuple(sorted((lane for m in self.maps.values() for lane in m.lanes()), key=lambda lane: lane.id))

    def as_lanes(self) -> Lanes:
        """All segments' lanes as one `Lanes` (successors never cross a segment)."""
        parts = [m.as_lanes() for m in self.maps.values()]
        xy, succ, offset = [], [], 0
        for part in parts:
            xy += part.xy_m
            succ += [tuple(s + offset for s in ss) for ss in part.successors]
            offset += len(part.xy_m)
        return Lanes(tuple(xy), tuple(succ))
