"""The `Source` protocol every frame source implements, the records it reports, and the run's duration check.

A source yields `Frame`s in order and says what it took, dropped and knows of the world; `agent/pipeline.py`
only calls these verbs and never asks which source it has (docs/architecture.md, "The agent, stage by stage").
A new source is one module under `agent/sources/`, its config section and one line in `agent/sources/factory.py`.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from replay.schema import Frame

if TYPE_CHECKING:
    from agent.samples.builder import LaneTruth

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SourceCounts:
    """The source's counters for metrics.jsonl and the status' `source` entry."""

    frames: int = 0  # taken by the agent
    dropped: int = 0  # lost before the agent took them
    points: int = 0  # in the last frame
    extra: Mapping[str, int] = field(default_factory=dict)  # the source's own counters (zenoh: malformed, ...)

    def to_json(self) -> dict[str, int]:
        """The JSON object: the three shared counters, then the source's own."""
        return {"frames": self.frames, "dropped": self.dropped, "points": self.points, **self.extra}


@dataclass(frozen=True, slots=True)
class SourceSummary:
    """The summary.json entries every source writes; each source's subclass adds its own after these."""

    source: str  # the `[agent] source` name
    frames: int
    dropped_frames: int

    def to_json(self) -> dict[str, object]:
        """The fields as JSON entries, nested records included."""
        return dataclasses.asdict(self)


@runtime_checkable
class Source(Protocol):
    """Verbs: iterate the `Frame`s in order, `close`; `counts`, `summary`, `timing_ms`, `gt_lanes` report."""

    def __iter__(self) -> Iterator[Frame]:
        """The frames in order, until the source ends (or the agent's stop Event, for a live source)."""

    def close(self) -> None:
        """Release what the source holds (a child process, a bus session, files)."""

    def counts(self) -> SourceCounts:
        """The counters so far; safe to call from another thread while the frames are iterated."""

    def summary(self) -> SourceSummary:
        """The summary.json entries that describe the source."""

    def timing_ms(self) -> Mapping[str, float]:
        """The source's own stage times of the last frame, ms; empty when it has none."""

    def gt_lanes(self) -> LaneTruth | None:
        """Ground-truth lanes for samples and evaluation; None when the source has none."""


def reached(stamp_ns: int, duration_s: float | None) -> bool:
    """Whether a frame at stamp_ns is the last of a run of duration_s seconds of sensor time."""
    return duration_s is not None and stamp_ns * 1e-9 >= duration_s - 1e-9
