"""Run a source in its own thread so producing frame k+1 overlaps processing frame k.

The pipeline uses it for file sources (KITTI), whose reading releases the GIL; the simulator has
its own process instead (`agent/sources/sim/process.py`, issue 3). The queue is bounded: a
consumer that falls behind blocks the producer.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Iterable, Iterator

from replay.schema import Frame

log = logging.getLogger(__name__)

_END = object()


class Prefetch:
    """Verb: iterate the frames of `source`, produced `depth` ahead in a daemon thread."""

    def __init__(self, source: Iterable[Frame], depth: int = 2,
                 is_last: Callable[[Frame], bool] = lambda frame: False) -> None:
        """`is_last(frame)` ends production after that frame (nothing is simulated past a run's end)."""
        self._is_last = is_last
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._produce, args=(source,), name="dslp-source", daemon=True)
        self._thread.start()

    def __iter__(self) -> Iterator[Frame]:
        while (item := self._queue.get()) is not _END:
            yield item
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Stop producing and wait for the thread (a frame in progress is finished first)."""
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._queue.get(timeout=0.1)  # unblock a producer waiting on a full queue
            except queue.Empty:
                pass

    def _produce(self, source: Iterable[Frame]) -> None:
        try:
            for frame in source:
                while not self._stop.is_set():
                    try:
                        self._queue.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set() or self._is_last(frame):
                    return
        except Exception as e:  # handed to the consumer, which raises it in the frame loop
            self._error = e
        finally:
            if not self._stop.is_set():
                self._queue.put(_END)  # after the last frame, or a source that ended or failed
