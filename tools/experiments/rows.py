"""Training one table row for one seed: learner rounds as subprocesses, then evaluation; one record.json.

A row's learner runs `python -m learner.cli --replay STORE --out DIR --steps S --exit --no-bus --config C`
once per round, resuming from its own weights (the learning curve has one point per round). Each round's
config is the row's overrides resolved through the learner's own config model, so a misspelt key fails
before anything trains. Continual rows train on town A, add town B to a store of A's size under the row's
eviction, and train on; town A is scored on its held-out regions before and after.
(A is the first training town, B the row's last.)
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.config import dump_toml, load
from learner.config import LearnerConfig, LearnerSettings
from learner.split import split_keys
from replay.config import ReplayConfig
from replay.store import ReplayReader
from tools.experiments.collect import merge, training_store
from tools.experiments.plan import Profile, Row
from tools.experiments.score import evaluate_weights
from tools.experiments.shell import Step, as_json, run_step

log = logging.getLogger(__name__)

HELD_OUT_SHARE = 0.2  # [learner] val_region_share: the learner validates on, and never trains on, these regions


@dataclass(frozen=True, slots=True)
class RowRun:
    """Where one (row, seed) lives and what it trains with."""

    row: Row
    seed: int
    profile: Profile
    root: Path  # runs/experiments/<profile>
    device: str

    @property
    def dir(self) -> Path:
        """Its directory: config, learner output, evaluations, record.json."""
        return self.root / "rows" / self.row.name / f"seed{self.seed}"


def learner_settings(run: RowRun, round_no: int) -> LearnerSettings:
    """The resolved learner settings of one round (each round draws fresh augmentation: its own seed)."""
    p = run.profile
    overrides = {
        "learner.seed": run.seed + 1000 * round_no,  # round 0 also seeds the initial weights
        "learner.publish": "always",  # experiments keep every validated round; the gate guards a live robot
        "learner.loader_workers": 0,  # one core per row: two rows train side by side on 2 cores
        "learner.min_train_samples": 8,
        "learner.optim.settled_after_steps": p.rounds * p.steps,  # a row trains at one rate, however long
        "learner.val_region_share": HELD_OUT_SHARE,
        "learner.labels.size_px": p.size_px,
        "learner.labels.resolution_m": p.resolution_m,
    } | {f"learner.{k}": v for k, v in run.row.overrides.items()}
    return load(LearnerSettings, None, overrides)


def learner_config(run: RowRun, round_no: int) -> str:
    """`learner_settings` as the config.toml the round's learner reads."""
    return dump_toml(learner_settings(run, round_no))


def train_rounds(run: RowRun, store: Path, first_round: int, rounds: int) -> list[Step]:
    """`rounds` learner rounds on `store` into run.dir/learner, numbered from `first_round`."""
    steps = []
    for r in range(first_round, first_round + rounds):
        config = run.dir / "config" / f"round{r}.toml"
        config.parent.mkdir(parents=True, exist_ok=True)
        config.write_text(learner_config(run, r))
        steps.append(run_step(["-m", "learner.cli", "--replay", str(store), "--out", str(run.dir / "learner"),
                               "--steps", str(run.profile.steps), "--exit", "--no-bus", "--config", str(config),
                               "--device", run.device], run.dir / "logs" / f"round{r}.log"))
    return steps


def curve(run: RowRun) -> list[dict]:
    """The learner's per-round validation metrics (its metrics.jsonl), with the step they were taken at and the
    training samples' mean α_IB it computed (what the "mean" row trains with, docs/method.md §6)."""
    path = run.dir / "learner" / "metrics.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    return [{"step": x["step"], "loss": x["loss"], "val": x["val"], "alpha_ib_mean": x.get("alpha_ib_mean")}
            for x in lines]


def store_stats(path: Path) -> dict:
    """`dslp-replay stats` of a store: counts per robot (= town) and region."""
    reader = ReplayReader(path)
    try:
        return reader.stats()
    finally:
        reader.close()


