"""How well completions x_hat agree with x_full, and how diverse they are (docs/method.md §12).

Road is r > 0.5. On every pair, cells observed in x_full are split into *observed* (also seen in x)
and *unobserved* (seen only later); on each split the road of x_full is compared with three
candidates: the partial observation as DSLP would see it without the world model (road observed in
x, plus the dilated conditioning trajectories), each of `draws` completions x_hat, and each raw
sample (the model's draw upsampled, before `composite` puts the observation back: on observed cells
x_hat equals the partial observation by construction). IoU is per pair, then averaged over pairs
with a non-empty union (docs/method.md §10 does the same for graphs). Diversity of the raw samples'
road: the mean share of cells where two draws disagree, and the mean per-cell std over the draws.
Works on any pairs: synthetic ones in tests and tools, replay samples through `PairMaker` later.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional

from agent.models.world_model.net import MAX_TRIES, WorldModelNet, complete_batch, condition, dilate3
from learner.world_model.data import Pair

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CompletionScores:
    """Means over the scored pairs; IoUs of road against x_full road on each split of the cells."""

    pairs: int
    iou_observed_partial: float
    iou_observed_completed: float
    iou_observed_sample: float
    iou_unobserved_partial: float
    iou_unobserved_completed: float
    diversity_observed: float  # mean pairwise share of cells where two draws disagree on road
    diversity_unobserved: float
    std_observed: float  # mean per-cell std of road (0/1) over the draws
    std_unobserved: float
    coverage: float  # mean share of trajectory cells with r_hat = 1
    accepted: float  # share of completions with full coverage within the tries


def iou(a: np.ndarray, b: np.ndarray, region: np.ndarray) -> float:
    """|a & b| / |a | b| inside `region` ((N, N) bools); NaN for an empty union."""
    union = ((a | b) & region).sum()
    return float((a & b & region).sum() / union) if union else float("nan")


def disagreement(roads: np.ndarray, region: np.ndarray) -> float:
    """Mean over draw pairs of the share of `region` where two (D, N, N) road maps differ; NaN if empty."""
    if region.sum() == 0 or len(roads) < 2:
        return float("nan")
    pairs = itertools.combinations(range(len(roads)), 2)
    return float(np.mean([(roads[i] != roads[j])[region].mean() for i, j in pairs]))


def road_std(roads: np.ndarray, region: np.ndarray) -> float:
    """Mean over `region` of the per-cell std of (D, N, N) road maps; NaN if empty."""
    return float(roads.std(axis=0)[region].mean()) if region.sum() else float("nan")


def partial_road(pair: Pair) -> np.ndarray:
    """(N, N) bool road known without a world model: observed road and the dilated trajectory cells."""
    traj = dilate3(torch.from_numpy(pair.traj)[None])[0].numpy()
    return (pair.observed & (pair.present[0] > 0.5)) | traj


@torch.inference_mode()
def raw_samples(model: WorldModelNet, bev: torch.Tensor, observed: torch.Tensor, traj: torch.Tensor, *,
                generator: torch.Generator) -> np.ndarray:
    """(B, N, N) bool road of one raw draw per input, upsampled to the input grid (no rejection, no composite)."""
    acts = model.encode(condition(bev, observed, traj, model.args.scale))
    road = model.sample(acts, generator)[:, :1]
    return functional.interpolate(road, size=bev.shape[-2:], mode="nearest")[:, 0].numpy() > 0.5


def completion_scores(
    model: WorldModelNet, pairs: Iterable[Pair], *, draws: int = 4, tries: int = MAX_TRIES, seed: int = 0
) -> CompletionScores:
    """Score `draws` completions of each pair (unaugmented pairs: `PairMaker(..., train=False)`)."""
    generator = torch.Generator().manual_seed(seed)
    model.eval()
    rows = []
    for pair in pairs:
        rep = [torch.from_numpy(np.repeat(a[None], draws, axis=0)) for a in (pair.present, pair.observed, pair.traj)]
        x_hat, cov, _ = complete_batch(model, *rep, tries=tries, generator=generator)
        roads = x_hat[:, 0].numpy() > 0.5
        raw = raw_samples(model, *rep, generator=generator)
        truth = pair.full_observed & (pair.full[0] > 0.5)
        seen, unseen = pair.full_observed & pair.observed, pair.full_observed & ~pair.observed
        known = partial_road(pair)
        rows.append([
            iou(known, truth, seen),
            np.nanmean([iou(r, truth, seen) for r in roads]),
            np.nanmean([iou(r, truth, seen) for r in raw]),
            iou(known, truth, unseen),
            np.nanmean([iou(r, truth, unseen) for r in roads]),
            disagreement(raw, seen),
            disagreement(raw, unseen),
            road_std(raw, seen),
            road_std(raw, unseen),
            float(cov.mean()),
            float((cov >= 1.0).float().mean()),
        ])
    if not rows:
        raise ValueError("no pairs to score")
    with np.errstate(all="ignore"):
        means = np.nanmean(np.array(rows, dtype=np.float64), axis=0)
    return CompletionScores(len(rows), *(float(m) for m in means))
