"""Entry and exit points on the frame border of a DSLP field (docs/method.md §9, Entries and exits)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from agent.lanes.config import LaneGraphConfig, PixelParams
from agent.lanes.raster import bin_centres

log = logging.getLogger(__name__)

# outward normals of the four border strips: right 0, top pi/2, left pi, bottom 3 pi/2 (docs/method.md §9)
_NORMALS_RAD = {"right": 0.0, "top": np.pi / 2, "left": np.pi, "bottom": 1.5 * np.pi}
_KERNEL = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, slots=True)
class BorderPoints:
    """Where lanes enter and leave the frame, on the full-resolution grid."""

    entries_rc: np.ndarray  # (E, 2) float64 (row, col), full grid
    exits_rc: np.ndarray  # (X, 2) float64 (row, col), full grid


def search_fields(slp: np.ndarray, dp: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """SLP bilinear and DP nearest-neighbour per bin on the search grid (docs/method.md §9).

    The DP is a strided view, not yet renormalised: the direction tests renormalise the few cells
    they read (`_in_out`).
    """
    if factor == 1:
        return slp, dp
    n = slp.shape[0] // factor
    return cv2.resize(slp, (n, n), interpolation=cv2.INTER_LINEAR), dp[:, ::factor, ::factor]


def _in_out(w: np.ndarray, outward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_in, p_out) of DP columns w (M, ...) renormalised to a pmf, `outward` (M, ...) bool."""
    out, total = (w * outward).sum(axis=0), w.sum(axis=0)
    safe = np.maximum(total, 1e-12)
    return (total - out) / safe, out / safe


def direction_flags(
    slp_s: np.ndarray, dp_s: np.ndarray, strip: int, min_mass: float
) -> tuple[np.ndarray, ...]:
    """(entry, exit) bool maps of strip cells whose DP flows in / out through their border (docs/method.md §9)."""
    n = slp_s.shape[0]
    entry = np.zeros((n, n), dtype=bool)
    exit_ = np.zeros((n, n), dtype=bool)
    sides = {
        "right": np.s_[:, n - strip :],
        "top": np.s_[:strip, :],
        "left": np.s_[:, :strip],
        "bottom": np.s_[n - strip :, :],
    }
    centres = bin_centres(dp_s.shape[0])
    for side, sl in sides.items():
        outward = np.cos(centres - _NORMALS_RAD[side]) > 0  # an exact half-plane with our bin centres
        p_in, p_out = _in_out(dp_s[(slice(None), *sl)], outward[:, None, None])
        seen = slp_s[sl] > 0
        exit_[sl] |= seen & (p_out > min_mass)  # corner cells belong to both strips
        entry[sl] |= seen & (p_in > min_mass)
    return entry, exit_


def evidence_flags(
    slp_s: np.ndarray, dp_s: np.ndarray, known_s: np.ndarray, strip: int, min_mass: float
) -> tuple[np.ndarray, ...]:
    """(border, entry, exit) maps where the field's known part ends inside the frame (ours, lane map).

    A known cell within `strip` of an unknown one is a border cell; its outward normal points to the
    nearest unknown cell, and the direction test is the frame's with that normal.
    """
    dist, (rows, cols) = distance_transform_edt(known_s, return_indices=True)
    border = known_s & (dist <= strip) & ~_frame_strip(known_s.shape[0], strip)
    r, c = np.nonzero(border)
    normal = np.arctan2(-(rows[r, c] - r), cols[r, c] - c)
    outward = np.cos(bin_centres(dp_s.shape[0])[:, None] - normal[None, :]) > 0  # (M, K)
    p_in, p_out = _in_out(dp_s[:, r, c], outward)
    entry, exit_ = np.zeros_like(border), np.zeros_like(border)
    seen = slp_s[r, c] > 0
    exit_[r, c], entry[r, c] = seen & (p_out > min_mass), seen & (p_in > min_mass)
    return border, entry, exit_


