"""`python -m tools.pretrain run|status`: see tools/pretrain/__init__.py."""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from core.cli_support import exit_on_errors, setup_logging

app = typer.Typer(add_completion=False, no_args_is_help=True, help="The pretraining recipe (tools/pretrain).")
log = logging.getLogger("pretrain")

CacheOpt = Annotated[Path | None, typer.Option(help="the recipe's state and data (default: $DSLP_CACHE/pretrain, "
                                                    "else ~/.cache/dslp/pretrain)")]


def make_job(cache: Path | None, target_samples: int | None = None, commit: bool = False):
    """The job of the default recipe in `cache`, the prior shipped into this checkout's package."""
    from agent.weights.prior import packaged_prior_dir
    from tools.pretrain.job import Job, default_cache
    from tools.pretrain.plan import Recipe

    recipe = Recipe() if target_samples is None else replace(Recipe(), target_samples=target_samples)
    return Job(recipe, (cache or default_cache()).expanduser().resolve(), packaged_prior_dir(), commit=commit)


@app.command()
def run(
    cache: CacheOpt = None,
    hours: Annotated[float, typer.Option(help="the chunk's length: no step starts that would end later")] = 2.0,
    target_samples: Annotated[int | None, typer.Option(
        help="training samples of the whole lineage (default 30000)")] = None,
    commit: Annotated[bool, typer.Option(help="git add + commit the prior's files when it is shipped")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """One chunk of at most --hours: collect, train, evaluate, and ship the prior when it beats the shipped one."""
    setup_logging(verbose)
    with exit_on_errors("pretrain"):
        from tools.pretrain.chunk import run_chunk
        from tools.pretrain.job import REPO
        from tools.pretrain.training import learner_toml

        job = make_job(cache, target_samples, commit)
        learner_toml(job, 0)  # a recipe key the learner does not know fails now, not after hours of driving
        os.chdir(REPO)  # the drives and evaluations run `python tools/...` from the repository root
        state = run_chunk(job, hours, time.monotonic())
        print_status(job, state)


@app.command()
def status(cache: CacheOpt = None) -> None:
    """Where the recipe stands: the shipped lineage's totals, and this cache's progress."""
    with exit_on_errors("pretrain"):
        from tools.pretrain.state import load_state

        job = make_job(cache)
        print_status(job, load_state(job.cache))


def print_status(job, state) -> None:
    """The shipped lineage (from the prior's manifest and recipe), this cache's progress, and what is next."""
    from tools.pretrain.lineage import complete, lineage, shipped_lineage
    from tools.pretrain.ship import shipped_score
    from tools.pretrain.training import best_version, curve

    shipped, before = shipped_lineage(job.package_dir)[0], shipped_score(job.package_dir)
    if not state.chunks:  # a fresh cache: its first chunk will continue the shipped lineage
        state = replace(state, base=shipped.record(), steps=shipped.steps)
    here = lineage(state)
    losses = [p["val_loss"] for p in curve(job)[state.curve_from:] if p["val_loss"] is not None]
    ev = state.evaluation
    print(f"shipped    none in {job.package_dir}" if math.isinf(before) else
          f"shipped    {before:.3f} in {job.package_dir}: {len(shipped.towns)} towns, {shipped.samples} samples, "
          f"{shipped.steps} steps, {shipped.cpu_hours:.2f} CPU-hours in {shipped.chunks} chunks")
    print(f"milestones {_milestones(here.milestones)}")
    print(f"cache      {job.cache}: {state.chunks} chunks, {state.cpu_s / 3600:.2f} CPU-hours, "
          f"{state.wall_s / 3600:.2f} h wall")
    print(f"collected  {here.samples} of {job.recipe.target_samples} samples in the lineage; here "
          f"{state.samples} in {len(state.drives)} drives ({len(state.failed)} failed), {len(state.merged)} merged")
    print(f"trained    step {state.steps}, {state.rounds} rounds here, best validation loss on this store "
          f"{min(losses):.4f} (v{best_version(job, state.curve_from)})" if losses
          else f"trained    step {state.steps}, {state.rounds} rounds here")
    print(f"held out   {ev['score']:.3f} (v{ev['version']})" if ev else "held out   not evaluated here yet")
    collects = here.samples < job.recipe.target_samples or not state.drives
    print("next       " + ("nothing: the recipe is complete" if complete(job, state) else
                          f"collect for {job.recipe.collect_share:.0%} of a chunk, then train, evaluate and ship"
                          if collects else "a chunk of training on this cache's store, then evaluate and ship"))


def _milestones(points: dict) -> str:
    return ", ".join(f"{m}: {p['score']:.3f}" for m, p in points.items()) or "none reached yet"


def main() -> None:
    """Entry point."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    app()


if __name__ == "__main__":
    sys.exit(main())
