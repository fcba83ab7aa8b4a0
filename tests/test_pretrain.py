"""tools/pretrain: the town plan, the resumable stage machine, convergence, and shipping the prior."""

import json
import subprocess
import time
from dataclasses import replace
from itertools import islice
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from agent.config import load_agent_settings
from agent.models.dslp import DslpNet, ModelArgs
from agent.weights.manifest import Manifest
from agent.weights.prior import load_prior
from learner.weights import WeightsDir
from tools.experiments.collect import drive_config
from tools.pretrain.clock import Chunk
from tools.pretrain.job import Job
from tools.pretrain.plan import EVALUATION, EVALUATION_WORLDS, Recipe, is_evaluation, training_towns
from tools.pretrain.ship import MAX_PRIOR_BYTES, ship, shipped_score
from tools.pretrain.state import PretrainError, Stage, State, load_state, run_stages, save_state
from tools.pretrain.training import flattened


def test_plan_is_deterministic_and_never_holds_an_evaluation_world():
    towns = list(islice(training_towns(Recipe()), 600))
    assert towns == list(islice(training_towns(Recipe()), 600))
    assert towns != list(islice(training_towns(Recipe(plan_seed=1)), 600))
    names = {t.name for t in towns}
    assert len(names) == len(towns)
    assert not names & {t.name for t in EVALUATION}  # random7, helsinki1, finland1, adlershof1
    assert not {t.world for t in towns} & {"helsinki", "finland", "adlershof", *EVALUATION_WORLDS}
    assert not any(t.world == "random" and t.seed == 7 for t in towns)
    assert not any(is_evaluation(t) for t in towns)
    assert {t.world for t in towns} == {"grid", "spider", "random"}
    assert {t.sim_toml.split("max_lanes = ")[1][0] for t in towns} == {"1", "2", "3"}


def test_plan_towns_are_valid_agent_configs(tmp_path):
    recipe = Recipe()
    for town in islice(training_towns(recipe), 3):
        path = tmp_path / f"{town.name}.toml"
        path.write_text(drive_config(town, recipe.profile()))
        sim = load_agent_settings(path).agent.sim
        assert sim.netgen.max_lanes in (1, 2, 3) and sim.traffic.vehicles_per_lane_km > 0


def _drive_stage(calls: list[str], kill_after: int | None = None, towns=("a", "b", "c", "d")) -> Stage:
    """A stage that 'drives' towns in order, one state per finished drive; it dies after `kill_after` drives."""
    def advance(state: State, deadline: float):
        for name in towns:
            if name in state.drives:
                continue
            if kill_after is not None and len(calls) == kill_after:
                raise KeyboardInterrupt  # a kill between two drives
            calls.append(name)
            state = replace(state, drives=state.drives | {name: 10})
            yield state

    return Stage("collect", lambda s: len(s.drives) == len(towns), advance)


def test_an_interrupted_run_resumes_without_redoing_finished_steps(tmp_path):
    calls: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        run_stages([_drive_stage(calls, kill_after=2)], tmp_path, time.monotonic() + 60)
    assert load_state(tmp_path).drives == {"a": 10, "b": 10}
    assert not list(tmp_path.glob(".*.tmp"))  # the state was replaced atomically
    trained: list[int] = []

    def train(state: State, deadline: float):
        trained.append(state.samples)
        yield replace(state, steps=state.steps + 5, converged=True)

    state = run_stages([_drive_stage(calls), Stage("train", lambda s: s.converged, train)], tmp_path,
                       time.monotonic() + 60)
    assert calls == ["a", "b", "c", "d"]  # a and b were not driven again
    assert trained == [40] and state.steps == 5 and state.cpu_s >= 0
    assert run_stages([_drive_stage(calls)], tmp_path, time.monotonic() + 60).steps == 5  # complete: nothing runs
    assert calls == ["a", "b", "c", "d"]


def test_the_deadline_stops_between_steps_and_a_stuck_stage_is_an_error(tmp_path):
    calls: list[str] = []
    assert run_stages([_drive_stage(calls)], tmp_path, time.monotonic() - 1) == State()
    assert calls == []

    def stuck(state: State, deadline: float):
        yield state

    with pytest.raises(PretrainError, match="no progress"):
        run_stages([Stage("stuck", lambda s: False, stuck)], tmp_path, time.monotonic() + 60)


def test_training_stops_when_the_validation_curve_has_flattened():
    recipe = Recipe(patience=3, min_improvement=0.01)
    down = [{"val_loss": v} for v in (10, 8, 6, 5, 4.5)]
    assert not flattened(down, recipe)
    assert flattened(down + [{"val_loss": v} for v in (4.49, 4.6, 4.48)], recipe)
    assert not flattened(down + [{"val_loss": v} for v in (4.49, 4.6, 4.4)], recipe)
    assert not flattened(down[:3], recipe)


def _evaluated_job(tmp_path: Path, commit: bool = False) -> tuple[Job, State]:
    """A job whose learner wrote one checkpoint (an untrained 128 px net) that was 'evaluated' at score 0.3."""
    torch.manual_seed(0)
    weights = WeightsDir(tmp_path / "cache" / "learner" / "weights")
    weights.save(DslpNet(ModelArgs(grid_px=128, resolution_m=0.4)), parent=None, step=400,
                 metrics={"loss": 12.5})
    job = Job(Recipe(), tmp_path / "cache", tmp_path / "repo" / "pkg" / "prior", docs=tmp_path / "docs",
              commit=commit)
    state = State(drives={"grid100": 70, "spider100": 30}, merged=("grid100", "spider100"), rounds=2, steps=400,
                  cpu_s=7200.0, chunks=1, evaluation={"version": 1, "score": 0.3, "iou": 0.2, "geo_f1": 0.4,
                                                      "worlds": {}})
    return job, state


