"""The ground under one sweep: a height grid around the robot, shared by the lidar detector and the BEV map.

Each cell holds its lowest return, then the lowest over a window wider than a car (a roof never counts
as ground); no ground rises faster than `max_slope` from the height the robot stands on, since a roof
also hides the street behind it (docs/architecture.md, stage 4; docs/method.md §2, "Ours: lidar channels").
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

log = logging.getLogger(__name__)

NEAR_GROUND_M = 10.0  # the ground the robot stands on: the height grid within this radius


@dataclass(frozen=True, slots=True)
class GroundGrid:
    """Ground heights on a square grid centred on the robot, base frame; verb `at`."""

    heights_m: np.ndarray  # (n, n) float64 m, base-frame z of the ground per cell
    cell_m: float
    reach_m: float  # the grid spans [-reach_m, reach_m] on both axes; beyond, the edge cells hold

    def at(self, xy: np.ndarray) -> np.ndarray:
        """(K,) ground height under (K, 2) base-frame xy."""
        n = len(self.heights_m)
        k = np.clip(np.floor((xy + self.reach_m) / self.cell_m).astype(np.int64), 0, n - 1)
        return self.heights_m[k[:, 0], k[:, 1]]


def estimate_ground(points_base: np.ndarray, *, reach_m: float, min_range_m: float, cell_m: float,
                    window_m: float, max_slope: float) -> GroundGrid:
    """The ground grid of one deskewed sweep ((N, 3) base frame); returns within `min_range_m` (the robot's
    own body) or beyond `reach_m` are left out."""
    r = np.hypot(points_base[:, 0], points_base[:, 1])
    p = points_base[(r >= min_range_m) & (r <= reach_m)]
    n = int(math.ceil(2 * reach_m / cell_m)) + 1
    ij = np.clip(np.floor((p[:, :2] + reach_m) / cell_m).astype(np.int64), 0, n - 1)
    lowest = np.full(n * n, np.inf)
    np.minimum.at(lowest, ij[:, 0] * n + ij[:, 1], p[:, 2])
    window = max(1, int(round(window_m / cell_m)) | 1)
    grid = ndimage.minimum_filter(lowest.reshape(n, n), size=window, mode="nearest")
    centre = (np.arange(n) + 0.5) * cell_m - reach_m
    dist = np.hypot(centre[:, None], centre[None, :])
    near = np.isfinite(grid) & (dist < NEAR_GROUND_M)
    z_robot = float(np.median(grid[near])) if near.any() else 0.0
    grid = np.minimum(np.where(np.isfinite(grid), grid, z_robot), z_robot + 0.5 + max_slope * dist)
    return GroundGrid(grid, cell_m, reach_m)
