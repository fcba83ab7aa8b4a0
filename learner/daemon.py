"""The continual learner: watches the replay store, trains in rounds, gates on validation, publishes.

A round starts when `retrain_every_samples` new samples arrived, or `retrain_every_s` passed with
at least one. It runs `steps_per_round` steps from the live weights on batches that mix new and
old samples of the training places (learner/split.py), validates the result and the live weights
on the same held-out samples, and publishes the new version only if it passes the gate
(learner/gate.py); a refused round puts the trainer back on the live weights and optimiser state,
so every version's parent is the version it trained from (docs/method.md §7).
Under `torchrun` every rank trains (DistributedDataParallel) and rank 0 validates and publishes.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from torch.nn.parallel import DistributedDataParallel

from agent.lanes.raster import Grid
from agent.models.dslp import DslpNet
from agent.weights.manifest import Manifest
from core.bus import open_session
from core.errors import ReplayError
from learner.checkpoint import load_optimizer, save_optimizer
from learner.config import LearnerSettings
from learner.dataset import AlphaIbMean, training_batches, validation_examples
from learner.distributed import Ranks
from learner.gate import GateDecision, GraphScorer, passes_gate, validate
from learner.publisher import WeightsPublisher
from learner.split import SpatialSplit, Split
from learner.train import Learner, fresh_model, place
from learner.weights import WeightsDir
from learner.world_model.round import WorldModelRounds
from replay.store import ReplayReader

log = logging.getLogger(__name__)

STEP_LINE_EVERY_S = 10.0  # a progress line in the log this often during a round


@dataclass(frozen=True, slots=True)
class RoundResult:
    """What one round did."""

    round: int
    steps: int
    loss: float
    samples_per_s: float
    metrics: dict[str, float]  # the candidate's validation metrics (rank 0; empty on the others)
    live_metrics: dict[str, float]  # the live weights' on the same held-out samples
    published: Manifest | None
    gate: str  # why the candidate went live or was refused
    trained_from: int | None  # the live version the round started from (None: the untrained net)
    alpha_ib_mean: float  # the training samples' mean alpha_IB (docs/method.md §6)
    split: dict[str, int]  # samples that trained, were held out, and fell in the guard band


@dataclass(frozen=True, slots=True)
class _Live:
    """The trainer as a round found it: the live weights (a copy, validated beside the candidate) and Adam's state."""

    model: DslpNet
    optimizer: dict
    step: int


