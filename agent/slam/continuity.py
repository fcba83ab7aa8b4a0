"""Pose continuity as a contract: between two frames a vehicle moves no faster and turns no quicker than it can.

Every frame's odometry pose (and, in simulation, its ground-truth pose) is checked against the physical
limits of `[agent.continuity]`, and a registration that kiss-icp's own outputs call failed (`OdometryHealth`,
judged in agent/slam/odometry.py, which restarts its local map there) counts as a jump too.
A pose that breaks them is a jump: a teleported simulator ego, a registration that failed. The run is
split there into segments, and nothing that needs one consistent frame spans two of them: no loop
closure, no sample, no trajectory metric (docs/architecture.md, "The agent, stage by stage").
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from agent.slam.odometry import OdometryHealth
from agent.slam.poses import yaw_of
from core.config import Section

log = logging.getLogger(__name__)


class ContinuityConfig(Section):
    """`[agent.continuity]`: the limits a vehicle's pose keeps from one frame to the next."""

    max_speed_mps: float = Field(50.0, gt=0)
    max_yaw_rate_rad_s: float = Field(2.0, gt=0)
    slack_m: float = Field(0.5, ge=0)
    slack_rad: float = Field(0.1, ge=0)


@dataclass(frozen=True, slots=True)
class Jump:
    """Where a run was split: the first frame of the new segment and what broke."""

    stamp_ns: int
    what: str  # "odometry" | "truth" | "registration"
    reason: str

    def to_json(self) -> dict[str, object]:
        """The jump as a JSON object."""
        return {"stamp_ns": self.stamp_ns, "what": self.what, "reason": self.reason}


class PoseLimits:
    """Verb: `check` one pose against the last one; returns why it jumped, or None."""

    def __init__(self, cfg: ContinuityConfig) -> None:
        self._cfg = cfg
        self._last: tuple[int, np.ndarray] | None = None

    def check(self, stamp_ns: int, T_world_base: np.ndarray) -> str | None:
        """Why the motion since the last pose is impossible, or None; the pose becomes the last one."""
        last, self._last = self._last, (stamp_ns, T_world_base)
        if last is None:
            return None
        dt_s = max((stamp_ns - last[0]) * 1e-9, 0.0)
        dist_m = float(np.linalg.norm(T_world_base[:3, 3] - last[1][:3, 3]))
        turn = abs(math.remainder(yaw_of(T_world_base) - yaw_of(last[1]), 2 * math.pi))
        c = self._cfg
        if dist_m > c.max_speed_mps * dt_s + c.slack_m:
            return f"moved {dist_m:.1f} m in {dt_s:.2f} s (max_speed_mps {c.max_speed_mps:g})"
        if turn > c.max_yaw_rate_rad_s * dt_s + c.slack_rad:
            return f"turned {math.degrees(turn):.0f} deg in {dt_s:.2f} s (max_yaw_rate_rad_s {c.max_yaw_rate_rad_s:g})"
        return None


class Continuity:
    """Verb: `check` each frame's poses; a jump starts a new segment (`segment`), and is kept in `jumps`."""

    def __init__(self, cfg: ContinuityConfig) -> None:
        self._cfg = cfg
        self._odometry = PoseLimits(cfg)
        self._truth = PoseLimits(cfg)
        self.jumps: list[Jump] = []
        self.segment = 0

    def check(self, stamp_ns: int, T_odom_base: np.ndarray, health: OdometryHealth | None,
              T_truth: np.ndarray | None) -> Jump | None:
        """The frame's jump, if any of its poses broke the limits (each pose is checked every frame)."""
        found = [("odometry", self._odometry.check(stamp_ns, T_odom_base)),
                 ("registration", health.failed or None if health is not None else None),
                 ("truth", self._truth.check(stamp_ns, T_truth) if T_truth is not None else None)]
        broken = [(what, why) for what, why in found if why is not None]
        if not broken:
            return None
        jump = Jump(stamp_ns, broken[0][0], "; ".join(f"{what}: {why}" for what, why in broken))
        self.jumps.append(jump)
        self.segment += 1
        log.warning("pose jump at %.1f s, segment %d starts: %s", stamp_ns * 1e-9, self.segment, jump.reason)
        return jump
