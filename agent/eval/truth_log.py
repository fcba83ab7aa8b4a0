"""The simulator's ground truth kept for the end-of-run evaluation, compactly (bounded memory).

A `SimTruth` lists every vehicle in the world each frame (a new string per id and a (K, 3) array);
kept whole, that grows with the run's length. The evaluation only looks at the ego pose and at vehicles
within `range_m` of the ego (`agent/eval/slam.py` `tracker_metrics`), so only those are kept, and
each vehicle id string is stored once.
"""

from __future__ import annotations

import logging

import numpy as np

from core.growable import Growable
from replay.schema import SimTruth

log = logging.getLogger(__name__)


class TruthLog:
    """Verb: `add` one frame's truth; read back `poses`, `vehicle_ids`, `vehicle_pose` per frame."""

    def __init__(self, range_m: float) -> None:
        self.range_m = range_m
        self._poses = Growable((4, 4), np.float64)
        self._ids: dict[str, str] = {}  # one string object per vehicle id
        self.vehicle_ids: list[tuple[str, ...]] = []
        self.vehicle_pose: list[np.ndarray] = []  # (K_near, 3) float64 world x, y (m), yaw (rad) per frame

    def __len__(self) -> int:
        return len(self._poses)

    def add(self, truth: SimTruth) -> None:
        """Keep the ego pose and the vehicles within range_m of it."""
        self._poses.append(truth.T_world_base)
        xy = truth.vehicle_pose[:, :2]
        near = np.flatnonzero(np.hypot(*(xy - truth.T_world_base[:2, 3]).T) <= self.range_m)
        self.vehicle_ids.append(tuple(self._ids.setdefault(truth.vehicle_ids[i], truth.vehicle_ids[i]) for i in near))
        self.vehicle_pose.append(truth.vehicle_pose[near].copy())

    def poses(self) -> np.ndarray:
        """(F, 4, 4) float64 ground-truth T_world_base per frame."""
        return self._poses.view()
