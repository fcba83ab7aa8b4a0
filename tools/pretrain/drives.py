"""The collect stages: new training towns in parallel for the chunk's share of its time (while the lineage is
short of the target sample count), the evaluation drives, and the merge of the training drives into one store.

Drives are tools/experiments/collect.py's (`dslp-agent run --pace lockstep --no-learner`, rare inference, a
private bus, cached by their summary.json): a drive killed half-way has none and is driven again.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import replace

from replay.config import ReplayConfig
from tools.experiments.collect import collect, merge
from tools.experiments.plan import Town
from tools.experiments.rows import store_stats
from tools.pretrain.clock import Chunk, estimate, fits, timed
from tools.pretrain.job import Job
from tools.pretrain.lineage import Lineage, lineage
from tools.pretrain.plan import EVALUATION, towns_after
from tools.pretrain.state import NoTimeLeft, PretrainError, State

log = logging.getLogger(__name__)

GUESS_SAMPLES = 100  # samples per drive assumed before the first one finished


def drive(town: Town, job: Job) -> tuple[int, float]:
    """Drive `town` unless its drive is cached; its sample count and the drive's wall-clock seconds."""
    run_dir, step = collect(town, job.recipe.profile(), job.cache)
    return store_stats(run_dir / "replay")["count"], step.wall_s


def in_parallel(towns: Iterator[Town], job: Job,
                more: Callable[[int], bool]) -> Iterator[tuple[Town, tuple[int, float] | None]]:
    """Drive `towns` in order, `job.workers` at a time, while `more(running)` says to start another;
    (town, (samples, wall-clock seconds), or None where the drive failed) as each finishes."""
    running: dict[Future, Town] = {}
    with ThreadPoolExecutor(job.workers) as pool:
        while True:
            while len(running) < job.workers and more(len(running)) and (town := next(towns, None)) is not None:
                running[pool.submit(drive, town, job)] = town
            if not running:
                return
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                town = running.pop(future)
                try:
                    result = future.result()
                except RuntimeError as e:  # the drive's exit status and log tail (tools/experiments/shell.py)
                    log.warning("drive %s failed: %s", town.name, e)
                    result = None
                yield town, result


def collect_training(job: Job, state: State, deadline: float, *, chunk: Chunk) -> Iterator[State]:
    """Drive the plan's towns after the lineage's while a drive fits in the chunk's collection time and the
    lineage is short of the target; a state per finished drive (a failed one is skipped), then one that closes
    this chunk's collection.

    Past the target a cache without data (a fresh machine) still collects its share: training needs data.
    """
    target, base = job.recipe.target_samples, Lineage.of(state.base)
    towns = (t for t in towns_after(job.recipe, base.towns) if t.name not in {*state.drives, *state.failed})
    for_target = lineage(state).samples < target or bool(state.drives)
    missing = sum(not _evaluation_driven(job, t) for t in EVALUATION)
    deadline = min(deadline, chunk.collection_until(state, missing, job.workers))

    def more(running: int) -> bool:
        return another_drive(state, running, target if for_target else None, deadline)

    for town, result in in_parallel(towns, job, more):
        if result is None:
            state = replace(state, failed=(*state.failed, town.name))
            _give_up_if_broken(state)
        else:
            state = timed(replace(state, drives=state.drives | {town.name: result[0]}), "drive", result[1])
        log.info("%d of %d samples in the lineage, %d drives in this cache", lineage(state).samples, target,
                 len(state.drives))
        yield state
    yield replace(state, chunk_collected=True)


def another_drive(state: State, running: int, target: int | None, deadline: float, now: float | None = None) -> bool:
    """Whether to start another drive beside `running` ones: it fits before `deadline`, and what the running
    ones will likely bring leaves the lineage short of `target` (None: collect while drives fit)."""
    per_drive = state.samples / len(state.drives) if state.drives else GUESS_SAMPLES
    short = target is None or lineage(state).samples + per_drive * running < target
    return short and fits(state, "drive", deadline, now)


def _give_up_if_broken(state: State) -> None:
    if len(state.failed) >= 3 and len(state.failed) > len(state.drives):
        raise PretrainError(f"{len(state.failed)} of {len(state.failed) + len(state.drives)} drives failed "
                            f"({', '.join(state.failed[-3:])}): read their logs beside the drives and fix the "
                            "simulator set-up (pip install -e '.[sim]')")


def collected(job: Job, state: State) -> bool:
    """Whether this chunk's collection is over."""
    return state.chunk_collected


def collect_evaluation(job: Job, state: State, deadline: float) -> Iterator[State]:
    """Drive the evaluation worlds (never merged into the training store; a fresh machine drives them again)
    while a drive fits before the evaluation's time at the end of the chunk; a state per drive (its timing)."""
    until = deadline - estimate(state, "evaluate")
    todo = (t for t in EVALUATION if not _evaluation_driven(job, t))

    def more(_running: int) -> bool:  # by the newest drive's time
        return fits(state, "drive", until)

    for town, result in in_parallel(todo, job, more):
        if result is None:
            raise PretrainError(f"the evaluation drive {town.name} failed: read {job.drives / town.name}.log")
        state = timed(state, "drive", result[1])
        yield state
    if not evaluation_collected(job, state):
        raise NoTimeLeft(f"the next evaluation drive (~{estimate(state, 'drive'):.0f} s) would not finish in time")


def evaluation_collected(job: Job, _state: State) -> bool:
    """Whether every evaluation world has its finished drive (its summary and its step record, as collect wants)."""
    return all(_evaluation_driven(job, t) for t in EVALUATION)


def _evaluation_driven(job: Job, town: Town) -> bool:
    return (job.drives / town.name / "summary.json").exists() and (job.drives / f"{town.name}.json").exists()


def merge_training(job: Job, state: State, deadline: float) -> Iterator[State]:
    """Merge every finished training drive into job.store (again from scratch when drives were added), when
    the merge (as estimated) leaves time for the evaluation."""
    if not fits(state, "merge", deadline - estimate(state, "evaluate")):
        raise NoTimeLeft(f"the merge (~{estimate(state, 'merge'):.0f} s) would leave no time for the evaluation")
    names, t0 = tuple(sorted(state.drives)), time.monotonic()
    partial = job.cache / "store.partial"
    shutil.rmtree(partial, ignore_errors=True)
    # room for every sample: nothing may be evicted from the recipe's data
    cfg = ReplayConfig(capacity_samples=max(ReplayConfig().capacity_samples, 2 * state.samples))
    merge([job.drives / n / "replay" for n in names], partial, cfg)
    shutil.rmtree(job.store, ignore_errors=True)
    partial.rename(job.store)
    # more data: training goes on from its newest checkpoint until the curve flattens on it too
    yield timed(replace(state, merged=names, converged=False, curve_from=state.rounds), "merge",
                time.monotonic() - t0)


def merged(job: Job, state: State) -> bool:
    """Whether the store holds exactly the finished training drives (nothing to merge without any)."""
    return not state.drives or (state.merged == tuple(sorted(state.drives)) and (job.store / "data.mdb").exists())
