"""The source thread: frames arrive in order, production stops after the last one, errors reach the loop."""

import pytest

from agent.prefetch import Prefetch
from replay.errors import SensorError


class Counter:
    """A source of integers that records how many it produced."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.produced = 0
        self._fail_at = fail_at

    def __iter__(self):
        while True:
            if self.produced == self._fail_at:
                raise SensorError("sensor gone")
            self.produced += 1
            yield self.produced - 1


def test_frames_in_order_and_nothing_past_the_last() -> None:
    src = Counter()
    frames = Prefetch(src, depth=2, is_last=lambda k: k == 9)
    assert list(frames) == list(range(10))
    frames.close()
    assert src.produced == 10


def test_close_stops_an_endless_source() -> None:
    src = Counter()
    frames = Prefetch(src, depth=2)
    for k in frames:
        if k == 3:
            break
    frames.close()
    assert 4 <= src.produced <= 4 + 3  # at most the queue depth and the frame in hand beyond


def test_a_source_error_is_raised_in_the_consumer() -> None:
    frames = Prefetch(Counter(fail_at=5))
    with pytest.raises(SensorError, match="sensor gone"):
        list(frames)
    frames.close()
