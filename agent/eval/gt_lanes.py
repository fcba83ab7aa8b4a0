"""Ground-truth lanes cut to a sample's canvas (simulation only; for evaluation, never a training label).

The simulator's lane centrelines are moved into the run's world frame once and indexed with a
shapely STRtree; each sample asks for the lanes inside its square canvas, clipped to it and
expressed in the sample's metric frame (x right, y along the ego heading at t_s, docs/method.md §1).
"""

from __future__ import annotations

import logging

import numpy as np
import shapely

from agent.slam.poses import yaw_of
from agent.sources.sim.network import RoadNetwork
from replay.schema import LanePolyline

log = logging.getLogger(__name__)


class GroundTruthLanes:
    """Verb: `crop` the lanes around a sample pose."""

    def __init__(self, net: RoadNetwork, T_world_net: np.ndarray) -> None:
        self._lanes = [lane for lane in net.lanes.values() if len(lane.shape) >= 2]
        R, t = T_world_net[:2, :2], T_world_net[:2, 3]
        self._lines = [shapely.LineString(lane.shape @ R.T + t) for lane in self._lanes]
        self._tree = shapely.STRtree(self._lines)

    def crop(self, T_world_sample: np.ndarray, half_extent_m: float) -> tuple[LanePolyline, ...]:
        """Every lane piece inside the square of half side `half_extent_m` around the sample pose."""
        psi = yaw_of(T_world_sample)
        c, s = np.cos(np.pi / 2 - psi), np.sin(np.pi / 2 - psi)
        x0, y0 = T_world_sample[:2, 3]
        # the world-frame square of the canvas, then each lane cut to it and rotated into the sample frame
        square = shapely.Polygon(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half_extent_m
                                 @ np.array([[c, -s], [s, c]]) + [x0, y0])
        out = []
        for i in self._tree.query(square, predicate="intersects"):
            lane = self._lanes[i]
            for piece in shapely.get_parts(shapely.intersection(self._lines[i], square)):
                if not isinstance(piece, shapely.LineString) or piece.is_empty:
                    continue
                d = np.asarray(piece.coords) - [x0, y0]
                xy = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], 1)
                out.append(LanePolyline(lane.id, xy.astype(np.float32), tuple(lane.successors)))
        return tuple(out)


class LateLanes:
    """Ground-truth lanes that come with a simulated robot's first frame (a real robot has none)."""

    def __init__(self) -> None:
        self.lanes: GroundTruthLanes | None = None
        self.count = 0

    def crop(self, T_world_sample: np.ndarray, half_extent_m: float) -> tuple[LanePolyline, ...]:
        """Lane pieces inside the canvas, sample frame; () without ground truth."""
        return self.lanes.crop(T_world_sample, half_extent_m) if self.lanes is not None else ()
