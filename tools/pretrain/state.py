"""The recipe's state in the cache directory, and the stage machine that advances it.

One JSON file, replaced atomically after every step a stage reports, so a run killed at any moment
loses at most the step in progress. A stage says whether it is done and, when not, advances the state
step by step (yielding each new state) until it is done or its next step would not finish before its
deadline: then it raises NoTimeLeft and the chunk ends there (tools/pretrain/chunk.py).
"""

from __future__ import annotations

import json
import logging
import math
import os
import resource
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from core.errors import DslpError

log = logging.getLogger(__name__)

STATE_FILE = "state.json"


class PretrainError(DslpError):
    """The recipe cannot go on; the message says what to do."""


class NoTimeLeft(Exception):  # noqa: N818 (a signal, not an error)
    """A stage's next step would not finish before its deadline: the chunk ends here, its state saved."""


@dataclass(frozen=True, slots=True)
class State:
    """Where the recipe stands."""

    drives: dict[str, int] = field(default_factory=dict)  # finished training drive -> its samples
    failed: tuple[str, ...] = ()  # training drives that failed (skipped; their logs say why)
    merged: tuple[str, ...] = ()  # the drives the merged store holds
    rounds: int = 0  # learner rounds trained in this cache
    steps: int = 0  # optimiser steps behind the newest checkpoint, over the whole lineage
    took_s: dict[str, float] = field(default_factory=dict)  # newest wall-clock per step kind (clock.py)
    converged: bool = False  # the validation curve flattened (or max_steps), on the store of `merged`
    curve_from: int = 0  # the first round on the store of `merged`: convergence is judged from there
    evaluation: dict[str, Any] = field(default_factory=dict)  # version, score, per world (scoring.py)
    ship: dict[str, Any] = field(default_factory=dict)  # the decision on the evaluated version (ship.py)
    milestones: dict[str, Any] = field(default_factory=dict)  # samples milestone -> first evaluation past it
    base: dict[str, Any] = field(default_factory=dict)  # the shipped lineage this cache continues (lineage.py)
    synced_sha: str = ""  # sha256 of the shipped prior this cache last started from or shipped ("" for none)
    chunks: int = 0  # chunks run on this cache
    chunk_collected: bool = False  # this chunk's collection is over (its share of the chunk, or not needed)
    chunk_trained: bool = False  # this chunk's training is over (the time left is the evaluation's)
    cpu_s: float = 0.0  # CPU-seconds of every run on this cache, children included
    wall_s: float = 0.0

    @property
    def samples(self) -> int:
        """Samples of the finished training drives."""
        return sum(self.drives.values())


def load_state(cache: Path) -> State:
    """The state in `cache` (a fresh one if there is none)."""
    path = cache / STATE_FILE
    if not path.exists():
        return State()
    try:
        data = json.loads(path.read_text())
        return State(**{**data, "failed": tuple(data["failed"]), "merged": tuple(data["merged"])})
    except (ValueError, TypeError, KeyError) as e:
        raise PretrainError(f"{path} is not a recipe state ({e}): move it away to start the recipe afresh") from None


def save_state(cache: Path, state: State) -> None:
    """Replace the state file atomically (temp file, fsync, rename)."""
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".{STATE_FILE}.tmp"
    with open(tmp, "w") as f:
        f.write(json.dumps(asdict(state), indent=1))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, cache / STATE_FILE)


@dataclass(frozen=True, slots=True)
class Stage:
    """One stage: `done(state)`, and `advance(state, deadline)` yielding each new state as it gets there."""

    name: str
    done: Callable[[State], bool]
    advance: Callable[[State, float], Iterator[State]]  # deadline: time.monotonic() to stop by
    until: float = math.inf  # the stage's own deadline (time.monotonic()), when earlier than the chunk's


def cpu_s() -> float:
    """CPU-seconds of this process and its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def next_stage(stages: Sequence[Stage], state: State) -> Stage | None:
    """The first stage not done, or None when the recipe is complete."""
    return next((s for s in stages if not s.done(state)), None)


class Meter:
    """CPU and wall-clock time spent since the previous reading."""

    def __init__(self) -> None:
        self._cpu, self._wall = cpu_s(), time.monotonic()

    def charge(self, new: State, saved: State) -> State:
        """`new` with the saved state's totals plus the time since the previous charge."""
        now_cpu, now_wall = cpu_s(), time.monotonic()
        cpu, wall = now_cpu - self._cpu, now_wall - self._wall
        self._cpu, self._wall = now_cpu, now_wall
        return replace(new, cpu_s=round(saved.cpu_s + cpu, 2), wall_s=round(saved.wall_s + wall, 2))


def run_stages(stages: Sequence[Stage], cache: Path, deadline: float) -> State:
    """Advance the recipe in `cache` stage by stage until every stage is done, `deadline` passes or a stage's
    next step would not fit; the final state."""
    state, meter = load_state(cache), Meter()
    while time.monotonic() < deadline and (stage := next_stage(stages, state)) is not None:
        log.info("stage %s", stage.name)
        before = state
        try:
            for new in stage.advance(state, min(deadline, stage.until)):
                state = meter.charge(new, state)
                save_state(cache, state)
        except NoTimeLeft as e:
            log.info("stage %s: %s; the chunk ends here", stage.name, e)
            return state
        if _same_work(state, before) and not stage.done(state) and time.monotonic() < deadline:
            raise PretrainError(f"stage {stage.name} made no progress; see the logs in {cache}")
    return state


def _same_work(a: State, b: State) -> bool:
    return replace(a, cpu_s=0.0, wall_s=0.0) == replace(b, cpu_s=0.0, wall_s=0.0)
