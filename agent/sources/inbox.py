"""The bounded hand-over from zenoh's callback threads to the thread that decodes sensor messages.

A zenoh subscriber's default FIFO blocks the publisher once full, and a `RingChannel` drops without
telling anyone (docs/libraries.md §1); here each kind of message has its own bound and every message that
finds its kind full is counted, so "frames the agent could not take" is a number. Detection
sets are small and may wait `DETECTIONS_PER_SWEEP` times as many: with equal bounds a full inbox
kept sweeps whose detections it had just dropped (a realtime run lost the truth of those frames).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable

import zenoh

log = logging.getLogger(__name__)

LIDAR = "lidar"
DETECTIONS = "detections"
DETECTIONS_PER_SWEEP = 4


class Inbox:
    """Verbs: `callback(kind)` for a subscriber; `take` the oldest raw message (kind, payload bytes)."""

    def __init__(self, bound: int) -> None:
        """`bound`: sweeps that may wait; detection sets may wait DETECTIONS_PER_SWEEP times as many."""
        self._bound = {LIDAR: bound, DETECTIONS: DETECTIONS_PER_SWEEP * bound}
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._lock = threading.Lock()
        self._held = {LIDAR: 0, DETECTIONS: 0}
        self.dropped = {LIDAR: 0, DETECTIONS: 0}  # messages that found their kind's bound reached

    def callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        """A zenoh subscriber callback that files PUT samples under `kind` (it runs on a zenoh thread: tiny)."""
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self.offer(kind, sample.payload.to_bytes())
        return on_sample

    def offer(self, kind: str, blob: bytes) -> None:
        """Keep the message unless `bound` of its kind wait already; then count it as dropped."""
        with self._lock:
            if self._held[kind] >= self._bound[kind]:
                self.dropped[kind] += 1
                if self.dropped[kind] % 100 == 1:
                    log.warning("%s message dropped: %d wait already (%d dropped so far)", kind, self._bound[kind],
                                self.dropped[kind])
                return
            self._held[kind] += 1
        self._queue.put((kind, blob))

    def take(self, timeout_s: float) -> tuple[str, bytes] | None:
        """The oldest message, or None after `timeout_s` without one."""
        try:
            kind, blob = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None
        with self._lock:
            self._held[kind] -= 1
        return kind, blob
