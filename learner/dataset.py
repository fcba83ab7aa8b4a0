"""Training and validation data from the replay store: a spatial split by region, and a sample stream.

The split is by place, one robot's region key (METHOD.md 13: evaluation regions stay disjoint from
training), decided by a stable hash of the place, so it moves only while a robot has its first few
places (the bounds of `split_keys`). Batches mix samples that are new
since the last round with samples drawn uniformly from all history: the replay is what guards the
model against forgetting the places it learned first.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from core.lifeline import exit_with_parent
from learner.config import LearnerConfig
from learner.labels import Example, LabelMaker
from learner.train import Batch, collate
from replay.schema import Sample
from replay.store import ReplayReader

log = logging.getLogger(__name__)

Key = tuple[str, int]  # (robot_id, seq)


def region_score(place: str) -> float:
    """A stable pseudo-random number in [0, 1) per place key (a place's side does not depend on the rest)."""
    return int.from_bytes(hashlib.sha256(place.encode()).digest()[:8], "big") / 2**64


def split_keys(reader: ReplayReader, share: float) -> tuple[list[Key], list[Key]]:
    """(train keys, validation keys) of every stored sample, split by place (METHOD.md 13).

    A place is one robot's region: a run's world frame is its robot's first pose (DESIGN.md), so
    cell "0_0" of two robots is two places, and keying the split by the cell name alone tied the
    towns of the data-amount rows together (issue 9). A robot's places scoring below `share` are
    held out, within two bounds: it trains on one place at least, so a robot that has seen one
    region can learn, and it validates on one once it has two, so a short drive of a few 100 m
    cells is not all training.
    """
    by_robot: dict[str, dict[str, list[Key]]] = {}
    for region in reader.state().regions:
        for robot_id, seq in reader.region_keys(region):
            by_robot.setdefault(robot_id, {}).setdefault(region, []).append((robot_id, seq))
    train: list[Key] = []
    val: list[Key] = []
    for robot_id, places in sorted(by_robot.items()):
        scores = {region: region_score(f"{robot_id}/{region}") for region in places}
        ranked = sorted(places, key=scores.get)
        n_held = min(max(sum(v < share for v in scores.values()), 1), len(ranked) - 1)
        for i, region in enumerate(ranked):
            (val if i < n_held else train).extend(places[region])
    return train, val


class SampleStream(IterableDataset):
    """Endless augmented training examples: `new_share` from `new`, the rest uniformly from `old`.

    Each DataLoader worker opens its own read-only LMDB handle (LIBRARIES.md 3) and its own RNG.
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
                yield maker.make(sample, rng)
        finally:
            reader.close()


def training_batches(path: Path, new: Sequence[Key], old: Sequence[Key], cfg: LearnerConfig,
                     seed: int) -> Iterator[Batch]:
    """Batches of `cfg.optim.batch_size` from a SampleStream, loaded by `cfg.loader_workers` processes."""
    loader = DataLoader(SampleStream(path, new, old, cfg, seed), batch_size=cfg.optim.batch_size,
                        num_workers=cfg.loader_workers, collate_fn=collate,
                        worker_init_fn=functools.partial(_start_worker, os.getpid()),
                        persistent_workers=False, prefetch_factor=4 if cfg.loader_workers else None,
                        # a forked child cannot reopen an LMDB path its parent has open (LIBRARIES.md 3)
                        multiprocessing_context="forkserver" if cfg.loader_workers else None)
    return iter(loader)


def validation_examples(reader: ReplayReader, keys: Sequence[Key], cfg: LearnerConfig,
                        prepare: Callable[[Sample], Sample] | None = None) -> list[Example]:
    """A fixed, evenly spread subset of the held-out samples, unaugmented (METHOD.md 8: never augment evaluation);
    `prepare` turns each sample first (the world model's completion, learner/world_model/round.py)."""
    if not keys:
        return []
    pick = np.unique(np.linspace(0, len(keys) - 1, min(len(keys), cfg.val_max_samples)).round().astype(int))
    maker = LabelMaker(cfg.labels, cfg.augment, train=False)  # the input crop the rows train on
    rng = np.random.default_rng(0)
    out = []
    for i in pick:
        try:
            sample = reader.load(*keys[i])
            out.append(maker.make(prepare(sample) if prepare else sample, rng))
        except KeyError:
            continue
    return out


def _start_worker(learner_pid: int, _worker_id: int) -> None:
    torch.set_num_threads(1)  # workers share the cores with the trainer and the agent (LIBRARIES.md 7)
    # a forkserver's child: torch's own watchdog follows the forkserver, which outlived a killed learner (issue 7)
    exit_with_parent(learner_pid)