def split_counts(path: Path, cfg: LearnerConfig) -> dict:
    """How many of a store's samples the row's learner trains on, holds out and leaves in the guard band
    (learner/split.py)."""
    reader = ReplayReader(path)
    try:
        return split_keys(reader, cfg).counts()
    finally:
        reader.close()


def train_row(run: RowRun, towns: list[Path], eval_towns: list[Path]) -> dict:
    """Train and score one (row, seed), unless its record.json exists; returns the record."""
    record_path = run.dir / "record.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    if run.dir.exists():  # an interrupted run: start it again
        shutil.rmtree(run.dir)
    run.dir.mkdir(parents=True)
    if run.row.continual:
        record = _continual(run, towns)
    else:
        store = training_store(towns[: run.row.towns], run.root)
        steps = train_rounds(run, store, 0, run.profile.rounds)
        evals, eval_steps = evaluate_weights(run, eval_towns)
        record = {"train_towns": [t.name for t in towns[: run.row.towns]], "store": str(store),
                  "train_samples": store_stats(store)["count"], "split": split_counts(store, _cfg(run)),
                  "eval": evals, "steps": as_json(steps + eval_steps)}
    rounds = curve(run)
    record = {"row": run.row.name, "seed": run.seed, "profile": run.profile.name, "device": run.device,
              "curve": rounds, "alpha_ib_mean": rounds[-1]["alpha_ib_mean"] if rounds else None} | record
    record["wall_s"] = round(sum(s["wall_s"] for s in record["steps"]), 1)
    record["cpu_s"] = round(sum(s["cpu_s"] for s in record["steps"]), 1)
    record_path.write_text(json.dumps(record, indent=1))
    return record


def _continual(run: RowRun, towns: list[Path]) -> dict:
    """Town A, score A; add B under the row's eviction (capacity = A's sample count), train on, score A and B."""
    a, b = towns[0], towns[: run.row.towns][-1]
    store = run.dir / "store"
    capacity = store_stats(a / "replay")["count"]
    cfg = ReplayConfig(capacity_samples=capacity, reservoir=run.row.continual == "reservoir")
    rng = np.random.default_rng(run.seed)
    merge([a / "replay"], store, cfg, rng=rng)
    rounds = run.profile.rounds
    split_a = split_counts(store, _cfg(run))
    steps = train_rounds(run, store, 0, rounds)
    before, s1 = evaluate_weights(run, [a, b], held_out=HELD_OUT_SHARE, tag="after_a")
    merge([b / "replay"], store, cfg, rng=rng)
    _refuse_a_leak(a, store, _cfg(run))
    robots = {r: v["count"] for r, v in store_stats(store)["robots"].items()}
    split_b = split_counts(store, _cfg(run))
    steps += train_rounds(run, store, rounds, rounds)
    after, s2 = evaluate_weights(run, [a, b], held_out=HELD_OUT_SHARE, tag="after_b")
    shutil.rmtree(store)  # a copy of A and B's samples (GBs); the record keeps what it held
    return {"train_towns": [a.name, b.name], "capacity_samples": capacity, "store_after_b": robots,
            "split_after_a": split_a, "split": split_b, "eval_after_a": before, "eval": after,
            "steps": as_json(steps + s1 + s2)}


def _cfg(run: RowRun) -> LearnerConfig:
    """The row's [learner] config (its split: val_region_m, share, the crop that sets the guard band)."""
    return learner_settings(run, 0).learner


def _refuse_a_leak(a: Path, store: Path, cfg: LearnerConfig) -> None:
    """Stop if the learner would now train on samples town A is scored on.

    Eviction can leave A with only its held-out place in the store, which split_keys then trains on
    (a robot trains on one place at least): the after-B score of A would be on training data.
    """
    reader, own = ReplayReader(store), ReplayReader(a / "replay")
    try:
        leak = set(split_keys(reader, cfg).train) & set(split_keys(own, cfg).held_out)
    finally:
        reader.close()
        own.close()
    if leak:
        raise RuntimeError(f"{len(leak)} of town {a.name}'s held-out samples would train after eviction; "
                           "this seed's continual score would be on training data: try another seed")
