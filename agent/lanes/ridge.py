"""Ours: the kept paths' polylines moved onto the lane they follow, the ridge of the SLP.

A path is one Bezier curve from border to border (docs/method.md §9), which cannot bend twice: a turn
through a junction lies 0.4-0.7 m off its lanes along both arms, and where it shares an arm with
the straight path, the trunk emitted as their mean polyline (docs/method.md §9 (c)) is off as well.
Selection and S stay the method's; only the output geometry is refined. Each vertex moves along
its normal to the centroid of SLP x (DP mass within +-k bins of the path's heading) over a window
of +-`half_width_m`, so a lane crossing at another heading does not pull it, and a lane 3.2 m to
the side is out of reach. The moves are smoothed along the path (`smooth_m`) and repeated, since
a window centred off the ridge sees it lopsided and moves only part of the way.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.ndimage import map_coordinates

from agent.lanes.support import heading_bins, headings, mass_at, window_table

log = logging.getLogger(__name__)

_OFFSET_STEP_PX = 0.5  # samples across the window


def snap_to_ridge(
    polylines_rc: list[np.ndarray],
    slp: np.ndarray,
    dp: np.ndarray,
    *,
    half_width_px: float,
    smooth_px: float,
    iterations: int,
    half_bins: int,
) -> list[np.ndarray]:
    """(T_i, 2) float64 pixel polylines (row, col) in driving direction, each moved onto its SLP ridge.

    `slp` (N, N) float32 is zero outside F; `dp` (M, N, N) float32. Vertices should be evenly
    spaced (the output polylines' edge_step_m); end points move too, along their normals. All
    polylines go through each round together, as one flat array of vertices.
    """
    if not polylines_rc or iterations == 0:
        return polylines_rc
    n, bins = slp.shape[0], dp.shape[0]
    sizes = np.array([len(p) for p in polylines_rc])
    pts = np.concatenate(polylines_rc).astype(np.float64)  # (V, 2)
    first = np.repeat(np.cumsum(sizes) - sizes, sizes)  # (V,) index of each vertex's first vertex
    last = first + np.repeat(sizes, sizes) - 1
    idx = np.arange(len(pts))
    prev, nxt = np.maximum(idx - 1, first), np.minimum(idx + 1, last)
    spacing = float(np.median(np.linalg.norm(pts[nxt] - pts[prev], axis=1))) / 2
    half = max(0, int(round(smooth_px / max(spacing, 1e-6))) // 2)
    near = np.clip(idx[:, None] + np.arange(-half, half + 1)[None, :], first[:, None], last[:, None])  # (V, W)
    offsets = np.arange(-half_width_px, half_width_px + 1e-9, _OFFSET_STEP_PX)  # (O,)
    table = window_table(dp, half_bins, iterations * len(pts) * len(offsets))
    for _ in range(iterations):
        tangent = pts[nxt] - pts[prev]
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)  # (V, 2), to the right of travel
        # (V, O) rows and cols of the window's samples
        qr = np.clip(pts[:, :1] + offsets[None, :] * normal[:, :1], 0, n - 1)
        qc = np.clip(pts[:, 1:] + offsets[None, :] * normal[:, 1:], 0, n - 1)
        s = map_coordinates(slp, [qr.ravel(), qc.ravel()], order=1, prefilter=False)
        b = heading_bins(headings(tangent[:, 0], tangent[:, 1]), bins)  # (V,)
        flat = (np.rint(qr).astype(np.int64) * n + np.rint(qc).astype(np.int64)).ravel()  # (V O,)
        mass = mass_at(dp, half_bins, np.repeat(b, len(offsets)), flat, table)
        w = (s * mass).reshape(len(pts), len(offsets))
        total = w.sum(axis=1)
        shift = np.where(total > 0, (w @ offsets) / np.maximum(total, 1e-12), 0.0)
        pts = np.clip(pts + shift[near].mean(axis=1)[:, None] * normal, 0, n - 1)  # moves smoothed along each path
    return np.split(pts, np.cumsum(sizes)[:-1])
