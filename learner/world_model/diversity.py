"""Where the world model's completions differ ("samples are diverse where the future is
uncertain"; docs/method.md §12).

Two measures over `draws` completions of each pair, region by region:

- *disagreement* of the completed road (r_hat > 0.5 of x_hat after rejection and `composite`, what DSLP
  sees): the mean over pairs of draws of the share of cells where two completions differ. On observed cells it
  is 0 by construction (x_hat keeps the observation there), so only unobserved cells can answer the question.
- the law of total variance of the decoder's road. For z ~ q_phi (one top-down pass, temperature 1) the
  mixture gives p = P(r_hat = 1 | z) per model cell. A road draw's variance p_bar (1 - p_bar) is the sum of
  *between_z*, Var_z(p) (structure: where the road goes, which differs from one z to the next), and *within_z*,
  E_z[p (1 - p)] (the per-cell noise of p(x|z), independent between cells: speckle). A model whose z is
  unused on some cells has between_z ~ 0 there, whatever its disagreement.

Regions, on the crop's N x N cells: `observed` (seen in x) and `unobserved`. The unobserved cells are split
twice: `future_road` / `future_off_road` (x_full saw them, as road / not road) / `unseen` (x_full did not see
them either), and `near` / `far` (within / beyond `near_m` of the road known without a world model,
`partial_road`). A region's measures are averaged over its cells per pair, then over the pairs that have it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt
from torch.nn import functional

from agent.models.world_model.mixture import Mixture, road_probability
from agent.models.world_model.net import MAX_TRIES, WorldModelNet, complete_batch, condition
from learner.world_model.data import Pair
from learner.world_model.evaluation import disagreement, partial_road

log = logging.getLogger(__name__)

REGIONS = ("observed", "unobserved", "future_road", "future_off_road", "unseen", "near", "far")


@dataclass(frozen=True, slots=True)
class RegionDiversity:
    """One region's means over the pairs that have it."""

    pairs: int  # pairs with at least one cell in the region
    share: float  # mean share of the crop's cells in the region
    disagreement: float  # completed road: mean share of cells where two draws differ
    between_z: float  # Var_z P(r_hat = 1 | z), mean over the region's cells
    within_z: float  # E_z[p (1 - p)], mean over the region's cells


def regions(pair: Pair, near_m: float, resolution_m: float) -> dict[str, np.ndarray]:
    """(N, N) bool masks of `REGIONS` for one pair."""
    unobserved = ~pair.observed
    future_road = unobserved & pair.full_observed & (pair.full[0] > 0.5)
    known = partial_road(pair)
    near = distance_transform_edt(~known) * resolution_m <= near_m if known.any() else np.zeros_like(known)
    return {"observed": pair.observed, "unobserved": unobserved, "future_road": future_road,
            "future_off_road": unobserved & pair.full_observed & ~future_road,
            "unseen": unobserved & ~pair.full_observed, "near": unobserved & near, "far": unobserved & ~near}


@torch.inference_mode()
def road_probabilities(model: WorldModelNet, bev: torch.Tensor, observed: torch.Tensor, traj: torch.Tensor, *,
                       generator: torch.Generator) -> torch.Tensor:
    """(B, N, N) P(r_hat = 1 | z) for one z ~ q_phi per input, upsampled to the input grid (no rejection)."""
    acts = model.encode(condition(bev, observed, traj, model.args.scale))
    mix: Mixture = model.decoder.run(acts, lambda layer, h, level: layer.sample_step(h, acts[level], generator))
    return functional.interpolate(road_probability(mix)[:, None], size=bev.shape[-2:], mode="nearest")[:, 0]


def diversity_scores(model: WorldModelNet, pairs: Iterable[Pair], *, resolution_m: float, draws: int = 8,
                     tries: int = MAX_TRIES, near_m: float = 8.0, seed: int = 0) -> dict[str, RegionDiversity]:
    """`RegionDiversity` of each of `REGIONS` over `draws` completions of each pair (unaugmented pairs)."""
    if draws < 2:
        raise ValueError(f"diversity needs at least 2 draws, got {draws}")
    generator = torch.Generator().manual_seed(seed)
    model.eval()
    rows: dict[str, list[list[float]]] = {name: [] for name in REGIONS}
    for pair in pairs:
        rep = [torch.from_numpy(np.repeat(a[None], draws, axis=0)) for a in (pair.present, pair.observed, pair.traj)]
        roads = complete_batch(model, *rep, tries=tries, generator=generator)[0][:, 0].numpy() > 0.5
        p = road_probabilities(model, *rep, generator=generator).numpy().astype(np.float64)
        between, within = p.var(axis=0), (p * (1 - p)).mean(axis=0)
        for name, mask in regions(pair, near_m, resolution_m).items():
            if mask.any():
                rows[name].append([mask.mean(), disagreement(roads, mask), between[mask].mean(), within[mask].mean()])
    if not any(rows.values()):
        raise ValueError("no pairs to score")
    return {name: RegionDiversity(len(r), *(float(m) for m in np.mean(r, axis=0))) if r
            else RegionDiversity(0, 0.0, float("nan"), float("nan"), float("nan")) for name, r in rows.items()}
