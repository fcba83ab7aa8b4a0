"""Training and validation data from the replay store: the sample stream, held-out examples, the mean α_IB.

Which samples train and which are held out is learner/split.py's. Batches mix samples that are new
since the last round with samples drawn uniformly from all history: the replay is what guards the
model against forgetting the places it learned first.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from core.lifeline import exit_with_parent
from learner.config import LearnerConfig
from learner.labels import Example, LabelMaker
from learner.objectives import alpha_ib
from learner.train import Batch, collate
from replay.schema import LanePolyline, Sample, Trajectory
from replay.store import ReplayReader

log = logging.getLogger(__name__)

Key = tuple[str, int]  # (robot_id, seq)


class SampleStream(IterableDataset):
    """Endless augmented training examples: `new_share` from `new`, the rest uniformly from `old`.

    Each DataLoader worker opens its own read-only LMDB handle (docs/libraries.md §3) and its own RNG.
    """

    def __init__(self, path: Path, new: Sequence[Key], old: Sequence[Key], cfg: LearnerConfig, seed: int) -> None:
        self._path, self._new, self._old = Path(path), list(new), list(old)
        self._cfg, self._seed = cfg, seed

    def __iter__(self) -> Iterator[Example]:
        info = get_worker_info()
        rng = np.random.default_rng([self._seed, info.id if info else 0])
        reader = ReplayReader(self._path)
        maker = LabelMaker(self._cfg.labels, self._cfg.augment, train=True)
        try:
            while True:
                pool = self._new if self._new and rng.random() < self._cfg.new_share else self._old
                try:
                    sample = reader.load(*pool[int(rng.integers(len(pool)))])
                except KeyError:  # evicted since the round was planned
                    continue
                if (example := maker.make_or_skip(sample, rng)) is not None:
                    yield example
        finally:
            reader.close()


def training_batches(path: Path, new: Sequence[Key], old: Sequence[Key], cfg: LearnerConfig,
                     seed: int) -> Iterator[Batch]:
    """Batches of `cfg.optim.batch_size` from a SampleStream, loaded by `cfg.loader_workers` processes."""
    loader = DataLoader(SampleStream(path, new, old, cfg, seed), batch_size=cfg.optim.batch_size,
                        num_workers=cfg.loader_workers, collate_fn=collate, pin_memory=cfg.pin_memory,
                        worker_init_fn=functools.partial(_start_worker, os.getpid()),
                        persistent_workers=False, prefetch_factor=4 if cfg.loader_workers else None,
                        # a forked child cannot reopen an LMDB path its parent has open (docs/libraries.md §3)
                        multiprocessing_context="forkserver" if cfg.loader_workers else None)
    return iter(loader)


@dataclass(frozen=True, slots=True)
class HeldOutExample(Example):
    """A validation example and what the gate scores the lane graph fitted to its field against (sample frame)."""

    trajectories: tuple[Trajectory, ...] = ()  # the sample's full-window trajectories, its labels' source
    gt_lanes: tuple[LanePolyline, ...] = ()  # simulation only: for the record, never for the decision


def spread(n: int, cap: int) -> np.ndarray:
    """Up to `cap` indices evenly spread over range(n), first and last included."""
    return np.unique(np.linspace(0, n - 1, min(n, cap)).round().astype(int)) if n else np.zeros(0, int)


def validation_examples(reader: ReplayReader, keys: Sequence[Key], cfg: LearnerConfig,
                        prepare: Callable[[Sample], Sample] | None = None) -> list[HeldOutExample]:
    """A fixed, evenly spread subset of the held-out samples, unaugmented (docs/method.md §8: never augment
    evaluation); `prepare` turns each sample first (the world model's completion, learner/world_model/round.py)."""
    maker = LabelMaker(cfg.labels, cfg.augment, train=False)  # the input crop the rows train on
    rng = np.random.default_rng(0)
    out = []
    for i in spread(len(keys), cfg.val_max_samples):
        try:
            sample = reader.load(*keys[i])
        except KeyError:  # evicted since the split
            continue
        example = maker.make_or_skip(prepare(sample) if prepare else sample, rng)
        if example is None:  # logged and counted by the maker
            continue
        out.append(HeldOutExample(**{f: getattr(example, f) for f in Example.__dataclass_fields__},
                                  trajectories=sample.trajectories, gt_lanes=sample.gt_lanes))
    return out


class AlphaIbMean:
    """Verb: `of(reader, keys)`, the mean α_IB of training samples (docs/method.md §6), per-sample values kept.

    α_IB = (N_pos + 1) / N_obs of each sample's unaugmented label on the training grid, over the
    `alpha_mean_samples` keys of lowest hash: a subset that changes little as the store grows.
    """

    def __init__(self, cfg: LearnerConfig) -> None:
        self._maker = LabelMaker(cfg.labels, cfg.augment, train=False)
        self._cap = cfg.objective.alpha_mean_samples
        self._alpha: dict[Key, float] = {}

    def of(self, reader: ReplayReader, keys: Sequence[Key]) -> float:
        """The mean over (a capped subset of) `keys`; NaN without any."""
        pick = sorted(keys, key=lambda k: hashlib.sha256(f"{k[0]}/{k[1]}".encode()).digest())[: self._cap]
        self._alpha = {k: self._alpha[k] for k in pick if k in self._alpha}
        for key in pick:
            if key in self._alpha:
                continue
            try:
                example = self._maker.make_or_skip(reader.load(*key), np.random.default_rng(0))
            except KeyError:  # evicted since the split
                continue
            if example is None:  # logged and counted by the maker
                continue
            n_pos, n_obs = (torch.tensor([float(x.sum())]) for x in (example.slp_label, example.drivable))
            self._alpha[key] = float(alpha_ib(n_pos, n_obs)[0])
        return float(np.mean(list(self._alpha.values()))) if self._alpha else float("nan")


def _start_worker(learner_pid: int, _worker_id: int) -> None:
    torch.set_num_threads(1)  # workers share the cores with the trainer and the agent (docs/libraries.md §7)
    # a forkserver's child: torch's own watchdog follows the forkserver, which outlived a killed learner
    exit_with_parent(learner_pid)
