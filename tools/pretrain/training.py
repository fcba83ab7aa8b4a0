"""The train stage: offline α_IB training on the merged store in learner rounds, while a round fits before the
chunk's evaluation, until the validation curve flattens.

Each round is `python -m learner.cli --exit --no-bus --steps K` on job.store: it resumes from the newest version
in job.learner/weights (weights and Adam state: the checkpoint), validates on the held-out places of the
training towns (learner/split.py) and, with `publish = "always"`, writes the next version (docs/method.md §7).
Its own seed per round draws fresh batches and augmentation. A cache without a checkpoint (a fresh machine)
starts from the shipped prior (`--init`, learner/init.py: its half-precision weights as float32, Adam afresh),
else from an untrained net.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

from agent.weights.prior import MANIFEST_NAME
from core.config import dump_toml, load
from learner.config import LearnerSettings
from learner.split import SpatialSplit
from learner.weights import WeightsDir
from replay.store import ReplayReader
from tools.experiments.shell import run_step
from tools.pretrain.clock import Chunk, estimate, fits, timed
from tools.pretrain.job import Job
from tools.pretrain.plan import Recipe
from tools.pretrain.state import PretrainError, State

log = logging.getLogger(__name__)


def learner_toml(job: Job, round_no: int) -> str:
    """The resolved learner config of one round (a misspelt recipe key fails here, before anything trains)."""
    overrides: dict[str, Any] = {"learner.seed": job.recipe.plan_seed + 1000 * round_no} | job.recipe.learner
    return dump_toml(load(LearnerSettings, None, overrides))


def curve(job: Job) -> list[dict]:
    """Per round: step, validation loss and the version it published (the learner's metrics.jsonl)."""
    path = job.learner / "metrics.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    return [{"step": x["step"], "val_loss": x["val"].get("loss"), "published": x.get("published"),
             "graph_geo_f1": x["val"].get("graph_geo_f1")} for x in lines]


def flattened(points: list[dict], recipe: Recipe) -> bool:
    """No validation loss of the last `patience` rounds improved on the best before them by `min_improvement`."""
    losses = [p["val_loss"] for p in points if p["val_loss"] is not None]
    if len(losses) <= recipe.patience:
        return False
    best_before = min(losses[: -recipe.patience])
    return min(losses[-recipe.patience:]) > best_before * (1 - recipe.min_improvement)


def best_version(job: Job, since: int = 0) -> int | None:
    """The published version with the lowest validation loss from round `since` on (the rounds on one store:
    their validation sets are the same), or None without one."""
    points = [p for p in curve(job)[since:] if p["published"] is not None and p["val_loss"] is not None]
    return min(points, key=lambda p: p["val_loss"])["published"] if points else None


def trained(job: Job, state: State) -> bool:
    """Whether training on the merged store has converged (or reached max_steps), or is over for this chunk."""
    return state.converged or state.chunk_trained


def start_args(job: Job) -> list[str]:
    """The learner arguments that choose its start: the cache's newest checkpoint, else the shipped prior, else
    an untrained net."""
    weights = WeightsDir(job.learner / "weights")
    if weights.versions():
        v = weights.versions()[-1]
        adam = (weights.path / f"v{v:06d}.optim.safetensors").exists()  # learner/daemon.py writes it beside each
        log.info("training resumes from the checkpoint v%d in %s (%s)", v, weights.path,
                 "weights and Adam state" if adam else "weights; none of Adam's state beside them: it starts afresh")
        return []
    prior = job.package_dir / MANIFEST_NAME
    if prior.is_file():
        log.info("no checkpoint in %s: training starts from the shipped prior %s (its float16 weights as float32); "
                 "the optimiser starts afresh", weights.path, prior)
        return ["--init", str(prior)]
    log.info("no checkpoint in %s and no shipped prior: training starts from an untrained net", weights.path)
    return []


def untrainable(job: Job) -> str | None:
    """Why the learner would refuse a round on job.store (its own checks, learner/daemon.py `round`), or None."""
    cfg = load(LearnerSettings, None, job.recipe.learner).learner
    reader = ReplayReader(job.store)
    try:
        split = SpatialSplit(cfg).split(reader)
    finally:
        reader.close()
    if len(split.train) < cfg.min_train_samples:
        return f"{len(split.train)} training samples, the learner needs [learner] min_train_samples = " \
               f"{cfg.min_train_samples}"
    return None if split.held_out else "no held-out samples to validate on"


def train(job: Job, state: State, deadline: float, *, chunk: Chunk) -> Iterator[State]:
    """Learner rounds while another (as estimated) leaves the evaluation its time in `chunk`, until the curve
    flattened; a state per round, then one that closes this chunk's training."""
    recipe = job.recipe
    first = True
    while True:
        if flattened(curve(job)[state.curve_from:], recipe) or state.steps >= recipe.max_steps:
            log.info("training converged at step %d (%d rounds)", state.steps, state.rounds)
            yield replace(state, converged=True, chunk_trained=True)
            return
        if not fits(state, "round", min(deadline, chunk.train_until(state))):
            log.info("the next round (~%.0f s) would leave the evaluation (~%.0f s) no time: training stops for "
                     "this chunk at step %d", estimate(state, "round"), estimate(state, "evaluate"), state.steps)
            yield replace(state, chunk_trained=True)
            return
        if first and (why := untrainable(job) if state.merged else "no training drives") is not None:
            log.warning("nothing to train on in this chunk (%s in %s): the next chunk collects more", why, job.store)
            yield replace(state, chunk_trained=True)
            return
        first, r = False, state.rounds
        config = job.learner / "config" / f"round{r}.toml"
        config.parent.mkdir(parents=True, exist_ok=True)
        config.write_text(learner_toml(job, r))
        try:
            step = run_step(["-m", "learner.cli", "--replay", str(job.store), "--out", str(job.learner), "--steps",
                             str(recipe.round_steps), "--exit", "--no-bus", "--config", str(config),
                             *start_args(job)], job.learner / "logs" / f"round{r}.log")
        except RuntimeError as e:  # the learner's exit status and log tail (tools/experiments/shell.py)
            raise PretrainError(f"learner round {r} failed: {e}\nfix what its log says; the next run retries "
                                "the round from the newest checkpoint") from None
        points = curve(job)
        state = timed(replace(state, rounds=len(points), steps=points[-1]["step"] if points else state.steps),
                      "round", step.wall_s)
        log.info("round %d: step %d, validation loss %s", r, state.steps, points[-1]["val_loss"] if points else "-")
        yield state
