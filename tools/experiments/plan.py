"""The experiment plan as data: towns, profiles (grid, steps, drive length) and the rows of every table.

A row is one learner config override plus its training data; the same row is trained once per seed
(mean and spread over at least 2 seeds). The tables follow docs/method.md §11.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True, slots=True)
class Town:
    """One simulated drive: a world of agent/sources/sim/worlds.py and its seed (generated worlds: the town)."""

    world: str  # grid | spider | random (generated), helsinki | finland | adlershof (real OSM/SUMO)
    seed: int
    sim_toml: str = ""  # extra agent config of the drive, e.g. [agent.sim.traffic] keys (tools/pretrain's towns)

    @property
    def name(self) -> str:
        """Directory and robot id of the drive, e.g. grid1."""
        return f"{self.world}{self.seed}"


@dataclass(frozen=True, slots=True)
class Profile:
    """How big every run of a profile is."""

    name: str
    drive_s: int  # simulated seconds of driving per town
    spacing_m: float  # ego travel between samples ([agent.samples] spacing_m; docs/method.md §3 says 1 m)
    size_px: int  # training grid ([learner.labels] size_px, resolution_m)
    resolution_m: float
    rounds: int  # learner invocations per row: one point of the learning curve each
    steps: int  # optimiser steps per round (batch 16)
    seeds: tuple[int, ...]
    train: tuple[Town, ...]  # training towns, in the order the data-amount rows add them
    evaluate: tuple[Town, ...]  # held-out towns and real cities, never trained on
    eval_samples: int  # samples per evaluation town, >= 10 m apart (docs/method.md §13)
    rows: tuple[str, ...] = ()  # the rows `run` trains without --only, in this order (empty: all, in ORDER)


TRAIN_TOWNS = (Town("grid", 1), Town("spider", 1), Town("random", 1))
EVAL_TOWNS = (Town("random", 7), Town("helsinki", 1), Town("finland", 1))

PROFILES = {
    "smoke": Profile("smoke", drive_s=40, spacing_m=2.0, size_px=128, resolution_m=0.4, rounds=2, steps=3,
                     seeds=(0, 1), train=TRAIN_TOWNS[:2], evaluate=(Town("finland", 1),),
                     eval_samples=4),
    # the 2-core machine shared with two other developers: 40 s drives, 90 steps per row (the CPU budget)
    "cpu": Profile("cpu", drive_s=40, spacing_m=2.0, size_px=128, resolution_m=0.4, rounds=3, steps=30,
                   seeds=(0, 1), train=TRAIN_TOWNS, evaluate=EVAL_TOWNS, eval_samples=20),
    # the 128² sweep stands only with the main rows also given at 256²: those rows at 256² / 0.2 m on the
    # same drives (the stored 512 px / 0.2 m canvas holds the grid), fewer steps: a step costs ~4.5x the CPU
    "cpu256": Profile("cpu256", drive_s=40, spacing_m=2.0, size_px=256, resolution_m=0.2, rounds=2, steps=15,
                      seeds=(0, 1), train=TRAIN_TOWNS, evaluate=EVAL_TOWNS, eval_samples=20,
                      rows=("alpha_ib", "bce", "const", "supervised")),
    "paper": Profile("paper", drive_s=180, spacing_m=1.0, size_px=256, resolution_m=0.2, rounds=10, steps=200,
                     seeds=(0, 1, 2), train=TRAIN_TOWNS, evaluate=EVAL_TOWNS + (Town("adlershof", 1),),
                     eval_samples=100),
}


@dataclass(frozen=True, slots=True)
class Row:
    """One table row: learner overrides (dotted [learner] keys), how many training towns, optional continual phase."""

    name: str
    label: str  # as printed in the tables
    overrides: dict[str, Any] = field(default_factory=dict)
    towns: int = 1  # the first `towns` training towns of the profile
    continual: str = ""  # "reservoir" | "fifo": train on town A (the first), then B (the last) with this eviction
    input_crop: str = "present"  # evaluation input; must match labels.input_crop


ROWS = (
    Row("alpha_ib", "DSLP α_IB"),
    Row("const", "DSLP const α = 0.1", {"objective.alpha": "const", "objective.alpha_value": 0.1}),
    # the mean α_IB of the row's own training samples, computed by the learner; the paper's mean as a constant beside
    Row("mean_ib", "DSLP mean α_IB (of our data)", {"objective.alpha": "mean"}),
    Row("paper_mean_ib", "DSLP α = 0.122 (the paper's mean α_IB)",
        {"objective.alpha": "const", "objective.alpha_value": 0.122}),
    Row("bce", "plain BCE", {"objective.alpha": "bce"}),
    Row("full_obs", "DSLP full obs. (past + future)", {"labels.input_crop": "full"}, input_crop="full"),
    Row("supervised", "supervised twin (GT-lane labels)", {"labels.target": "gt_lanes"}),
    Row("world_model", "α_IB + world model", {"world_model.enabled": True}),
    Row("no_augment", "α_IB, no augmentation", {"augment.geometric": False, "augment.photometric": False}),
    Row("towns_2", "α_IB, 2 training towns", towns=2),
    Row("towns_3", "α_IB, 3 training towns", towns=3),
    # B = random1: it has more samples than the store holds, so FIFO evicts all of A and the reservoir keeps a share
    Row("cl_reservoir", "A then B, reservoir replay", towns=3, continual="reservoir"),
    Row("cl_fifo", "A then B, FIFO replay (no reservoir)", towns=3, continual="fifo"),
)

# each table: its title and its rows (a row may appear in several; it is trained once)
MAIN = ("alpha_ib", "const", "mean_ib", "paper_mean_ib", "bce", "full_obs", "supervised")  # the paper's two tables
TABLES = {
    "field": ("Dense field (docs/method.md §11, first table)", MAIN),
    "graph": ("Graph (docs/method.md §11, second table)", MAIN),
    "ablation": ("Ablations (ours: the default runs without a world model)", ("alpha_ib", "world_model",
                                                                            "no_augment")),
    "data": ("Data amount: training towns", ("alpha_ib", "towns_2", "towns_3")),
    "continual": ("Continual learning: town A, then town B", ("cl_reservoir", "cl_fifo")),
}
ORDER = (*MAIN, "no_augment", "towns_2", "towns_3", "cl_reservoir", "cl_fifo",
         "world_model")  # the run order: main rows first, the costliest last

ROW_BY_NAME = {r.name: r for r in ROWS}
