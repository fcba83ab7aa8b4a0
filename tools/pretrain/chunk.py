"""One chunk of the recipe (`run --hours H`): it ends with a trained, evaluated and, when better, shipped prior.

A chunk collects new towns for `collect_share` of its time, drives the evaluation worlds unless this cache has
them, merges, trains until the evaluation (as estimated) is all that still fits, evaluates and ships
(tools/pretrain/stages.py). Each stage stops before a step that would overrun (tools/pretrain/clock.py), so
the chunk ends within H hours; killed, the next chunk goes on from the saved state and the cache's newest
checkpoint. On a fresh machine the cache starts from the shipped prior's lineage (tools/pretrain/lineage.py).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, replace
from pathlib import Path

from tools.pretrain.clock import Chunk
from tools.pretrain.job import Job
from tools.pretrain.lineage import complete, shipped_lineage
from tools.pretrain.stages import stages
from tools.pretrain.state import STATE_FILE, State, load_state, run_stages, save_state

log = logging.getLogger(__name__)


def begin_chunk(job: Job, state: State) -> State:
    """`state` at the start of a new chunk: on the shipped lineage, its chunk flags cleared."""
    base, sha = shipped_lineage(job.package_dir)
    if state.chunks and state.synced_sha != sha:  # shipped from elsewhere since: this cache's lineage is stale
        stale = f"stale{int(time.time())}"
        log.warning("the shipped prior (sha256 %s) is not the one this cache last started from or shipped: "
                    "its state and checkpoints move to *.%s, and it continues the shipped lineage",
                    sha[:12] or "none", stale)
        _move_aside(job.cache / STATE_FILE, stale)
        _move_aside(job.learner, stale)
        state = State(took_s=state.took_s)  # the drives stay cached by their summaries; the timings hold
    if not state.chunks:
        state = replace(state, base=asdict(base), synced_sha=sha, steps=max(state.steps, base.steps))
        if base.towns:
            log.info("continuing the shipped lineage: %d towns, %d samples, %d steps, %.2f CPU-hours in %d chunks",
                     len(base.towns), base.samples, base.steps, base.cpu_hours, base.chunks)
    return replace(state, chunks=state.chunks + 1, chunk_collected=False, chunk_trained=False)


def _move_aside(path: Path, suffix: str) -> None:
    if path.exists():
        path.rename(path.with_name(f"{path.name}.{suffix}"))


def run_chunk(job: Job, hours: float, now: float | None = None) -> State:
    """Run one chunk of at most `hours` in job.cache; the final state (unchanged when the recipe is complete)."""
    state = load_state(job.cache)
    if complete(job, state) or hours <= 0:
        return state
    chunk = Chunk.of(hours, job.recipe.collect_share, now)
    state = begin_chunk(job, state)
    save_state(job.cache, state)
    log.info("chunk %d: %.2f h, collecting for %.0f min", state.chunks, hours, (chunk.collect_until - chunk.start) / 60)
    return run_stages(stages(job, chunk), job.cache, chunk.end)
