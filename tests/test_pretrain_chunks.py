"""tools/pretrain in chunks: an interrupted chunk resumes, a fresh machine continues the shipped lineage from the
prior, no step starts that its estimate says would overrun, and the data-amount milestones are recorded."""

import logging
import time
from dataclasses import replace
from itertools import islice
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import agent.weights.prior as prior
import tools.pretrain.chunk as chunk_module
from agent.models.dslp import DslpNet, ModelArgs
from learner.init import start_from
from learner.weights import WeightsDir
from tools.pretrain.chunk import begin_chunk, run_chunk
from tools.pretrain.clock import GUESS_S, Chunk, fits
from tools.pretrain.drives import another_drive, collect_evaluation, collect_training, merge_training
from tools.pretrain.job import Job
from tools.pretrain.lineage import Lineage, complete, lineage, passed_milestones
from tools.pretrain.plan import Recipe, towns_after, training_towns
from tools.pretrain.scoring import evaluate, recipe_record, report_markdown
from tools.pretrain.ship import ship
from tools.pretrain.state import NoTimeLeft, Stage, State, load_state, run_stages, save_state
from tools.pretrain.training import start_args, train

EVALUATED = {"version": 1, "score": 0.3, "iou": 0.2, "geo_f1": 0.4, "worlds": {}}


def _job(tmp_path: Path, cache: str = "cache", **recipe) -> Job:
    return Job(replace(Recipe(), **recipe), tmp_path / cache, tmp_path / "pkg" / "prior", docs=tmp_path / "docs",
               workers=1)


def _trivial_stages(log: list[str], kill_in_round: int | None = None):
    """stages(job, chunk) whose work is trivial: a drive per chunk, rounds until the chunk's training time is
    over (two per chunk here), an evaluation and a ship decision; it dies in round `kill_in_round`."""
    def collect(state: State, deadline: float):
        name = f"t{state.chunks}"
        log.append(f"drive {name}")
        state = replace(state, drives=state.drives | {name: 10})
        yield state
        yield replace(state, chunk_collected=True)

    def train_rounds(state: State, deadline: float):
        for _ in range(2):
            if state.rounds == kill_in_round:
                raise KeyboardInterrupt  # a kill in the middle of a round
            log.append(f"round {state.rounds}")
            state = replace(state, rounds=state.rounds + 1, steps=state.steps + 200)
            yield state
        yield replace(state, chunk_trained=True)

    def scored(state: State, deadline: float):
        log.append(f"evaluate v{state.rounds}")
        yield replace(state, evaluation={"version": state.rounds, "score": state.rounds / 10})

    def shipped(state: State, deadline: float):
        log.append(f"ship v{state.evaluation['version']}")
        yield replace(state, ship={"version": state.evaluation["version"]})

    def make(job: Job, chunk: Chunk) -> list[Stage]:
        return [Stage("collect", lambda s: s.chunk_collected, collect, chunk.collect_until),
                Stage("train", lambda s: s.chunk_trained, train_rounds),
                Stage("evaluate", lambda s: s.evaluation.get("version") == s.rounds, scored),
                Stage("ship", lambda s: s.ship.get("version") == s.evaluation.get("version"), shipped)]
    return make


def test_an_interrupted_chunk_resumes_and_every_chunk_ends_evaluated(tmp_path, monkeypatch):
    job, log = _job(tmp_path), []
    monkeypatch.setattr(chunk_module, "stages", _trivial_stages(log, kill_in_round=1))
    with pytest.raises(KeyboardInterrupt):
        run_chunk(job, 2.0)
    killed = load_state(job.cache)
    assert killed.chunks == 1 and killed.drives == {"t1": 10} and killed.rounds == 1 and not killed.chunk_trained
    monkeypatch.setattr(chunk_module, "stages", _trivial_stages(log))
    state = run_chunk(job, 2.0)
    # the next chunk collects anew, trains on from round 1 (round 0 is not redone), and ends evaluated and shipped
    assert log == ["drive t1", "round 0", "drive t2", "round 1", "round 2", "evaluate v3", "ship v3"]
    assert state.chunks == 2 and state.drives == {"t1": 10, "t2": 10} and state.steps == 600
    assert state.ship == {"version": 3}
    run_chunk(job, 2.0)
    assert log[-5:] == ["drive t3", "round 3", "round 4", "evaluate v5", "ship v5"]
    assert load_state(job.cache).chunks == 3 and load_state(job.cache).ship == {"version": 5}


