"""Per-sample field and graph metrics (docs/method.md §6 and 10); map-level metrics live in map_metrics.py.

All rasters are on the evaluation grid (256 px, 0.2 m/px, docs/method.md §10) and must be (H, W): the
reference indexes its GT raster one dimension too deep and scores only row 0 (docs/method.md §10).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from agent.lanes.raster import (
    ANGLE_STEPS,
    DIRECTION_DISC_PX,
    DIRECTION_WIDTH_PX,
    TWO_PI,
    Grid,
    crop_polylines,
    draw_angles,
    draw_polylines,
    heading_to_bin,
    integer_vertices,
    slp_label,
)

log = logging.getLogger(__name__)

PRED_WIDTH_M = 1.4  # predicted edges are drawn 7 px wide (docs/method.md §10, IoU)
GT_EXTRA_DILATIONS = 3  # the GT raster is dilated 3 more times, ~9 px
DP_EPS = 1e-12  # inside log(w_hat + eps) of NLL_DP; the reference has none and can give inf (docs/method.md §6)
WINDOW_HALF_BINS = 4  # W(theta) = b(theta) +- 4 bins, 9 bins ~ +-45 deg (docs/method.md §6)
SLP_CLIP = 1e-12  # keeps -log finite for SLP probabilities of exactly 0 or 1 (ours)


@dataclass(frozen=True, slots=True)
class GraphScores:
    """Raster scores of one sample's graph; NaN where undefined (empty union, nothing in D)."""

    iou: float
    f1: float  # standard: TP = |P & G| inside D
    f1_paper: float  # reference protocol: true negatives inside D also count as TP


def _check_hw(name: str, a: np.ndarray, grid: Grid) -> None:
    if a.shape != (grid.size_px, grid.size_px):
        raise ValueError(f"{name} has shape {a.shape}; every raster must be (H, W) = {(grid.size_px,) * 2}")


def densify(xy: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """(K, 2) polyline with extra vertices so no segment is longer than `step_m` (GT lanes, docs/method.md §3)."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    parts = [xy[:1]]
    for a, b, n in zip(xy[:-1], xy[1:], np.maximum(1, np.ceil(seg / step_m)).astype(int), strict=True):
        parts.append(a + np.arange(1, n + 1)[:, None] / n * (b - a))
    return np.vstack(parts)


def gt_raster(gt_polylines_m: Sequence[np.ndarray], grid: Grid) -> np.ndarray:
    """(N, N) uint8 GT lane raster g: centrelines at 1 m, 1 px + 3x3 dilation (docs/method.md §3)."""
    return slp_label([densify(p) for p in gt_polylines_m], grid)


def nll_slp(slp_pred: np.ndarray, g: np.ndarray, drivable: np.ndarray, grid: Grid) -> tuple[float, float]:
    """(NLL_SLP over N_obs, NLL_SLP* over all N^2 cells) of one sample (docs/method.md §6)."""
    for name, a in (("slp_pred", slp_pred), ("g", g), ("drivable", drivable)):
        _check_hw(name, a, grid)
    y = np.clip(slp_pred.astype(np.float64), SLP_CLIP, 1 - SLP_CLIP)
    pos = g.astype(bool)
    total = -(np.log(y[pos]).sum() + np.log1p(-y[~pos]).sum())
    return float(total / max(int(drivable.sum()), 1)), float(total / g.size)


def nll_dp(dp_pred: np.ndarray, w_gt: np.ndarray, mask_gt: np.ndarray) -> float:
    """NLL_DP: mean over GT-labelled cells of -sum_k w_k log(w_hat_k + 1e-12) (docs/method.md §6); NaN if none."""
    if not mask_gt.any():
        return float("nan")
    w, p = w_gt[:, mask_gt].astype(np.float64), dp_pred[:, mask_gt].astype(np.float64)
    return float(-(w * np.log(p + DP_EPS)).sum(axis=0).mean())


def directional_accuracy(
    dp_pred: np.ndarray,
    gt_polylines_m: Sequence[np.ndarray],
    grid: Grid,
    *,
    width_px: int = DIRECTION_WIDTH_PX,
    disc_px: int = DIRECTION_DISC_PX,
) -> float:
    """Share of GT-labelled cells where each GT angle gets > |W|/M of the mass in b +- 4 (docs/method.md §6)."""
    bins = dp_pred.shape[0]
    n = grid.size_px
    flat_dp = dp_pred.reshape(bins, -1)
    window = np.arange(-WINDOW_HALF_BINS, WINDOW_HALF_BINS + 1)
    ok = np.ones(n * n, dtype=bool)
    labelled = np.zeros(n * n, dtype=bool)
    img = np.empty((n, n), dtype=np.int32)
    for rc in crop_polylines([densify(p) for p in gt_polylines_m], grid):
        cells = integer_vertices(rc, grid)
        if len(cells) < 2:
            continue
        flat, q = draw_angles(img, cells, width_px, disc_px)
        b = heading_to_bin(q * (TWO_PI / ANGLE_STEPS), bins)
        mass = flat_dp[(b[:, None] + window[None, :]) % bins, flat[:, None]].sum(axis=1)
        ok[flat] &= mass > len(window) / bins
        labelled[flat] = True
    if not labelled.any():
        return float("nan")
    return float(ok[labelled].mean())


def graph_scores(
    pred_polylines_m: Sequence[np.ndarray],
    gt_polylines_m: Sequence[np.ndarray],
    drivable: np.ndarray,
    grid: Grid,
) -> GraphScores:
    """IoU, F1 and paper-protocol F1 of one sample's graph edges against its GT lanes (docs/method.md §10).

    P: the edges drawn with opencv thickness 7 px (1.4 m; about 9 px across, as the reference draws);
    G: the GT raster (1 px + 3x3) dilated 3 more times with 3x3, about 9 px.
    """
    _check_hw("drivable", drivable, grid)
    p = draw_polylines(pred_polylines_m, grid, width_px=max(1, round(PRED_WIDTH_M / grid.resolution_m)))
    g = cv2.dilate(gt_raster(gt_polylines_m, grid), np.ones((3, 3), np.uint8), iterations=GT_EXTRA_DILATIONS)
    return raster_scores(p, g.astype(bool), np.asarray(drivable, dtype=bool))


def raster_scores(p: np.ndarray, g: np.ndarray, d: np.ndarray) -> GraphScores:
    """Scores of (H, W) bool rasters P, G, D: IoU over the frame, F1 inside D with and without TN as TP."""
    if not p.shape == g.shape == d.shape or p.ndim != 2:
        raise ValueError(f"rasters must all be (H, W): got {p.shape}, {g.shape}, {d.shape}")
    union = int((p | g).sum())
    iou = float((p & g).sum() / union) if union else float("nan")
    tp, fp, fn = int((p & g & d).sum()), int((p & ~g & d).sum()), int((~p & g & d).sum())
    tn = int((~p & ~g & d).sum())
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan")
    # the reference counts true negatives inside D as true positives (docs/method.md §10, comparison only)
    f1_paper = 2 * (tp + tn) / (2 * (tp + tn) + fp + fn) if d.any() else float("nan")
    return GraphScores(iou=iou, f1=float(f1), f1_paper=float(f1_paper))
