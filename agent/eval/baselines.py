"""Sanity-baseline fields: rendered from ground-truth lanes (upper bound of the fit) or uninformed.

The graph fitted to a GT field measures the fitting alone; the uninformed field (flat SLP, uniform
DP, everything feasible) is the lower bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from agent.lanes.graph import Lanes
from agent.lanes.raster import DIRECTION_BINS, Grid, direction_target, draw_polylines

SLP_FLOOR = 1e-6  # far from every lane, so the NLL stays finite


@dataclass(frozen=True, slots=True)
class LaneField:
    """A DSLP field as the fitter takes it."""

    slp: np.ndarray  # (N, N) float32 probabilities
    dp: np.ndarray  # (M, N, N) float32 pmf per cell
    feasible: np.ndarray  # (N, N) bool, F


def gt_field(
    lanes: Lanes,
    grid: Grid,
    *,
    drivable: np.ndarray | None = None,
    sigma_m: float = 0.5,
    road_width_m: float = 3.2,
    bins: int = DIRECTION_BINS,
) -> LaneField:
    """The field an ideal model would predict for `lanes` (sample frame).

    SLP = exp(-d^2 / 2 sigma^2) of the distance d to the centrelines; DP = the directional target
    (docs/method.md §4), extended to every cell from its nearest labelled one; F = `drivable`, or else
    the lanes drawn `road_width_m` wide.
    """
    line = draw_polylines(lanes.xy_m, grid, width_px=1)
    d_m = cv2.distanceTransform((~line).astype(np.uint8), cv2.DIST_L2, 5) * grid.resolution_m
    d_m = np.minimum(d_m, 10 * sigma_m)  # no lane in view: opencv's distance is huge, exp underflows anyway
    slp = np.maximum(np.exp(-0.5 * (d_m / sigma_m) ** 2), SLP_FLOOR).astype(np.float32)
    w, mask = direction_target(lanes.xy_m, grid, bins=bins)
    if mask.any():  # unlabelled cells take their nearest labelled cell's pmf, as a smooth model would
        _, (rows, cols) = distance_transform_edt(~mask, return_indices=True)
        dp = np.ascontiguousarray(w[:, rows, cols])
    else:
        dp = np.full_like(w, 1.0 / bins)
    if drivable is None:
        width_px = max(1, round(road_width_m / grid.resolution_m))
        drivable = draw_polylines(lanes.xy_m, grid, width_px=width_px)
    return LaneField(slp=slp, dp=dp, feasible=np.asarray(drivable, dtype=bool))


def uninformed_field(grid: Grid, *, bins: int = DIRECTION_BINS) -> LaneField:
    """SLP 0.5 and uniform DP everywhere, all cells feasible: what the fit does with no information."""
    n = grid.size_px
    return LaneField(
        slp=np.full((n, n), 0.5, np.float32),
        dp=np.full((bins, n, n), 1.0 / bins, np.float32),
        feasible=np.ones((n, n), bool),
    )
