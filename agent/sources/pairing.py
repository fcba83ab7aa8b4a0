"""Pair each lidar sweep with the detections of the same stamp, and hand the pairs on in stamp order.

A live robot publishes sweeps and detections on two keys (docs/architecture.md, "Key expressions"), usually from two
processes: the detections of a sweep arrive shortly after it, or never (a dropped message, a robot
without a detector). A sweep waits up to `wait_s` for its detections, then goes on without them;
a sweep or detection set older than the last one handed on comes too late and is dropped, so the
odometry always sees increasing stamps.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from replay.schema import Detections, Sweep

log = logging.getLogger(__name__)

MAX_WAITING_DETECTIONS = 64  # detection sets whose sweep has not come (yet); beyond this the oldest go


@dataclass
class PairingStats:
    """What the pairer handed on without its partner or dropped."""

    unpaired: int = 0  # sweeps handed on without detections (none came within wait_s)
    late: int = 0  # sweeps or detection sets older than the last sweep handed on, dropped
    orphans: int = 0  # detection sets whose sweep never came, dropped


class StampPairer:
    """Verbs: `add_sweep`, `add_detections` as messages arrive; `pop` the pairs that are ready, oldest first."""

    def __init__(self, wait_s: float) -> None:
        self._wait_s = wait_s
        self._sweeps: dict[int, tuple[Sweep, float]] = {}  # stamp_ns -> (sweep, deadline on the caller's clock)
        self._detections: dict[int, Detections] = {}  # stamp_ns -> detections
        self._last_ns = -1
        self.stats = PairingStats()

    def __len__(self) -> int:
        """Sweeps waiting for their detections."""
        return len(self._sweeps)

    def add_sweep(self, sweep: Sweep, now_s: float) -> None:
        """A sweep arrived at `now_s` (seconds, any monotonic clock)."""
        if sweep.stamp_ns <= self._last_ns or sweep.stamp_ns in self._sweeps:
            self.stats.late += 1
            log.warning("sweep at %d ns dropped: not newer than the last sweep handed on", sweep.stamp_ns)
            return
        self._sweeps[sweep.stamp_ns] = (sweep, now_s + self._wait_s)

    def add_detections(self, detections: Detections) -> None:
        """A detection set arrived."""
        if detections.stamp_ns <= self._last_ns:
            self.stats.late += 1
            log.warning("detections at %d ns dropped: their sweep was handed on without them", detections.stamp_ns)
            return
        self._detections[detections.stamp_ns] = detections
        if len(self._detections) > MAX_WAITING_DETECTIONS:
            del self._detections[min(self._detections)]
            self.stats.orphans += 1

    def pop(self, now_s: float) -> list[tuple[Sweep, Detections | None]]:
        """Sweeps whose detections came or whose wait is over, in stamp order (a waiting sweep holds back newer)."""
        out = []
        for stamp_ns in sorted(self._sweeps):
            sweep, deadline = self._sweeps[stamp_ns]
            detections = self._detections.pop(stamp_ns, None)
            if detections is None and now_s < deadline:
                break
            if detections is None:
                self.stats.unpaired += 1
            del self._sweeps[stamp_ns]
            out.append((sweep, detections))
            self._last_ns = stamp_ns
        self._forget_older_detections()
        return out

    def _forget_older_detections(self) -> None:
        for stamp_ns in [s for s in self._detections if s <= self._last_ns]:
            del self._detections[stamp_ns]
            self.stats.orphans += 1
