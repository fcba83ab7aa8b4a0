"""The continual learner: watches the replay store, trains in rounds, gates on validation, publishes.

A round starts when `retrain_every_samples` new samples arrived, or `retrain_every_s` passed with
at least one. It runs `steps_per_round` steps from the live weights on batches that mix new and
old samples, validates the result and the live version on the same held-out regions, and
publishes the new version only if it does not regress (METHOD.md 7; issue: the learner daemon).
Under `torchrun` every rank trains (DistributedDataParallel) and rank 0 validates and publishes.
"""

from __future__ import annotations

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

from agent.models.dslp import DslpNet
from core.bus import open_session
from core.errors import ReplayError
from learner.checkpoint import load_optimizer, save_optimizer
from learner.config import LearnerSettings
from learner.dataset import split_keys, training_batches, validation_examples
from learner.gate import passes_gate, validate
from learner.publisher import WeightsPublisher
from learner.train import Learner, fresh_model
from learner.weights import Manifest, WeightsDir
from learner.world_model.round import WorldModelRounds
from replay.store import ReplayReader

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class RoundResult:
    """What one round did."""

    round: int
    steps: int
    loss: float
    samples_per_s: float
    metrics: dict[str, float]
    live_metrics: dict[str, float]
    published: Manifest | None


class LearnerDaemon:
    """Verbs: `round()` trains once; `serve(stop)` trains whenever enough new data arrived."""

    def __init__(self, settings: LearnerSettings, replay_path: Path, out_dir: Path, *, device: str = "cpu",
                 announce: bool = True) -> None:
        self._cfg = settings.learner
        self._replay_path = Path(replay_path)
        self._reader = ReplayReader(self._replay_path)
        self._rank = dist.get_rank() if dist.is_initialized() else 0
        self._world = dist.get_world_size() if dist.is_initialized() else 1
        key = os.environ.get(self._cfg.hmac_key_env, "").encode() or None
        self.weights = WeightsDir(out_dir / "weights", hmac_key=key)
        self._metrics = (out_dir / "metrics.jsonl").open("a") if self._rank == 0 else None
        self._session = open_session(settings.bus) if announce and self._rank == 0 else None
        self._publisher = WeightsPublisher(self._session, self.weights) if self._session else None
        torch.set_num_threads(self._cfg.torch_threads)
        model, self.live = self._resume()
        if self._world > 1:
            model = DistributedDataParallel(model)
        self.learner = Learner(self._cfg, iter(()), model=model, device=device,
                               step=self.live.step if self.live else 0, round_steps=self._cfg.steps_per_round)
        if self.live is not None:
            load_optimizer(self._optim_path(self.live.version), self.learner.optimizer, self._module)
            if self._publisher:
                self._publisher.announce(self.live)  # a restarted learner re-announces what is live
        # [learner.world_model] enabled: the world model trains first each round, DSLP on its x_hat (METHOD.md 12)
        self.world_model = (WorldModelRounds(self._cfg, self._replay_path, self.weights.path, hmac_key=key,
                                             session=self._session)
                            if self._cfg.world_model.enabled else None)
        self._seen = self._reader.state().inserted if self._store_ready() else 0
        self._last_round_s = time.monotonic()
        self._round = 0

    @property
    def _module(self) -> DslpNet:
        model = self.learner.model
        return model.module if isinstance(model, DistributedDataParallel) else model

    def serve(self, stop: threading.Event, max_steps: int | None = None) -> None:
        """Train round after round until `stop` (or `max_steps` optimiser steps in total)."""
        while not stop.is_set() and (max_steps is None or self.learner.global_step < max_steps):
            if self._agree(self._due()):
                self.round()
            else:
                stop.wait(self._cfg.poll_s)

    def round(self, steps: int | None = None) -> RoundResult:
        """Train one round from the live weights, validate, publish if it passes the gate."""
        # a fresh learner's first round is short, so a new robot runs trained weights soon after its first samples
        steps = steps or (self._cfg.first_round_steps if self.live is None else self._cfg.steps_per_round)
        state = self._reader.state()
        train, val = split_keys(self._reader, self._cfg.val_region_share)
        if len(train) < self._cfg.min_train_samples:
            raise ReplayError(f"{self._replay_path}: {len(train)} training samples, the learner needs "
                              f"[learner] min_train_samples = {self._cfg.min_train_samples}; drive longer")
        fresh = set(self._reader.newest_keys(max(state.inserted - self._seen, 0)))
        new = [k for k in train if k in fresh]
        self._round += 1
        seed = hash((self._cfg.seed, self._round, self._rank)) % 2**32
        if self.world_model is not None:
            self.world_model.train(train, steps, seed)
            self.learner.feed(self.world_model.dslp_batches(train, seed))
        else:
            self.learner.feed(training_batches(self._replay_path, new, train, self._cfg, seed))
        t0 = time.perf_counter()
        with Progress(TextColumn("round {task.fields[round]}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("loss {task.fields[loss]:.3f}  {task.fields[rate]:.2f} samples/s"),
                      TimeRemainingColumn(), disable=self._rank != 0) as progress:
            task = progress.add_task("train", total=steps, round=self._round, loss=float("nan"), rate=0.0)

            first_step = self.learner.global_step

            def show(s) -> None:
                done = s.step - first_step
                progress.update(task, advance=1, loss=s.loss, rate=done * s.samples / (time.perf_counter() - t0))

            stats = self.learner.run(steps, on_step=show)
        rate = sum(s.samples for s in stats) / (time.perf_counter() - t0)
        self._seen, self._last_round_s = state.inserted, time.monotonic()
        published, metrics, live_metrics = None, {}, {}
        if self._rank == 0:
            examples = (self.world_model.validation_examples(self._reader, val) if self.world_model is not None
                        else validation_examples(self._reader, val, self._cfg))
            metrics = validate(self._module, examples, self._cfg)
            live_metrics = validate(self._live_model(), examples, self._cfg) if self.live else {}
            if passes_gate(metrics, live_metrics, self._cfg.gate_tolerance):
                published = self._publish(metrics, state, len(train))
            else:
                log.info("round %d: validation loss %.4f regressed from %.4f; v%d stays live", self._round,
                         metrics["loss"], live_metrics["loss"], self.live.version)
            self._log(stats, rate, metrics, live_metrics, published)
        if self._world > 1:
            dist.barrier()
        return RoundResult(self._round, len(stats), stats[-1].loss, rate, metrics, live_metrics, published)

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

    def _live_model(self) -> DslpNet:
        return self.weights.load(self.live.version)[0]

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
        # a round trains on the training regions only: held-out samples do not count towards the minimum,
        # else an early round raises and ends the daemon (issue 7: the agent's learner child died of it)
        train, _ = split_keys(self._reader, self._cfg.val_region_share)
        return len(train) >= self._cfg.min_train_samples

    def _agree(self, due: bool) -> bool:
        """Rank 0 decides when a round starts; every rank follows."""
        if self._world == 1:
            return due
        flag = torch.tensor([int(due)])
        dist.broadcast(flag, src=0)
        return bool(flag.item())

    def _publish(self, metrics: dict[str, float], state, n_train: int) -> Manifest:
        manifest = self.weights.save(
            self._module, parent=self.live.version if self.live else None, step=self.learner.global_step,
            data_range={"samples_inserted": state.inserted, "train_samples": n_train}, metrics=metrics,
        )
        save_optimizer(self._optim_path(manifest.version), self.learner.optimizer, self._module)
        if self._publisher:
            self._publisher.announce(manifest)
        self.live = manifest
        return manifest

    def _optim_path(self, version: int) -> Path:
        return self.weights.path / f"v{version:06d}.optim.safetensors"

    def _log(self, stats, rate, metrics, live_metrics, published) -> None:
        line = {"round": self._round, "step": self.learner.global_step, "loss": stats[-1].loss,
                "samples_per_s": round(rate, 3), "val": metrics, "live_val": live_metrics,
                "published": published.version if published else None, "wall_unix_s": time.time()}
        self._metrics.write(json.dumps(line) + "\n")
        self._metrics.flush()
        log.info("round %d: %d steps to step %d, loss %.4f, %.2f samples/s, val loss %.4f%s", self._round,
                 len(stats), self.learner.global_step, stats[-1].loss, rate, metrics.get("loss", float("nan")),
                 f" -> published v{published.version}" if published else "")
