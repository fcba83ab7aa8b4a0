"""From stored `Sample`s to world-model training pairs, and to DSLP training samples on completions x_hat.

A pair is (x_present, m, trajectory cells, x_full, m_full) on the training grid under one geometric
draw T (docs/method.md §8): the robot's own (present, full) crops, no pseudo-GT (docs/method.md §12, ours). The
trajectory cells come from the present part of each track (t <= t_s), or from all of it with
`condition = "all"`, the paper's setting (docs/method.md §12, Conditioning on the future).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

from agent.lanes.raster import Grid, draw_polylines, metric_to_pixel, pixel_to_metric
from agent.models.world_model.net import WorldModelNet, complete_batch
from learner.augment import UNOBSERVED, Transform, camera_dropped, draw_transform, drop_camera, identity
from learner.config import AugmentConfig
from learner.labels import LabelMaker, stored_bev
from learner.train import Batch, sample_batches
from replay.schema import Sample, Trajectory, from_unit_u8, to_unit_u8

log = logging.getLogger(__name__)

Condition = Literal["present", "all"]


@dataclass(frozen=True, slots=True)
class Pair:
    """One world-model training pair on the training grid (heading-up unless augmented)."""

    present: np.ndarray  # (9, N, N) float32 in [0, 1], docs/method.md §2
    observed: np.ndarray  # (N, N) bool m of the present crop, from its counts
    traj: np.ndarray  # (N, N) bool 1-px cells of the conditioning trajectories
    full: np.ndarray  # (9, N, N) float32 in [0, 1]
    full_observed: np.ndarray  # (N, N) bool, cells observed in x_full


class PairBatch(NamedTuple):
    """A stack of pairs as tensors; shapes as in `Pair` with a leading batch axis B."""

    present: Tensor
    observed: Tensor
    traj: Tensor
    full: Tensor
    full_observed: Tensor


def collate_pairs(pairs: Sequence[Pair]) -> PairBatch:
    """Stack pairs into a batch (CPU tensors)."""
    return PairBatch(*(torch.from_numpy(np.stack([getattr(p, f) for p in pairs])) for f in PairBatch._fields))


def trajectory_cells(
    trajectories: Iterable[Trajectory], t: Transform, src: Grid, grid: Grid, condition: Condition
) -> np.ndarray:
    """(N, N) bool: the trajectories (their t <= t_s part unless `condition` is "all") drawn 1 px wide through T."""
    polylines = []
    for tr in trajectories:
        xy = tr.xy_m if condition == "all" else tr.xy_m[tr.t_s <= 0]
        if len(xy) >= 2:
            polylines.append(pixel_to_metric(t.polyline(metric_to_pixel(xy.astype(np.float64), src)), grid))
    return draw_polylines(polylines, grid, width_px=1)


class PairMaker:
    """Turns samples into pairs; `train` draws the geometric augmentation, otherwise the centred crop."""

    def __init__(self, grid: Grid, augment: AugmentConfig, *, train: bool, condition: Condition) -> None:
        self._augment = augment
        self._dropout = train  # camera dropout on training pairs (`[learner.augment] camera_dropout`)
        self._train = train and augment.geometric
        self._condition = condition
        self.grid = grid  # the training grid (`[learner.labels]` size_px and resolution_m)

    def transform(self, sample: Sample, rng: np.random.Generator) -> Transform:
        """The geometric draw for `sample` (the identity crop unless training)."""
        src = (sample.present.shape[-1], sample.resolution_m, self.grid.size_px, self.grid.resolution_m)
        return draw_transform(rng, self._augment, *src) if self._train else identity(*src)

    def make(self, sample: Sample, rng: np.random.Generator) -> Pair:
        """The pair of `sample` under a fresh draw from `rng`; a training pair may lose its camera layers."""
        pair = self.make_with(sample, self.transform(sample, rng))
        if self._dropout and camera_dropped(rng, self._augment):
            pair = dataclasses.replace(pair, present=drop_camera(pair.present), full=drop_camera(pair.full))
        return pair

    def make_with(self, sample: Sample, t: Transform) -> Pair:
        """The pair of `sample` under the draw `t`."""
        src = Grid(size_px=sample.present.shape[-1], resolution_m=sample.resolution_m)
        return Pair(
            present=t.remap(stored_bev(sample.present, sample.present_count), UNOBSERVED),
            observed=t.remap(sample.present_count[None], 0.0, nearest=True)[0] > 0,
            traj=trajectory_cells(sample.trajectories, t, src, self.grid, self._condition),
            full=t.remap(stored_bev(sample.full, sample.full_count), UNOBSERVED),
            full_observed=t.remap(sample.full_count[None], 0.0, nearest=True)[0] > 0,
        )


def pair_batches(
    samples: Iterable[Sample], maker: PairMaker, batch_size: int, rng: np.random.Generator
) -> Iterator[PairBatch]:
    """Group `samples` into batches of `batch_size` pairs (a short last batch is dropped)."""
    it = iter(samples)
    while chunk := list(itertools.islice(it, batch_size)):
        if len(chunk) < batch_size:
            return
        yield collate_pairs([maker.make(s, rng) for s in chunk])


class Completer:
    """Replaces a sample's present crop by a completion x_hat of it, for DSLP training (docs/method.md §7, 12)."""

    def __init__(
        self, model: WorldModelNet, grid: Grid, *, condition: Condition, tries: int, generator: torch.Generator
    ) -> None:
        self.model = model  # newer world-model weights are swapped in by assigning this between batches
        self._maker = PairMaker(grid, AugmentConfig(geometric=False), train=False, condition=condition)
        self._tries = tries
        self._generator = generator

    def complete(self, sample: Sample) -> Sample:
        """`sample` on the training grid, unaugmented, with present := x_hat observed everywhere."""
        grid = self._maker.grid
        t = identity(sample.present.shape[-1], sample.resolution_m, grid.size_px, grid.resolution_m)
        pair = self._maker.make_with(sample, t)
        self.model.eval()
        x_hat, _, _ = complete_batch(
            self.model, torch.from_numpy(pair.present)[None], torch.from_numpy(pair.observed)[None],
            torch.from_numpy(pair.traj)[None], tries=self._tries, generator=self._generator,
        )
        static = t.remap(from_unit_u8(sample.static_vehicles)[None], 0.0, nearest=True)[0]
        return dataclasses.replace(
            sample,
            resolution_m=grid.resolution_m,
            present=to_unit_u8(x_hat[0].numpy()),
            present_count=np.ones((grid.size_px, grid.size_px), np.uint8),
            full=to_unit_u8(pair.full),
            full_count=pair.full_observed.astype(np.uint8),
            static_vehicles=to_unit_u8(static),
        )


def completed_batches(
    samples: Iterable[Sample], completer: Completer, maker: LabelMaker, batch_size: int, rng: np.random.Generator
) -> Iterator[Batch]:
    """DSLP batches on completions x_hat, with D = {r_hat > 0} (docs/method.md §6, with the world model)."""
    for batch in sample_batches(map(completer.complete, samples), maker, batch_size, rng):
        yield batch._replace(drivable=batch.bev[:, 0] > 0)