def _ship_from_machine_a(tmp_path: Path) -> tuple[Job, list[str]]:
    """Machine A trained on the plan's first two towns in two chunks and shipped its checkpoint; its job, the towns."""
    towns = [t.name for t in islice(training_towns(Recipe()), 2)]
    job = _job(tmp_path, "cache_a")
    torch.manual_seed(0)
    WeightsDir(job.learner / "weights").save(DslpNet(ModelArgs(grid_px=128, resolution_m=0.4)), parent=None,
                                             step=400, metrics={"loss": 12.5})
    state = State(drives=dict(zip(towns, (70, 30), strict=True)), merged=tuple(towns), rounds=2, steps=400,
                  cpu_s=7200.0, chunks=2, evaluation=EVALUATED)
    state = replace(state, milestones=passed_milestones(state, EVALUATED))  # 100 samples: none passed yet
    (shipped,) = ship(job, state, time.monotonic() + 60)
    assert shipped.ship["shipped"]
    return job, towns


def test_a_fresh_cache_continues_the_shipped_lineage_and_trains_from_the_prior(tmp_path, monkeypatch, caplog):
    job_a, towns = _ship_from_machine_a(tmp_path)
    job = _job(tmp_path, "cache_b")  # a fresh machine: nothing but the clone with its package
    state = begin_chunk(job, load_state(job.cache))
    base = Lineage.of(state.base)
    assert base.towns == tuple(towns) and base.samples == 100 and base.chunks == 2 and base.cpu_hours == 2.0
    assert state.chunks == 1 and state.steps == 400 and state.synced_sha
    third = list(islice(training_towns(job.recipe), 3))[2]
    assert next(towns_after(job.recipe, base.towns)) == third  # the plan goes on after the prior's towns
    now = lineage(replace(state, drives={third.name: 50}, merged=(third.name,), cpu_s=3600.0))
    assert now.towns == (*towns, third.name) and now.samples == 150 and now.cpu_hours == 3.0 and now.chunks == 3
    with caplog.at_level(logging.INFO, logger="tools.pretrain.training"):
        args = start_args(job)
    assert args == ["--init", str(job.package_dir / "dslp.json")]
    assert "shipped prior" in caplog.text and "optimiser starts afresh" in caplog.text
    weights = WeightsDir(job.learner / "weights")
    first = start_from(args[1], weights)  # what the learner's first round does with --init
    assert first.version == 1 and first.step == 400
    net, _ = weights.load(1)
    trained, _ = WeightsDir(job_a.learner / "weights").load(1)
    for (name, got), want in zip(net.state_dict().items(), trained.state_dict().values(), strict=True):
        if got.is_floating_point():
            assert got.dtype == torch.float32 and torch.allclose(got, want, atol=2e-3, rtol=1e-3), name
    assert not list(weights.path.glob("*.optim.safetensors"))  # Adam starts afresh
    assert start_args(job) == []  # a later chunk on this machine resumes from its own checkpoint

    monkeypatch.setattr(prior, "packaged_prior_dir", lambda: job.package_dir)
    from tools.pretrain.__main__ import app

    for cache in (tmp_path / "cache_c", job.cache):  # a fresh cache, and one whose first chunk began
        save_state(job.cache, state)
        result = CliRunner().invoke(app, ["status", "--cache", str(cache)])
        assert result.exit_code == 0, result.output
        assert "shipped    0.300" in result.output
        assert "2 towns, 100 samples, 400 steps, 2.00 CPU-hours in 2 chunks" in result.output
        assert "100 of 30000 samples in the lineage" in result.output and "step 400" in result.output


def test_a_cache_whose_prior_was_replaced_elsewhere_continues_the_shipped_lineage(tmp_path):
    job, towns = _ship_from_machine_a(tmp_path)
    stale = State(drives={"grid999": 5}, chunks=4, synced_sha="the prior this cache shipped before")
    state = begin_chunk(job, stale)
    assert state.drives == {} and state.chunks == 1 and Lineage.of(state.base).towns == tuple(towns)
    assert list(job.cache.glob("learner.stale*")) and not job.learner.exists()  # its checkpoints moved aside


