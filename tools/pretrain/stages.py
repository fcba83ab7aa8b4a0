"""The stages of one chunk in order, each bound to one job and the chunk's clock (tools/pretrain/state.py runs them)."""

from __future__ import annotations

import functools

from tools.pretrain import drives, scoring, ship, training
from tools.pretrain.clock import Chunk
from tools.pretrain.job import Job
from tools.pretrain.state import Stage


def stages(job: Job, chunk: Chunk) -> list[Stage]:
    """collect (its share of the chunk) -> evaluation drives -> merge -> train -> evaluate -> ship."""
    collect = functools.partial(drives.collect_training, chunk=chunk)
    steps = (("collect", drives.collected, collect, chunk.collect_until),
             ("evaluation drives", drives.evaluation_collected, drives.collect_evaluation, chunk.end),
             ("merge", drives.merged, drives.merge_training, chunk.end),
             ("train", training.trained, functools.partial(training.train, chunk=chunk), chunk.end),
             ("evaluate", scoring.evaluated, scoring.evaluate, chunk.end),
             ("ship", ship.shipped, ship.ship, chunk.end))
    return [Stage(name, functools.partial(done, job), functools.partial(advance, job), until)
            for name, done, advance, until in steps]
