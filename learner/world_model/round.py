"""The world model inside the learner's rounds (docs/method.md §7 and §12): train it, save its own version
line, and make the round's DSLP batches from its completions x_hat, as the paper trains DSLP.

`learner/daemon.py` holds one `WorldModelRounds` when `[learner.world_model] enabled`. Each round it
first takes `steps` world-model steps on (x_present, x_full) pairs of the training regions
(geometrically augmented, docs/method.md §8), saves the EMA weights as the next `wm-vNNNNNN`, announces
it on `dslp/world_model/announce` for the agents to hot-swap ("published and hot-swapped
like the DSLP weights"), and then feeds DSLP with batches whose present crop is a completion x_hat
by those weights.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
import zenoh

from agent.lanes.raster import Grid
from agent.models.world_model.net import WorldModelArgs, WorldModelNet, grid_mismatch, grid_scale
from agent.weights.manifest import Manifest
from core.errors import ConfigError, WeightsError
from learner.config import LearnerConfig
from learner.dataset import validation_examples
from learner.labels import Example, LabelMaker
from learner.publisher import WeightsPublisher
from learner.train import Batch
from learner.weights import WeightsDir
from learner.world_model.data import Completer, PairMaker, completed_batches, pair_batches
from learner.world_model.train import WorldModelLearner
from replay.schema import Sample
from replay.store import ReplayReader

log = logging.getLogger(__name__)

Key = tuple[str, int]  # (robot_id, seq)


def replay_samples(path: Path, keys: Sequence[Key], rng: np.random.Generator) -> Iterator[Sample]:
    """Endless samples drawn uniformly from `keys` (ones evicted since the round was planned are skipped)."""
    reader = ReplayReader(path)
    try:
        while True:
            try:
                yield reader.load(*keys[int(rng.integers(len(keys)))])
            except KeyError:
                continue
    finally:
        reader.close()


class WorldModelRounds:
    """Verbs: `train` once per round, then `dslp_batches` for that round's DSLP steps; `close`."""

    def __init__(self, cfg: LearnerConfig, replay_path: Path, weights_dir: Path, *,
                 hmac_key: bytes | None = None, session: zenoh.Session | None = None) -> None:
        """`session`: announce each version there (None: offline, or a rank that does not publish)."""
        self._cfg, self._replay_path = cfg, Path(replay_path)
        self.weights = WeightsDir(weights_dir, kind="world_model", hmac_key=hmac_key)
        self._grid = Grid(cfg.labels.size_px, cfg.labels.resolution_m)
        # the model's 1.6 m cells on the learner's crop: scale 4 on the fast profile's 0.4 m
        args = WorldModelArgs(scale=grid_scale(cfg.labels.resolution_m))
        if (problem := grid_mismatch(args, cfg.labels.size_px, cfg.labels.resolution_m)) is not None:
            raise ConfigError(f"[learner.labels]: {problem}")
        live = self.weights.latest()
        if live is None:
            torch.manual_seed(cfg.seed)
            model = WorldModelNet(args)
        else:
            model = self.weights.load(live.version)[0]
            if (problem := grid_mismatch(model.args, cfg.labels.size_px, cfg.labels.resolution_m)) is not None:
                raise WeightsError(f"{self.weights.path}: wm-v{live.version} cannot resume on this grid: {problem}; "
                                   "move its wm-v files away to train a new line")
            log.info("world model resumes from wm-v%d at step %d", live.version, live.step)
        self.live: Manifest | None = live
        self.learner = WorldModelLearner(cfg.world_model, iter(()), model=model, step=live.step if live else 0)
        self._publisher = WeightsPublisher(session, self.weights, alive=False) if session is not None else None
        if self._publisher is not None and live is not None:
            self._publisher.announce(live)  # a restarted learner re-announces what is live

    def train(self, train_keys: Sequence[Key], steps: int, seed: int) -> Manifest:
        """`steps` world-model steps on pairs of `train_keys`, then save the EMA weights as the next version."""
        wm = self._cfg.world_model
        rng = np.random.default_rng(seed)
        maker = PairMaker(self._grid, self._cfg.augment, train=True, condition=wm.condition)
        self.learner.feed(pair_batches(replay_samples(self._replay_path, train_keys, rng), maker, wm.batch_size, rng))
        stats = self.learner.run(steps)
        self.live = self.weights.save(self.learner.inference_model, parent=self.live.version if self.live else None,
                                      step=self.learner.global_step, metrics={"loss": stats[-1].loss})
        if self._publisher is not None:
            self._publisher.announce(self.live)
        return self.live

    def close(self) -> None:
        """Undeclare the publisher."""
        if self._publisher is not None:
            self._publisher.close()

    def validation_examples(self, reader: ReplayReader, keys: Sequence[Key]) -> list[Example]:
        """The round's validation examples on completions x_hat by the live world model, D = {r_hat > 0}: DSLP is
        gated on the input it trains on and the agent feeds it (gated on x, rounds trained on x_hat regressed and
        were never published). Seeded, so the new and the live net see the same completions."""
        wm = self._cfg.world_model
        completer = Completer(self.learner.inference_model, self._grid, condition=wm.condition, tries=wm.tries,
                              generator=torch.Generator().manual_seed(self._cfg.seed))
        examples = validation_examples(reader, keys, self._cfg, prepare=completer.complete)
        return [dataclasses.replace(e, drivable=e.bev[0] > 0) for e in examples]

    def dslp_batches(self, train_keys: Sequence[Key], seed: int) -> Iterator[Batch]:
        """DSLP batches of `[learner.optim] batch_size` on completions x_hat by the live world model."""
        wm = self._cfg.world_model
        rng = np.random.default_rng(seed)
        completer = Completer(self.learner.inference_model, self._grid, condition=wm.condition, tries=wm.tries,
                              generator=torch.Generator().manual_seed(seed))
        maker = LabelMaker(self._cfg.labels, self._cfg.augment, train=True)
        samples = replay_samples(self._replay_path, train_keys, rng)
        return completed_batches(samples, completer, maker, self._cfg.optim.batch_size, rng)