def test_ship_writes_a_half_precision_prior_with_its_manifest(tmp_path):
    job, state = _evaluated_job(tmp_path)
    (new,) = ship(job, state, time.monotonic() + 60)
    assert new.ship["shipped"] and new.ship["version"] == 1 and new.ship["shipped_score"] is None
    blob = job.package_dir / "dslp.safetensors"
    assert blob.stat().st_size <= MAX_PRIOR_BYTES
    with safe_open(str(blob), "pt") as f:
        dtypes = {f.get_tensor(k).dtype for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    assert torch.float16 in dtypes and torch.float32 not in dtypes
    manifest = Manifest.from_json((job.package_dir / "dslp.json").read_text())
    assert manifest.version == 1 and manifest.parent is None and manifest.step == 400
    assert manifest.model_args == WeightsDir(job.learner / "weights").manifest(1).model_args  # args unchanged
    assert manifest.metrics["heldout_score"] == 0.3 and manifest.metrics["cpu_hours"] == 2.0
    assert manifest.data_range == {"samples": 100, "towns": 2, "chunks": 1}
    recipe = json.loads((job.package_dir / "recipe.json").read_text())
    assert recipe["towns"] == ["grid100", "spider100"] and recipe["samples"] == 100 and recipe["steps"] == 400
    assert recipe["chunks"] == 1 and new.synced_sha == manifest.sha256  # the cache knows the prior is its own
    assert recipe["learner_overrides"]["learner.augment.camera_dropout"] == 0.5
    assert recipe["heldout"]["score"] == 0.3 and recipe["cpu_hours"] == 2.0
    model, _ = load_prior(job.package_dir / "dslp.json")
    assert model.args.grid_px == 128
    assert shipped_score(job.package_dir) == 0.3
    (again,) = ship(job, state, time.monotonic() + 60)  # no better than what is shipped: left alone
    assert not again.ship["shipped"] and again.ship["shipped_score"] == 0.3


def test_ship_commit_commits_exactly_the_prior_files(tmp_path):
    job, state = _evaluated_job(tmp_path, commit=True)
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@example.com"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run(["git", "-C", str(repo), "config", "user.name", "t"], check=True)
    subprocess.run(["git", "-C", str(repo), "config", "user.email", "t@example.com"], check=True)
    (repo / "other.txt").write_text("staged by someone else")
    subprocess.run([*git, "add", "other.txt"], check=True)
    (new,) = ship(job, state, time.monotonic() + 60)
    show = subprocess.run([*git, "show", "--name-only", "--format=%s", new.ship["commit"]], capture_output=True,
                          text=True, check=True).stdout.split("\n")
    assert "held-out score 0.300" in show[0]
    assert sorted(f for f in show[1:] if f) == ["pkg/prior/dslp.json", "pkg/prior/dslp.safetensors",
                                                 "pkg/prior/recipe.json"]
    status = subprocess.run([*git, "status", "--porcelain"], capture_output=True, text=True, check=True).stdout
    assert status.strip() == "A  other.txt"  # still staged, not in the prior's commit


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_collect_resumes_real_drives_without_redoing_them(tmp_path, monkeypatch):
    """Two real 25 s lockstep drives: the second run keeps the first drive and adds one."""
    from tools.pretrain.drives import collect_training, collected

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    recipe = Recipe(drive_s=25, target_samples=1)
    job = Job(recipe, tmp_path / "cache", tmp_path / "pkg", docs=tmp_path / "docs", workers=1)

    def stage(j: Job) -> Stage:
        return Stage("collect", lambda s: collected(j, s), lambda s, d: collect_training(j, s, d, chunk=chunk))

    chunk = Chunk.of(4.0, 1.0)  # room for the guessed evaluation drives, merge, round and evaluation after it

    first = run_stages([stage(job)], job.cache, time.monotonic() + 3600)
    (name,) = first.drives
    summary = job.drives / name / "summary.json"
    stamp = summary.stat().st_mtime_ns
    more = replace(job, recipe=replace(recipe, target_samples=first.samples + 1))
    save_state(job.cache, replace(first, chunk_collected=False))  # the next chunk
    second = run_stages([stage(more)], job.cache, time.monotonic() + 3600)
    assert len(second.drives) == 2 and second.drives[name] == first.drives[name]
    assert summary.stat().st_mtime_ns == stamp  # the first drive was not driven again


def test_status_and_a_run_with_no_time_left_only_report(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from tools.pretrain.__main__ import app

    monkeypatch.chdir(tmp_path)  # `run` works from the repository root; the test's cwd comes back after
    # a target no shipped lineage reaches: a converged prior's lineage would otherwise be complete
    for args in (["status"], ["run", "--hours", "0", "--target-samples", "1000000"]):
        result = CliRunner().invoke(app, [*args, "--cache", str(tmp_path / "cache")])
        assert result.exit_code == 0, result.output
        # the lineage's samples are the shipped prior's (if one is packaged); none in this cache
        assert "samples in the lineage; here 0 in 0 drives" in result.output, result.output
        assert "next       collect" in result.output
    assert not (tmp_path / "cache" / "drives").exists()