def test_the_clock_starts_no_step_its_estimate_says_would_overrun():
    state = State(took_s={"round": 100.0})
    assert fits(state, "round", 1100.0, now=1000.0) and not fits(state, "round", 1099.0, now=1000.0)
    assert not fits(State(), "round", 1000.0 + GUESS_S["round"] - 1, now=1000.0)  # a guess before a measurement
    chunk = Chunk.of(2.0, 0.45, now=0.0)
    assert (chunk.collect_until, chunk.end) == (3240.0, 7200.0)
    assert chunk.train_until(State(took_s={"evaluate": 600.0})) == 6600.0
    timed = State(took_s={"drive": 600.0, "merge": 100.0, "round": 900.0, "evaluate": 600.0})
    assert chunk.collection_until(timed, 0, 2) == 3240.0  # its share
    short = Chunk.of(1.0, 0.45, now=0.0)  # 3600 s: two batches of evaluation drives, merge, round, evaluation
    assert short.collection_until(timed, 4, 2) == 3600.0 - 1200.0 - 1600.0
    drove = State(drives={"a": 100}, took_s={"drive": 300.0})
    assert not another_drive(drove, 0, None, 299.0, now=0.0) and another_drive(drove, 0, None, 300.0, now=0.0)
    assert another_drive(drove, 0, 250, 300.0, now=0.0) and not another_drive(drove, 1, 150, 300.0, now=0.0)


def test_the_real_stages_start_nothing_that_would_overrun(tmp_path):
    job = _job(tmp_path)
    slow = State(drives={"x": 10}, merged=("x",), took_s={"drive": 900.0, "merge": 900.0, "round": 900.0,
                                                         "evaluate": 600.0})
    deadline = time.monotonic() + 800
    chunk = Chunk.of(2.0, 0.45)  # time to spare: the drive's own estimate is what does not fit
    assert list(collect_training(job, slow, deadline, chunk=chunk)) == [replace(slow, chunk_collected=True)]
    with pytest.raises(NoTimeLeft):
        list(collect_evaluation(job, slow, deadline))
    assert not job.drives.exists()  # no drive was started
    with pytest.raises(NoTimeLeft):
        list(merge_training(job, replace(slow, drives={"x": 10, "y": 5}), deadline))
    with pytest.raises(NoTimeLeft):
        list(evaluate(job, slow, time.monotonic() + 500))
    chunk = Chunk.of(1400 / 3600, 0.45)  # 1400 s: a 900 s round would leave the 600 s evaluation no time
    assert list(train(job, slow, chunk.end, chunk=chunk)) == [replace(slow, chunk_trained=True)]
    assert not job.learner.exists()  # no round was started


def test_a_stage_out_of_time_ends_the_chunk_with_its_state_saved(tmp_path):
    def step_then_out(state: State, deadline: float):
        yield replace(state, rounds=1)
        raise NoTimeLeft("the next round would not finish")

    after = Stage("later", lambda s: False, lambda s, d: iter(()))
    state = run_stages([Stage("train", lambda s: False, step_then_out), after], tmp_path, time.monotonic() + 60)
    assert state.rounds == 1 and load_state(tmp_path).rounds == 1


def test_milestones_record_the_first_evaluation_past_each_and_the_recipe_completes(tmp_path):
    job = _job(tmp_path, target_samples=3000)
    first = EVALUATED | {"samples": 1100, "steps": 600}
    base = Lineage(towns=("a",), samples=1100, steps=800, milestones={"1000": first}).record()
    state = State(base=base, drives={"b": 2300}, merged=("b",), steps=1400, chunks=1)
    marks = passed_milestones(state, EVALUATED | {"version": 4})
    assert set(marks) == {"3000"} and marks["3000"]["samples"] == 3400 and marks["3000"]["steps"] == 1400
    state = replace(state, milestones=marks, evaluation=EVALUATED)
    md = report_markdown({"recipe": recipe_record(job, state), "evaluation": EVALUATED, "curve": []})
    assert "| 3000 | 3400 | 1400 | 0.300 |" in md and "| 10000 | not reached yet |" in md
    assert not complete(job, state) and complete(job, replace(state, converged=True))
    save_state(job.cache, replace(state, converged=True))
    assert run_chunk(job, 2.0).chunks == 1  # complete: no chunk runs
