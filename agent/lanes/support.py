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

from agent.lanes.raster import heading_to_bin, pixel_heading

log = logging.getLogger(__name__)

_TOL = 1e-5  # float32 sums of a uniform pmf land on either side of |W| / M


def unsupported_m(rc: np.ndarray, dp: np.ndarray, half_bins: int, resolution_m: float) -> np.ndarray:
    """(K,) longest stretch (m) of each (K, T, 2) pixel polyline whose heading the DP (M, N, N) does not support.

    The polylines should be dense (about 1 px spacing). Each segment is judged at its start cell
    and that cell's 8 neighbours, so that a lane's label width (about 2 px, docs/method.md §3) does not
    leave false gaps where the path crosses another lane.
    """
    bins, n = dp.shape[0], dp.shape[1]
    flat_dp = dp.reshape(bins, -1)
    d = np.diff(rc, axis=1)  # (K, T - 1, 2)
    b = heading_to_bin(pixel_heading(d), bins)
    window = [(b + k) % bins * (n * n) for k in range(-half_bins, half_bins + 1)]
    cell = np.rint(rc[:, :-1]).astype(np.int64)
    mass = np.zeros(b.shape, dp.dtype)
    for dr, dc in itertools.product((-1, 0, 1), repeat=2):
        flat = np.clip(cell[..., 0] + dr, 0, n - 1) * n + np.clip(cell[..., 1] + dc, 0, n - 1)
        mass = np.maximum(mass, sum(flat_dp.ravel()[w + flat] for w in window))
    bad = mass <= len(window) / bins + _TOL  # no more than a uniform pmf gives the window
    # run lengths: arc length at a segment's end minus that at the end of the last supported one
    end_m = np.cumsum(np.linalg.norm(d, axis=2), axis=1) * resolution_m
    last_good = np.maximum.accumulate(np.where(bad, 0.0, end_m), axis=1)
    return np.where(bad, end_m - last_good, 0.0).max(axis=1, initial=0.0)
