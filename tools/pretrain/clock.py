"""The chunk's clock: when each stage must stop, and whether a step fits before its deadline.

A step (a drive, the merge, a learner round, the evaluation) is started only when its estimate, the newest
measured one of its kind (persisted in the state, so a later chunk knows it) or a guess before the first,
ends before the deadline: a chunk of H hours ends within H hours.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

from tools.pretrain.state import State

# wall-clock guesses before the first measurement, on a shared 2-core machine
GUESS_S = {
    "drive": 600.0,  # a 120 s lockstep drive (its world built, SLAM, samples), two of them side by side
    "merge": 120.0,  # copying the drives' samples into one store
    "round": 900.0,  # 200 optimiser steps at 128 px and a validation pass
    "evaluate": 900.0,  # tools/evaluate.py on the four evaluation worlds
}


def estimate(state: State, kind: str) -> float:
    """The wall-clock seconds the next step of `kind` will likely take."""
    return state.took_s.get(kind, GUESS_S[kind])


def fits(state: State, kind: str, deadline: float, now: float | None = None) -> bool:
    """Whether a step of `kind` started now would end before `deadline` (time.monotonic())."""
    return (time.monotonic() if now is None else now) + estimate(state, kind) <= deadline


def timed(state: State, kind: str, wall_s: float) -> State:
    """`state` with `wall_s` as the newest measurement of `kind`."""
    return replace(state, took_s=state.took_s | {kind: round(wall_s, 2)})


@dataclass(frozen=True, slots=True)
class Chunk:
    """One `run --hours H`: its start and end (time.monotonic()) and the end of its collection."""

    start: float
    end: float
    collect_until: float

    @classmethod
    def of(cls, hours: float, collect_share: float, now: float | None = None) -> Chunk:
        """The chunk that starts `now` and lasts `hours`, collecting for `collect_share` of it."""
        start = time.monotonic() if now is None else now
        return cls(start, start + hours * 3600, start + collect_share * hours * 3600)

    def collection_until(self, state: State, evaluation_drives: int, workers: int) -> float:
        """When collection must stop: at the end of its share, or earlier where what must follow it would not fit
        (the `evaluation_drives` still missing, `workers` at a time, the merge, one round, the evaluation)."""
        after = math.ceil(evaluation_drives / workers) * estimate(state, "drive")
        after += sum(estimate(state, k) for k in ("merge", "round", "evaluate"))
        return min(self.collect_until, self.end - after)

    def train_until(self, state: State) -> float:
        """When training must stop so that the evaluation (as estimated) still ends in the chunk."""
        return self.end - estimate(state, "evaluate")
