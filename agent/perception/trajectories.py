"""Tracked paths as polylines: re-anchored through the pose graph, smoothed, cut to a sample.

A path is resolved from its frame anchors each time it is needed, so it follows every loop closure
(docs/architecture.md, stage 3). Sample-frame coordinates follow docs/method.md §1: (x, y) = R(pi/2 - psi)
(p - p_e), x right and y along the ego heading at t_s; headings gain pi/2 - psi.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_coeffs

from agent.slam.poses import yaw_of
from replay.schema import Trajectory

log = logging.getLogger(__name__)

SMOOTH_WINDOW = 7  # vertices (0.7 s at 10 Hz); Savitzky-Golay, order 2
_HALF = SMOOTH_WINDOW // 2
# scipy's savgol_filter(mode="interp") as fixed weights: the centre row inside, the first and last window's
# quadratic fit evaluated at its own vertices at the ends (`scipy.signal.savgol_filter` itself cost more
# per call than the smoothing, once per track and finalised sample)
_WEIGHTS = np.stack([savgol_coeffs(SMOOTH_WINDOW, 2, pos=k, use="dot") for k in range(SMOOTH_WINDOW)])


@dataclass(frozen=True, slots=True)
class WorldPath:
    """A path in the world frame with per-vertex time and heading."""

    track_id: int  # -1 = ego
    label: str
    stamps_ns: np.ndarray  # (K,) int64
    xy_m: np.ndarray  # (K, 2) float64 world
    heading_rad: np.ndarray  # (K,) float64 world, CCW from +x


def ego_path(stamps_ns: np.ndarray, T_world_base: np.ndarray) -> WorldPath:
    """The robot's own path from its (F, 4, 4) optimised poses."""
    yaw = np.arctan2(T_world_base[:, 1, 0], T_world_base[:, 0, 0])
    return WorldPath(-1, "ego", np.asarray(stamps_ns, np.int64), T_world_base[:, :2, 3].copy(), yaw)


def track_path(track_id: int, label: str, stamps_ns: list[int], frames: list[int], p_base: np.ndarray,
               T_world_base: np.ndarray) -> WorldPath:
    """A tracked vehicle's path: each observation through its frame's current pose, smoothed."""
    T = T_world_base[np.asarray(frames)]
    xy = (np.einsum("kij,kj->ki", T[:, :3, :3], p_base) + T[:, :3, 3])[:, :2]
    if len(xy) >= SMOOTH_WINDOW:
        xy = _smooth(xy)
    return WorldPath(track_id, label, np.asarray(stamps_ns, np.int64), xy, _headings(xy))


def _smooth(xy: np.ndarray) -> np.ndarray:
    """(K, 2) Savitzky-Golay smoothed, K >= SMOOTH_WINDOW: what savgol_filter(xy, SMOOTH_WINDOW, 2, axis=0) gives."""
    out = np.empty_like(xy)
    windows = np.lib.stride_tricks.sliding_window_view(xy, SMOOTH_WINDOW, axis=0)  # (K - W + 1, 2, W)
    out[_HALF:len(xy) - _HALF] = windows @ _WEIGHTS[_HALF]
    out[:_HALF] = _WEIGHTS[:_HALF] @ xy[:SMOOTH_WINDOW]
    out[len(xy) - _HALF:] = _WEIGHTS[SMOOTH_WINDOW - _HALF:] @ xy[-SMOOTH_WINDOW:]
    return out


def _headings(xy: np.ndarray) -> np.ndarray:
    """Heading of each vertex along the polyline (central differences)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def to_sample(path: WorldPath, T_world_sample: np.ndarray, stamp_ns: int, t0_ns: int, t1_ns: int,
              half_extent_m: float) -> list[Trajectory]:
    """The parts of `path` inside [t0, t1] and the square canvas around the sample pose, as records.

    Each run inside the square keeps one vertex beyond each edge, so the edge crossing can be cut
    exactly later (docs/method.md §3, polyline preparation).
    """
    sel = (path.stamps_ns >= t0_ns) & (path.stamps_ns <= t1_ns)
    if sel.sum() < 2:
        return []
    psi = yaw_of(T_world_sample)
    c, s = np.cos(np.pi / 2 - psi), np.sin(np.pi / 2 - psi)
    d = path.xy_m[sel] - T_world_sample[:2, 3]
    xy = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], 1)
    heading = np.mod(path.heading_rad[sel] + np.pi / 2 - psi, 2 * np.pi)
    t_s = (path.stamps_ns[sel] - stamp_ns) * 1e-9
    inside = np.all(np.abs(xy) <= half_extent_m, axis=1)
    keep = inside | np.r_[inside[1:], False] | np.r_[False, inside[:-1]]
    out = []
    for run in _runs(keep):
        if len(run) >= 2:
            out.append(Trajectory(
                track_id=path.track_id, label=path.label, xy_m=xy[run].astype(np.float32),
                t_s=t_s[run].astype(np.float32), heading_rad=heading[run].astype(np.float32)))
    return out


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the consecutive True runs of a boolean mask."""
    idx = np.nonzero(mask)[0]
    if not len(idx):
        return []
    return np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1)
