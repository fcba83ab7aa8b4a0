"""The recipe as data: drive length, sample spacing, training schedule, and the seeded plan of training towns.

Training towns are generated (grid, spider, random), each with its own seed, up to 3 lanes per direction
(`[agent.sim.netgen] max_lanes`: netgen draws 1..max per street) and its own traffic density and vehicle
mix. The evaluation worlds are never trained on: every real OSM/SUMO world shipped today is one of them,
so the plan holds generated towns only.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.sources.sim.worlds import GENERATED
from tools.experiments.plan import EVAL_TOWNS, Profile, Town

# held out for good: the experiments' evaluation towns and the paper profile's fourth city
EVALUATION = (*EVAL_TOWNS, Town("adlershof", 1))
EVALUATION_WORLDS = ("helsinki", "finland", "adlershof")  # real cities: evaluation only, whatever the seed
DENSITIES = (1.5, 3.0, 6.0)  # [agent.sim.traffic] vehicles_per_lane_km: sparse, the default, busy
MIXES = (  # (car, truck, bus, motorcycle) shares: the default, freight-heavy, residential
    (0.75, 0.08, 0.05, 0.12),
    (0.60, 0.20, 0.10, 0.10),
    (0.85, 0.03, 0.02, 0.10),
)
FIRST_SEED = 100  # the experiments' towns use seeds 1 and 7: these never meet them


@dataclass(frozen=True, slots=True)
class Recipe:
    """How the prior is made: drives, training schedule and when training has converged."""

    drive_s: int = 120  # simulated seconds per town: 3x the experiments' 40 s, fewer world builds per sample
    spacing_m: float = 2.0  # [agent.samples] spacing_m, as the experiments' drives
    target_samples: int = 30_000  # over the whole lineage of chunks
    collect_share: float = 0.45  # of each chunk spent driving new towns; the rest merges, trains and evaluates
    plan_seed: int = 0
    round_steps: int = 200  # optimiser steps per learner round: one checkpoint and one validation point each
    max_steps: int = 20_000
    patience: int = 5  # converged: no validation loss this share better than the best over the last 5 rounds
    min_improvement: float = 0.005
    eval_samples: int = 50  # per evaluation world, >= 10 m apart (docs/method.md §13)
    learner: dict[str, Any] = field(default_factory=lambda: {
        "learner.publish": "always",  # every round is a checkpoint; the evaluation takes the best on validation
        "learner.val_region_share": 0.2,  # the training towns' held-out places: the validation curve
        "learner.val_max_samples": 128,  # a smoother curve than the continual default of 64
        "learner.augment.camera_dropout": 0.5,  # robots whose camera is off or blind still get lanes
        "learner.optim.settled_after_steps": 20_000,  # = max_steps: one rate, [learner.optim] lr, throughout
    })

    def profile(self) -> Profile:
        """The experiments' Profile of these drives (tools/experiments/collect.py drives by it)."""
        return Profile("pretrain", drive_s=self.drive_s, spacing_m=self.spacing_m, size_px=128, resolution_m=0.4,
                       rounds=0, steps=self.round_steps, seeds=(self.plan_seed,), train=(), evaluate=EVALUATION,
                       eval_samples=self.eval_samples)


def is_evaluation(town: Town) -> bool:
    """Whether `town` is, or is in, an evaluation world."""
    return town.world in EVALUATION_WORLDS or any((town.world, town.seed) == (e.world, e.seed) for e in EVALUATION)


def training_towns(recipe: Recipe) -> Iterator[Town]:
    """The recipe's training towns in drive order: the same for the same plan seed, never an evaluation world."""
    rng = np.random.default_rng(recipe.plan_seed)
    for i in range(100_000):
        world, seed = GENERATED[i % len(GENERATED)], FIRST_SEED + i // len(GENERATED)
        lanes, density, mix = int(rng.integers(1, 4)), DENSITIES[rng.integers(3)], MIXES[rng.integers(3)]
        town = Town(world, seed, sim_toml(lanes, density, mix))
        if not is_evaluation(town):
            yield town


def towns_after(recipe: Recipe, trained: Collection[str]) -> Iterator[Town]:
    """The plan's towns after the last one of `trained` in plan order (the whole plan when none): a lineage
    never trains on a town twice."""
    left = set(trained)
    for town in training_towns(recipe):
        if left:
            left.discard(town.name)
        else:
            yield town


def sim_toml(max_lanes: int, vehicles_per_lane_km: float, mix: tuple[float, float, float, float]) -> str:
    """The [agent.sim.*] tables of one training town."""
    car, truck, bus, motorcycle = mix
    return (f"\n[agent.sim.netgen]\nmax_lanes = {max_lanes}\n\n[agent.sim.traffic]\n"
            f"vehicles_per_lane_km = {vehicles_per_lane_km}\ncar_share = {car}\ntruck_share = {truck}\n"
            f"bus_share = {bus}\nmotorcycle_share = {motorcycle}\n")
