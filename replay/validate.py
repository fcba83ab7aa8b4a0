"""Whether a decoded `Sample` makes sense: what the daemon checks before storing and `dslp-replay verify` re-checks.

The codec already guarantees each array's dtype and the axes its annotation fixes; here go the rules across
fields: finite poses, times and coordinates, a positive finite resolution, one grid size N over every
layer, one length K over each trajectory's arrays, no zero-size array, identifiers that match their
patterns exactly and keys that fit LMDB's key limit (replay/layout.py `MAX_KEY_BYTES`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from replay.layout import MAX_KEY_BYTES, region_key, sample_key
from replay.schema import LAYERS, Sample

ROBOT_ID = re.compile(r"[A-Za-z0-9_\-]{1,64}")  # fullmatch: no '/', no NUL, no trailing newline
REGION = re.compile(r"[A-Za-z0-9_.\-]{1,128}(/[A-Za-z0-9_.\-]{1,128})?")  # "run120/3_-1" (region_of), or "3_-1"
LABEL = re.compile(r"[a-z_]{1,32}")  # Trajectory.label: "ego", "car", ...
LANE_ID = re.compile(r"[!-~]{1,256}")  # the simulator's lane ids: printable ASCII, no spaces
_MAX_INT = 2**63  # seqs, stamps and track ids travel as int64
_ROT_ATOL = 1e-3  # how far from orthonormal a pose's rotation may be (float32 round trips stay far inside)


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a sample is refused: a short reason (the counter's name) and what was wrong."""

    reason: str  # "bad_id" | "bad_key" | "non_finite" | "bad_pose" | "bad_resolution" | "bad_shape" | "empty"
    detail: str


def refusal(s: Sample) -> Refusal | None:
    """The first rule `s` breaks, or None when it may be stored."""
    for check in (_ids, _keys, _scalars, _pose, _layers, _trajectories, _lanes):
        if (found := check(s)) is not None:
            return found
    return None


def _ids(s: Sample) -> Refusal | None:
    if not isinstance(s.robot_id, str) or not ROBOT_ID.fullmatch(s.robot_id):
        return Refusal("bad_id", f"robot id {s.robot_id!r:.80} does not match {ROBOT_ID.pattern}")
    if not isinstance(s.region, str) or not REGION.fullmatch(s.region):
        return Refusal("bad_id", f"region {s.region!r:.80} ({len(str(s.region))} chars) does not match "
                                 f"{REGION.pattern}")
    for tr in s.trajectories:
        if not LABEL.fullmatch(tr.label):
            return Refusal("bad_id", f"trajectory label {tr.label!r:.40} does not match {LABEL.pattern}")
    for lane in s.gt_lanes:
        for name in (lane.lane_id, *lane.successors):
            if not LANE_ID.fullmatch(name):
                return Refusal("bad_id", f"lane id {name!r:.40} does not match {LANE_ID.pattern}")
    return None


def _keys(s: Sample) -> Refusal | None:
    if not 0 <= s.seq < _MAX_INT:
        return Refusal("bad_key", f"seq {s.seq} is outside 0..2^63-1")
    longest = len(region_key(s.region, sample_key(s.robot_id, s.seq)))
    if longest > MAX_KEY_BYTES:
        return Refusal("bad_key", f"its region index key is {longest} bytes, over LMDB's {MAX_KEY_BYTES}")
    return None


def _scalars(s: Sample) -> Refusal | None:
    if not 0 <= s.stamp_ns < _MAX_INT:
        return Refusal("non_finite", f"stamp_ns {s.stamp_ns} is outside 0..2^63-1")
    if not (isinstance(s.resolution_m, float | int) and math.isfinite(s.resolution_m) and s.resolution_m > 0):
        return Refusal("bad_resolution", f"resolution_m {s.resolution_m!r} is not a positive finite number")
    for tr in s.trajectories:
        if not -_MAX_INT <= tr.track_id < _MAX_INT:
            return Refusal("bad_key", f"track id {tr.track_id} is outside int64")
    return None


def _pose(s: Sample) -> Refusal | None:
    T = s.T_world_sample
    if not np.isfinite(T).all():
        return Refusal("non_finite", "T_world_sample has NaN or infinite entries")
    R = T[:3, :3]
    if not (np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]) and np.allclose(R @ R.T, np.eye(3), atol=_ROT_ATOL)
            and np.linalg.det(R) > 0):
        return Refusal("bad_pose", "T_world_sample is not a rigid transform (rotation and translation)")
    return None


def _layers(s: Sample) -> Refusal | None:
    n = s.present.shape[-1]
    if n == 0:
        return Refusal("empty", "the BEV layers have zero size")
    want = {"present": (len(LAYERS), n, n), "full": (len(LAYERS), n, n), "present_count": (n, n), "full_count": (n, n),
            "static_vehicles": (n, n)}
    for name, shape in want.items():
        if getattr(s, name).shape != shape:
            return Refusal("bad_shape", f"{name} is {getattr(s, name).shape}, the grid needs {shape}")
    return None


def _trajectories(s: Sample) -> Refusal | None:
    for i, tr in enumerate(s.trajectories):
        k = len(tr.xy_m)
        if k == 0:
            return Refusal("empty", f"trajectory {i} has no points")
        if tr.t_s.shape != (k,) or tr.heading_rad.shape != (k,):
            return Refusal("bad_shape", f"trajectory {i}: xy_m has {k} points, t_s {tr.t_s.shape}, "
                                        f"heading_rad {tr.heading_rad.shape}")
        if not (np.isfinite(tr.xy_m).all() and np.isfinite(tr.t_s).all() and np.isfinite(tr.heading_rad).all()):
            return Refusal("non_finite", f"trajectory {i} has NaN or infinite values")
    return None


def _lanes(s: Sample) -> Refusal | None:
    for i, lane in enumerate(s.gt_lanes):
        if len(lane.xy_m) == 0:
            return Refusal("empty", f"ground-truth lane {i} has no points")
        if not np.isfinite(lane.xy_m).all():
            return Refusal("non_finite", f"ground-truth lane {i} has NaN or infinite coordinates")
    return None