def _frame_strip(n: int, strip: int) -> np.ndarray:
    border = np.ones((n, n), dtype=bool)
    border[strip : n - strip, strip : n - strip] = False
    return border


def find_border_points(
    slp: np.ndarray, dp: np.ndarray, cfg: LaneGraphConfig, px: PixelParams, known: np.ndarray | None = None
) -> BorderPoints:
    """Entries and exits of one masked field: NMS peaks plus region centroids (docs/method.md §9).

    `known` (N, N) bool marks where the field is defined (default: everywhere); where it ends inside
    the frame, that edge is searched like the frame border (ours, for the lane map's windows).
    """
    slp_s, dp_s = search_fields(slp, dp, px.search_factor)
    n, strip = slp_s.shape[0], px.strip_px
    border = _frame_strip(n, strip)
    entry, exit_ = direction_flags(np.where(border, slp_s, 0), dp_s, strip, cfg.min_direction_mass)
    if known is not None:
        known_s = known[: n * px.search_factor, : n * px.search_factor]
        known_s = known_s.reshape(n, px.search_factor, n, px.search_factor).all(axis=(1, 3))
        inner, e_in, x_in = evidence_flags(slp_s, dp_s, known_s, strip, cfg.min_direction_mass)
        border, entry, exit_ = (border & known_s) | inner, (entry & known_s) | e_in, (exit_ & known_s) | x_in
    slp_b = np.where(border, slp_s, 0).astype(np.float32)  # the interior is zeroed before NMS
    window = np.ones((2 * px.nms_half_px + 1,) * 2, np.uint8)  # centred window, ties survive
    peaks = (slp_b == cv2.dilate(slp_b, window)) & (slp_b > cfg.min_slp)
    out = []
    for flags in (entry, exit_):
        typed = _break_ties(peaks & flags, slp_s, px.nms_half_px)
        rc = np.concatenate([typed, _region_centroids(flags, peaks & flags)])
        rc = rc[slp_s[rc[:, 0], rc[:, 1]] > cfg.min_slp] if len(rc) else rc
        # ours: the strongest max_border_points by SLP; an untrained net's field passes the direction test
        # almost everywhere, and the pairs (hence the fit time) grow with the square of the points
        rc = rc[np.argsort(-slp_s[rc[:, 0], rc[:, 1]], kind="stable")[: cfg.max_border_points]]
        out.append(rc.astype(np.float64) * px.search_factor + (px.search_factor - 1) / 2)
    log.debug("border points: %d entries, %d exits", len(out[0]), len(out[1]))
    return BorderPoints(entries_rc=out[0], exits_rc=out[1])


def _break_ties(peaks: np.ndarray, slp_s: np.ndarray, half: int) -> np.ndarray:
    """(K, 2) int peak cells, one per tie: equal maxima within a window are one lane, not several (ours)."""
    rc = np.argwhere(peaks)
    rc = rc[np.argsort(-slp_s[rc[:, 0], rc[:, 1]], kind="stable")]
    kept: list[np.ndarray] = []
    for p in rc:
        if all(np.abs(p - q).max() > half for q in kept):
            kept.append(p)
    return np.array(kept, dtype=np.int64).reshape(-1, 2)


def _region_centroids(flags: np.ndarray, typed_peaks: np.ndarray) -> np.ndarray:
    """(K, 2) int cells: centroids of flag regions (dilate, erode x2, dilate) without a peak inside."""
    img = cv2.dilate(flags.astype(np.uint8), _KERNEL)
    img = cv2.dilate(cv2.erode(img, _KERNEL, iterations=2), _KERNEL)
    count, labels, _, centroids = cv2.connectedComponentsWithStats(img, connectivity=8)
    has_peak = np.zeros(count, dtype=bool)
    has_peak[labels[typed_peaks]] = True
    lonely = np.flatnonzero(~has_peak[1:]) + 1
    rc = np.rint(centroids[lonely][:, ::-1]).astype(np.int64)  # opencv centroids are (x, y)
    return rc.reshape(-1, 2)
