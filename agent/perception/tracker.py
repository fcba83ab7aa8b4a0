"""Vehicle tracker: constant-velocity Kalman tracks in the world frame (docs/architecture.md, stage 4).

Assignment is `scipy.optimize.linear_sum_assignment` on centre distance with a gate. Each matched
detection is also kept in the base frame of the frame that saw it, so a track's path re-anchors
with the pose graph (`agent/perception/trajectories.py` resolves it); moving means it moved more than
`moving_threshold_m` from where it was first seen (docs/method.md §2, Static-vehicle layer).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from core.config import Section
from core.growable import Growable
from replay.schema import Detection

log = logging.getLogger(__name__)


class TrackerConfig(Section):
    """`[agent.tracker]`."""

    min_score: float = Field(0.3, ge=0, le=1)
    gate_m: float = Field(2.5, gt=0)
    accel_sigma_mps2: float = Field(3.0, gt=0)
    position_sigma_m: float = Field(0.3, gt=0)
    confirm_hits: int = Field(3, ge=1)
    max_coast_s: float = Field(1.0, gt=0)
    moving_threshold_m: float = Field(1.0, gt=0)


@dataclass
class Track:
    """One tracked vehicle: world-frame state [x, y, vx, vy] and its matched observations."""

    track_id: int
    label: str
    x: np.ndarray  # (4,) float64 world x, y (m), vx, vy (m/s)
    P: np.ndarray  # (4, 4) covariance
    size_m: np.ndarray  # (3,) last box size
    last_ns: int
    hits: int = 1
    first_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    moving: bool = False
    frames: list[int] = field(default_factory=list)  # frame index of each matched detection
    # (K, 3) box centre in each of those frames' base frame; an array, not a list of rows: turning a long
    # track's list into one for every sample it crossed cost the frame loop a large share of its time
    p_base: Growable = field(default_factory=lambda: Growable((3,)))
    stamps_ns: list[int] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class TrackerStep:
    """Per detection of this frame: its track id (-1 if dropped) and whether that track moves."""

    track_ids: np.ndarray  # (D,) int64
    moving: np.ndarray  # (D,) bool


class Tracker:
    """Verb: `update` with one frame's detections."""

    def __init__(self, cfg: TrackerConfig) -> None:
        self._cfg = cfg
        self._ids = itertools.count()
        self.active: dict[int, Track] = {}
        self.finished: list[Track] = []
        self.births = 0

    def update(self, frame_idx: int, stamp_ns: int, detections: tuple[Detection, ...],
               T_world_lidar: np.ndarray, T_base_lidar: np.ndarray) -> TrackerStep:
        """Predict, associate, correct, start and end tracks; returns the per-detection assignment."""
        keep = [i for i, d in enumerate(detections) if d.score >= self._cfg.min_score]
        c_lidar = np.array([detections[i].center_m for i in keep]).reshape(-1, 3)
        c_world = c_lidar @ T_world_lidar[:3, :3].T + T_world_lidar[:3, 3]
        c_base = c_lidar @ T_base_lidar[:3, :3].T + T_base_lidar[:3, 3]
        tracks = list(self.active.values())
        for t in tracks:
            self._predict(t, stamp_ns)
        rows, cols = self._associate(tracks, c_world[:, :2])
        ids = np.full(len(detections), -1, np.int64)
        for r, c in zip(rows, cols, strict=True):
            t = tracks[r]
            self._correct(t, c_world[c, :2])
            self._observe(t, frame_idx, stamp_ns, c_base[c], detections[keep[c]])
            ids[keep[c]] = t.track_id
        for c in sorted(set(range(len(keep))) - set(cols)):
            t = self._birth(c_world[c, :2], detections[keep[c]], stamp_ns)
            self._observe(t, frame_idx, stamp_ns, c_base[c], detections[keep[c]])
            ids[keep[c]] = t.track_id
        self._expire(stamp_ns)
        moving = np.array([i >= 0 and self._moving(i) for i in ids], bool)
        return TrackerStep(track_ids=ids, moving=moving)

    def shift(self, T_new_old: np.ndarray) -> None:
        """Move every active track by a world-frame correction (after a loop closure)."""
        R, p = T_new_old[:2, :2], T_new_old[:2, 3]
        for t in self.active.values():
            t.x[:2] = R @ t.x[:2] + p
            t.x[2:] = R @ t.x[2:]
            t.first_xy = R @ t.first_xy + p

    def all_tracks(self) -> list[Track]:
        """Finished and active confirmed tracks."""
        return [t for t in self.finished + list(self.active.values()) if t.hits >= self._cfg.confirm_hits]

    def _predict(self, t: Track, stamp_ns: int) -> None:
        dt = (stamp_ns - t.last_ns) * 1e-9
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self._cfg.accel_sigma_mps2**2
        G = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
        t.x = F @ t.x
        t.P = F @ t.P @ F.T + q * G @ G.T
        t.last_ns = stamp_ns

    def _associate(self, tracks: list[Track], xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not tracks or not len(xy):
            return np.zeros(0, int), np.zeros(0, int)
        pred = np.array([t.x[:2] for t in tracks])
        cost = np.linalg.norm(pred[:, None] - xy[None], axis=2)
        big = 1e6
        rows, cols = linear_sum_assignment(np.where(cost <= self._cfg.gate_m, cost, big))
        ok = cost[rows, cols] <= self._cfg.gate_m
        return rows[ok], cols[ok]

    def _correct(self, t: Track, z: np.ndarray) -> None:
        H = np.eye(2, 4)
        S = H @ t.P @ H.T + np.eye(2) * self._cfg.position_sigma_m**2
        K = t.P @ H.T @ np.linalg.inv(S)
        t.x = t.x + K @ (z - H @ t.x)
        t.P = (np.eye(4) - K @ H) @ t.P
        t.hits += 1

    def _birth(self, xy: np.ndarray, det: Detection, stamp_ns: int) -> Track:
        P = np.diag([self._cfg.position_sigma_m**2] * 2 + [10.0**2] * 2)
        t = Track(next(self._ids), det.label, np.r_[xy, 0.0, 0.0], P, np.asarray(det.size_m), stamp_ns,
                  first_xy=xy.copy())
        self.active[t.track_id] = t
        self.births += 1
        return t

    def _observe(self, t: Track, frame_idx: int, stamp_ns: int, c_base: np.ndarray, det: Detection) -> None:
        t.frames.append(frame_idx)
        t.p_base.append(c_base)
        t.stamps_ns.append(stamp_ns)
        t.size_m = np.asarray(det.size_m)
        if np.linalg.norm(t.x[:2] - t.first_xy) > self._cfg.moving_threshold_m:
            t.moving = True

    def _moving(self, track_id: int) -> bool:
        t = self.active.get(track_id)
        return bool(t is not None and t.moving)

    def _expire(self, stamp_ns: int) -> None:
        # tracks coast through short occlusions; matched ones have last_ns == stamp_ns
        stale = [tid for tid, t in self.active.items()
                 if (stamp_ns - t.stamps_ns[-1]) * 1e-9 > self._cfg.max_coast_s]
        for tid in stale:
            t = self.active.pop(tid)
            if t.hits >= self._cfg.confirm_hits:
                self.finished.append(t)
