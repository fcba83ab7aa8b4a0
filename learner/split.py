"""The spatial split of the replay store into training, held-out and guard samples (docs/method.md §13, Leakage).

A place is a `val_region_m` square of one run's world frame. A run's world frame is its robot's first
pose (docs/architecture.md), so the same coordinates in two runs are two places: the frame is the one
the sample's region key names (replay/schema.py `region_frame`). A robot's places whose stable hash
scores below `val_region_share` are held out, within two bounds: it trains on one place at least, so a
robot that has seen one place can learn, and it holds one out once it has two. The split moves only
while a robot has its first few places (those bounds).

Held out are the samples whose pose lies in a held-out place. A sample trains only if no crop the
trainer may cut from it (any heading, augmentation's zoom and shift included) can reach the crop of any
held-out sample: its pose is farther than the guard band, the two crops' reaches, from every held-out
square of its frame. The samples in between are the guard, neither trained on nor scored. Against the
squares, not the held-out samples seen so far, so a sample that trained never falls inside the band
later. Each sample's pose is read once and kept, so a daemon's split decodes only the new samples.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass

import numpy as np

from learner.config import AugmentConfig, LabelConfig, LearnerConfig
from replay.schema import region_frame
from replay.store import ReplayReader

log = logging.getLogger(__name__)

Key = tuple[str, int]  # (robot_id, seq)


@dataclass(frozen=True, slots=True)
class Split:
    """The store's samples by role, each list sorted by (robot_id, seq)."""

    train: list[Key]
    held_out: list[Key]
    guard: list[Key]  # too close to a held-out place to train on, outside it so not scored

    def counts(self) -> dict[str, int]:
        """How many samples each role has (JSON-ready)."""
        return {"train": len(self.train), "held_out": len(self.held_out), "guard": len(self.guard)}


@dataclass(frozen=True, slots=True)
class _Position:
    frame: str  # the run's world frame: robot id and the frame its region key names
    xy_m: tuple[float, float]  # the sample pose, that frame


def place_score(place: str) -> float:
    """A stable pseudo-random number in [0, 1) per place (a place's side does not depend on the rest)."""
    return int.from_bytes(hashlib.sha256(place.encode()).digest()[:8], "big") / 2**64


def crop_reach_m(labels: LabelConfig, augment: AugmentConfig | None = None) -> float:
    """How far (m) from its pose a crop of the training grid reaches: any heading, and with `augment` its zoom
    and shift (learner/augment.py `draw_transform`; the warp keeps the crop's square)."""
    reach = labels.size_px * labels.resolution_m / math.sqrt(2)
    if augment is None or not augment.geometric:
        return reach
    return reach * (1 + augment.zoom_max) + augment.translation_max_m


class SpatialSplit:
    """Verb: `split(reader)`, every time the store may have changed; keeps each sample's pose."""

    def __init__(self, cfg: LearnerConfig) -> None:
        self._share, self._cell_m = cfg.val_region_share, cfg.val_region_m
        # a training crop (augmented) and a held-out one (unaugmented) must not meet
        self.guard_m = crop_reach_m(cfg.labels, cfg.augment) + crop_reach_m(cfg.labels)
        self._where: dict[Key, _Position] = {}

    def split(self, reader: ReplayReader) -> Split:
        """The split of every sample stored now."""
        where = self._locate(reader)
        places: dict[str, dict[tuple[str, int, int], list[Key]]] = {}  # robot -> (frame, ix, iy) -> keys
        for key, pos in sorted(where.items()):
            cell = (pos.frame, *(math.floor(v / self._cell_m) for v in pos.xy_m))
            places.setdefault(key[0], {}).setdefault(cell, []).append(key)
        held: set[tuple[str, int, int]] = set()
        for cells in places.values():
            held |= self._held_out(list(cells))
        train, held_out, guard = [], [], []
        near = self._near_held(where, held)
        for key, pos in sorted(where.items()):
            cell = (pos.frame, *(math.floor(v / self._cell_m) for v in pos.xy_m))
            (held_out if cell in held else guard if key in near else train).append(key)
        return Split(train, held_out, guard)

    def _held_out(self, cells: list[tuple[str, int, int]]) -> set[tuple[str, int, int]]:
        """The cells of one robot it holds out, within the bounds of the module docstring."""
        scores = {c: place_score(f"{c[0]}/{c[1]}_{c[2]}") for c in cells}  # c[0] names the robot
        ranked = sorted(cells, key=scores.get)
        n_held = min(max(sum(v < self._share for v in scores.values()), 1), len(ranked) - 1)
        return set(ranked[:n_held])

    def _near_held(self, where: dict[Key, _Position], held: set[tuple[str, int, int]]) -> set[Key]:
        """Samples whose pose is within the guard band of a held-out square of their frame."""
        near: set[Key] = set()
        for frame in {c[0] for c in held}:
            keys = [k for k, p in where.items() if p.frame == frame]
            xy = np.array([where[k].xy_m for k in keys])  # (N, 2) m
            lo = np.array([c[1:] for c in held if c[0] == frame], np.float64) * self._cell_m  # (K, 2) m
            gap = np.maximum(np.maximum(lo[None] - xy[:, None], xy[:, None] - (lo[None] + self._cell_m)), 0.0)
            dist = np.hypot(gap[..., 0], gap[..., 1]).min(axis=1)  # (N,) m to the nearest held-out square
            near.update(k for k, d in zip(keys, dist, strict=True) if d <= self.guard_m)
        return near

    def _locate(self, reader: ReplayReader) -> dict[Key, _Position]:
        """Frame and position of every stored sample; each sample is decoded once, evicted ones forgotten."""
        frames = {key: f"{key[0]}/{region_frame(region)}"
                  for region in reader.state().regions for key in reader.region_keys(region)}
        for key in frames.keys() - self._where.keys():
            try:
                T = reader.load(*key).T_world_sample
            except KeyError:  # evicted since the index was read
                continue
            self._where[key] = _Position(frames[key], (float(T[0, 3]), float(T[1, 3])))
        for key in self._where.keys() - frames.keys():
            del self._where[key]
        return dict(self._where)


def split_keys(reader: ReplayReader, cfg: LearnerConfig) -> Split:
    """The split of `reader`'s samples under `cfg`'s [learner] val_* keys and crop (a one-off `SpatialSplit`)."""
    return SpatialSplit(cfg).split(reader)
