"""Direction support of a path along its whole length (ours: against spurious turns).

S sums the NLL over 2 m points, so a path can collect a low S-bar from well-supported stretches
while somewhere in between it leaves one lane for another: on a multi-lane junction an outer-lane
left turn rides the straight lane, swings over where the lane lines cross and rides the inner
turn. The SLP is high all along such a path; what gives it away is its heading, which for a few
metres matches no direction the DP predicts there. A cell supports the path's heading when the
DP, at the cell or one of its neighbours, puts more mass within +-k bins of it than a uniform pmf
would (docs/method.md §6's directional accuracy rule, with a narrower window); a path is kept only if no
unsupported stretch is longer than `max_unsupported_m`.
"""

from __future__ import annotations

import itertools
import logging

import numpy as np

from agent.lanes.raster import TWO_PI

log = logging.getLogger(__name__)

_TOL = 1e-5  # float32 sums of a uniform pmf land on either side of |W| / M


def window_mass(dp: np.ndarray, half_bins: int) -> np.ndarray:
    """(M, N, N) float32: the DP (M, N, N) mass within +-half_bins of each bin, summed from bin b - k up as
    the gathers here, in trace.py and ridge.py sum it, so a lookup in it equals theirs bit for bit."""
    bins = dp.shape[0]
    out = dp[(np.arange(bins) - half_bins) % bins]
    for j in range(1 - half_bins, half_bins + 1):  # out[b] += dp[(b + j) % M], in place, in two slices
        j %= bins
        out[: bins - j] += dp[j:]
        out[bins - j :] += dp[:j]
    return out


def window_table(dp: np.ndarray, half_bins: int, lookups: int) -> np.ndarray | None:
    """window_mass, flat, where `lookups` window lookups would gather more DP entries than it has; else None."""
    return window_mass(dp, half_bins).ravel() if lookups * (2 * half_bins + 1) > dp.size else None


def mass_at(dp: np.ndarray, half_bins: int, b: np.ndarray, cells: np.ndarray, table: np.ndarray | None) -> np.ndarray:
    """window_mass(dp, half_bins) at bins b and flat cells (broadcast), from `table` (window_table) or gathered."""
    bins, plane = dp.shape[0], dp.shape[1] * dp.shape[2]
    if table is not None:
        return table[b * plane + cells]
    flat = dp.ravel()
    return sum(flat[(b + j) % bins * plane + cells] for j in range(-half_bins, half_bins + 1))


def headings(d_row: np.ndarray, d_col: np.ndarray) -> np.ndarray:
    """raster.pixel_heading of pixel increments given by their components, bit for bit, without np.mod's
    costly fmod: atan2 lies in [-pi, pi], so only negative angles move (+ 0.0 turns -0.0 into np.mod's 0.0)."""
    a = np.arctan2(-d_row, d_col)
    return np.where(a < 0, a + TWO_PI, a) + 0.0


def heading_bins(theta_rad: np.ndarray, bins: int) -> np.ndarray:
    """raster.heading_to_bin, bit for bit, of headings in [0, 2 pi] (`headings`), without np.mod."""
    theta = np.asarray(theta_rad, dtype=np.float64)
    theta = np.where(theta >= TWO_PI, theta - TWO_PI, theta)
    return np.floor(theta / (TWO_PI / bins)).astype(np.int64) % bins


def unsupported_m(rc: np.ndarray, dp: np.ndarray, half_bins: int, resolution_m: float) -> np.ndarray:
    """(K,) longest stretch (m) of each (K, T, 2) pixel polyline whose heading the DP (M, N, N) does not support.

    The polylines should be dense (about 1 px spacing). Each segment is judged at its start cell
    and that cell's 8 neighbours, so that a lane's label width (about 2 px, docs/method.md §3) does not
    leave false gaps where the path crosses another lane.
    """
    bins, n = dp.shape[0], dp.shape[1]
    d = np.diff(rc, axis=1)  # (K, T - 1, 2)
    b = heading_bins(headings(d[..., 0], d[..., 1]), bins)
    cell = np.rint(rc[:, :-1]).astype(np.int64)
    table = window_table(dp, half_bins, 9 * b.size)
    mass = np.zeros(b.shape, dp.dtype)
    for dr, dc in itertools.product((-1, 0, 1), repeat=2):
        flat = np.clip(cell[..., 0] + dr, 0, n - 1) * n + np.clip(cell[..., 1] + dc, 0, n - 1)
        mass = np.maximum(mass, mass_at(dp, half_bins, b, flat, table))
    bad = mass <= (2 * half_bins + 1) / bins + _TOL  # no more than a uniform pmf gives the window
    # run lengths: arc length at a segment's end minus that at the end of the last supported one
    end_m = np.cumsum(np.linalg.norm(d, axis=2), axis=1) * resolution_m
    last_good = np.maximum.accumulate(np.where(bad, 0.0, end_m), axis=1)
    return np.where(bad, end_m - last_good, 0.0).max(axis=1, initial=0.0)