class LearnerDaemon:
    """Verbs: `round()` trains once; `serve(stop)` trains whenever enough new data arrived."""

    def __init__(self, settings: LearnerSettings, replay_path: Path, out_dir: Path, *,
                 ranks: Ranks | None = None, announce: bool = True) -> None:
        """`ranks`: this process's rank and device (learner/distributed.py `start_ranks`); one CPU rank by default."""
        ranks = ranks or Ranks()
        self._cfg = settings.learner.on_device(ranks.device.type)  # [learner.cuda] on a GPU
        self._replay_path = Path(replay_path)
        self._reader = ReplayReader(self._replay_path)
        self._ranks, self._rank, self._world = ranks, ranks.rank, ranks.world
        key = os.environ.get(self._cfg.hmac_key_env, "").encode() or None
        self.weights = WeightsDir(out_dir / "weights", hmac_key=key)
        self._metrics = (out_dir / "metrics.jsonl").open("a") if self._rank == 0 else None
        self._session = open_session(settings.bus) if announce and self._rank == 0 else None
        self._publisher = WeightsPublisher(self._session, self.weights) if self._session else None
        torch.set_num_threads(self._cfg.torch_threads)
        model, self.live = self._resume()
        if ranks.distributed:  # DDP wraps the net once it is on its device, this rank's GPU with cuda
            gpu = [ranks.device.index] if ranks.device.type == "cuda" else None
            model = DistributedDataParallel(place(model, ranks.device), device_ids=gpu)
        self.learner = Learner(self._cfg, iter(()), model=model, device=ranks.device,
                               step=self.live.step if self.live else 0, round_steps=self._cfg.steps_per_round)
        if self.live is not None:
            load_optimizer(self._optim_path(self.live.version), self.learner.optimizer, self._module)
            if self._publisher:
                self._publisher.announce(self.live)  # a restarted learner re-announces what is live
        # [learner.world_model] enabled: the world model trains first each round, DSLP on its x_hat (docs/method.md §12)
        self.world_model = (WorldModelRounds(self._cfg, self._replay_path, self.weights.path, hmac_key=key,
                                             session=self._session)
                            if self._cfg.world_model.enabled else None)
        self._seen = self._reader.state().inserted if self._store_ready() else 0
        self._last_round_s = time.monotonic()
        self._round = 0
        self._split = SpatialSplit(self._cfg)
        self._alpha = AlphaIbMean(self._cfg)
        self._graphs = GraphScorer(Grid(self._cfg.labels.size_px, self._cfg.labels.resolution_m),
                                   self._cfg.gate_graph_samples)

    @property
    def _module(self) -> DslpNet:
        model = self.learner.model
        return model.module if isinstance(model, DistributedDataParallel) else model

    def serve(self, stop: threading.Event, max_steps: int | None = None) -> None:
        """Train round after round until `stop` (or `max_steps` optimiser steps, refused rounds' included)."""
        trained = 0  # not the global step: a refused round takes it back
        while max_steps is None or trained < max_steps:
            due, stopping = self._agree(self._due(), stop.is_set())
            if stopping:
                return
            if due:
                trained += self.round().steps
            else:
                stop.wait(self._cfg.poll_s)

    def round(self, steps: int | None = None) -> RoundResult:
        """Train one round from the live weights, validate it and them; publish if it passes the gate, else undo it."""
        # a fresh learner's first round is short, so a new robot runs trained weights soon after its first samples;
        # once that was refused, rounds are full length (each starts again from the live weights)
        first = self.live is None and self._round == 0
        steps = steps or (self._cfg.first_round_steps if first else self._cfg.steps_per_round)
        state = self._reader.state()
        split = self._split.split(self._reader)
        train, val = split.train, split.held_out
        if len(train) < self._cfg.min_train_samples:
            raise ReplayError(f"{self._replay_path}: {len(train)} training samples, the learner needs "
                              f"[learner] min_train_samples = {self._cfg.min_train_samples}; drive longer")
        if not val:
            raise ReplayError(f"{self._replay_path}: no held-out samples, and every version is validated before it "
                              f"goes live: drive on into another place ([learner] val_region_m = "
                              f"{self._cfg.val_region_m} m)")
        fresh = set(self._reader.newest_keys(max(state.inserted - self._seen, 0)))
        new = [k for k in train if k in fresh]
        self._round += 1
        alpha_mean = self._alpha.of(self._reader, train)
        if self._cfg.objective.alpha == "mean":  # the ablation trains with its data's own mean (docs/method.md §6)
            self.learner.alpha_value = alpha_mean
        live = self._hold_live()
        seed = hash((self._cfg.seed, self._round, self._rank)) % 2**32
        if self.world_model is not None:
            self.world_model.train(train, steps, seed)
            self.learner.feed(self.world_model.dslp_batches(train, seed))
        else:
            # each rank trains on its own shard of the store
            self.learner.feed(training_batches(self._replay_path, *self._ranks.shards(new, train), self._cfg, seed))
        t0 = time.perf_counter()
        with Progress(TextColumn("round {task.fields[round]}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("loss {task.fields[loss]:.3f}  {task.fields[rate]:.2f} samples/s"),
                      TimeRemainingColumn(), disable=self._rank != 0) as progress:
            task = progress.add_task("train", total=steps, round=self._round, loss=float("nan"), rate=0.0)

            first_step = self.learner.global_step
            next_line = [t0 + STEP_LINE_EVERY_S]

            def show(s) -> None:
                done = s.step - first_step
                progress.update(task, advance=1, loss=s.loss, rate=done * s.samples / (time.perf_counter() - t0))
                if self._rank == 0 and time.perf_counter() >= next_line[0]:  # the bar is invisible in a log file
                    next_line[0] = time.perf_counter() + STEP_LINE_EVERY_S  # read by agent/status_view.py
                    log.info("round %d: step %d of %d, loss %.4f", self._round, done, steps, s.loss)

            stats = self.learner.run(steps, on_step=show)
        rate = sum(s.samples for s in stats) / (time.perf_counter() - t0)
        self._seen, self._last_round_s = state.inserted, time.monotonic()
        base = self.live.version if self.live else None
        published, metrics, live_metrics, decision = None, {}, {}, GateDecision(False, "decided on rank 0")
        if self._rank == 0:
            examples = (self.world_model.validation_examples(self._reader, val) if self.world_model is not None
                        else validation_examples(self._reader, val, self._cfg))
            metrics, live_metrics = (self._validate(m, examples, alpha_mean) for m in (self._module, live.model))
            decision = passes_gate(metrics, live_metrics, self._cfg)
        if self._agree(decision.passed, False)[0]:
            if self._rank == 0:
                published = self._publish(metrics | {"train_alpha_ib_mean": alpha_mean}, state, split)
        else:
            self._roll_back(live)
            log.info("round %d refused (%s): %s stays live, the trainer is back on it", self._round,
                     decision.reason, f"v{self.live.version}" if self.live else "the untrained net")
        result = RoundResult(self._round, len(stats), stats[-1].loss, rate, metrics, live_metrics, published,
                             decision.reason, base, alpha_mean, split.counts())
        if self._rank == 0:
            self._log(stats, result)
        if self._world > 1:
            dist.barrier()
        return result

    def close(self) -> None:
        """Release the bus, the store and the metrics file."""
        if self.world_model is not None:
            self.world_model.close()
        if self._publisher:
            self._publisher.close()
        if self._session:
            self._session.close()
        if self._metrics:
            self._metrics.close()
        self._reader.close()

    def _resume(self) -> tuple[DslpNet, Manifest | None]:
        if self.weights.latest() is None:
            return fresh_model(self._cfg), None
        model, manifest = self.weights.load()
        log.info("resuming from weights v%d at step %d", manifest.version, manifest.step)
        return model, manifest

    def _hold_live(self) -> _Live:
        """The trainer's weights, optimiser state and step before a round: the live ones."""
        return _Live(copy.deepcopy(self._module), copy.deepcopy(self.learner.optimizer.state_dict()),
                     self.learner.global_step)

    def _roll_back(self, live: _Live) -> None:
        """Put the trainer back on the live weights, optimiser state and step (every rank)."""
        self._module.load_state_dict(live.model.state_dict())
        self.learner.optimizer.load_state_dict(live.optimizer)
        self.learner.global_step = live.step

    def _validate(self, model: DslpNet, examples: list, alpha_mean: float) -> dict[str, float]:
        """Loss and field metrics on every held-out example, lane-graph scores on `gate_graph_samples` of them."""
        return validate(model, examples, self._cfg, alpha_value=alpha_mean if self._cfg.objective.alpha == "mean"
                        else None) | self._graphs.score(model, examples)

    def _store_ready(self) -> bool:
        return (self._replay_path / "data.mdb").exists()

    def _due(self) -> bool:
        if self._rank != 0 or not self._store_ready():
            return False
        state = self._reader.state()
        new = state.inserted - self._seen
        waited = time.monotonic() - self._last_round_s >= self._cfg.retrain_every_s
        first = self.live is None and self._round == 0
        if not (new >= self._cfg.retrain_every_samples or (new > 0 and (waited or first))):
            return False
        # a round trains on the training places only: held-out and guard samples do not count towards the
        # minimum, and it needs held-out samples to be validated on; else an early round raises and ends the daemon
        split = self._split.split(self._reader)
        return len(split.train) >= self._cfg.min_train_samples and bool(split.held_out)

    def _agree(self, due: bool, stopping: bool) -> tuple[bool, bool]:
        """Rank 0 decides when a round starts and when to stop; every rank follows, so none waits alone
        in a collective of a round the others left."""
        if self._world == 1:
            return due, stopping
        flags = torch.tensor([int(due), int(stopping)], device=self.learner.device)  # nccl sends GPU tensors only
        dist.broadcast(flags, src=0)
        return bool(flags[0].item()), bool(flags[1].item())

    def _publish(self, metrics: dict[str, float], state, split: Split) -> Manifest:
        """Save the candidate as the next version, its parent the live one it trained from, and announce it."""
        manifest = self.weights.save(
            self._module, parent=self.live.version if self.live else None, step=self.learner.global_step,
            data_range={"samples_inserted": state.inserted} | {f"{k}_samples": v for k, v in split.counts().items()},
            metrics=metrics,
        )
        save_optimizer(self._optim_path(manifest.version), self.learner.optimizer, self._module)
        if self._publisher:
            self._publisher.announce(manifest)
        self.live = manifest
        return manifest

    def _optim_path(self, version: int) -> Path:
        return self.weights.path / f"v{version:06d}.optim.safetensors"

    def _log(self, stats, r: RoundResult) -> None:
        step = stats[-1].step  # the candidate's, also when a refused round took the trainer back
        line = {"round": r.round, "step": step, "loss": r.loss, "samples_per_s": round(r.samples_per_s, 3),
                "val": r.metrics, "live_val": r.live_metrics, "gate": r.gate, "alpha_ib_mean": r.alpha_ib_mean,
                "split": r.split, "trained_from": r.trained_from,
                "published": r.published.version if r.published else None, "wall_unix_s": time.time()}
        self._metrics.write(json.dumps(line) + "\n")
        self._metrics.flush()
        log.info("round %d: %d steps to step %d, loss %.4f, %.2f samples/s, val loss %.4f (live %.4f), graph GEO F1 "
                 "%.3f (live %.3f)%s", r.round, r.steps, step, r.loss, r.samples_per_s,
                 r.metrics.get("loss", float("nan")), r.live_metrics.get("loss", float("nan")),
                 r.metrics.get("graph_geo_f1", float("nan")), r.live_metrics.get("graph_geo_f1", float("nan")),
                 f" -> published v{r.published.version}" if r.published else "")
