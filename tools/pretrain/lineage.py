"""The lineage of the shipped prior: every chunk that trained it, on any machine, as the package records it.

Only the package survives a fresh machine, so the prior's recipe.json carries the lineage (the towns trained on,
samples, steps, CPU-hours, chunks, the held-out scores and the data-amount milestones) and its manifest the
totals; a cache continues the lineage of the prior it started from (`State.base`) and adds its own work.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from agent.weights.prior import MANIFEST_NAME, prior_recipe
from tools.pretrain.job import Job
from tools.pretrain.state import State

log = logging.getLogger(__name__)

MILESTONES = (1_000, 3_000, 10_000, 30_000)  # samples: the data-amount curve of docs/results/pretrain.md


@dataclass(frozen=True, slots=True)
class Lineage:
    """What stands behind a prior, over all its chunks."""

    towns: tuple[str, ...] = ()  # trained on, in the order they joined
    samples: int = 0
    steps: int = 0
    cpu_hours: float = 0.0
    chunks: int = 0
    converged: bool = False  # the validation curve had flattened on its newest data
    milestones: dict[str, Any] = field(default_factory=dict)  # "1000" -> the first evaluation at >= 1000 samples
    heldout: dict[str, Any] = field(default_factory=dict)  # the evaluation of the shipped version

    @classmethod
    def of(cls, data: dict[str, Any]) -> Lineage:
        """A lineage from its record (recipe.json or State.base); missing keys as for a fresh start."""
        names = {f for f in cls.__slots__ if f in data}  # a record may carry more than the lineage
        return cls(**{k: data[k] for k in names} | {"towns": tuple(data.get("towns", ()))})

    def record(self) -> dict[str, Any]:
        """The lineage as JSON-ready data."""
        return asdict(self) | {"towns": list(self.towns)}


def shipped_lineage(package_dir: Path) -> tuple[Lineage, str]:
    """The shipped prior's lineage and its sha256 (a fresh lineage and "" when none is shipped)."""
    manifest = package_dir / MANIFEST_NAME
    if not manifest.is_file():
        return Lineage(), ""
    return Lineage.of(prior_recipe(package_dir) or {}), json.loads(manifest.read_text())["sha256"]


def lineage(state: State) -> Lineage:
    """The lineage as it stands in this cache: the shipped one it continues plus this cache's own work (its
    finished drives: the merge before training takes them all)."""
    base = Lineage.of(state.base)
    mine = tuple(n for n in sorted(state.drives) if n not in base.towns)
    return Lineage(towns=base.towns + mine, samples=base.samples + sum(state.drives[n] for n in mine),
                   steps=max(base.steps, state.steps), cpu_hours=round(base.cpu_hours + state.cpu_s / 3600, 2),
                   chunks=base.chunks + state.chunks,
                   converged=state.converged or (base.converged and not state.merged),
                   milestones=base.milestones | state.milestones, heldout=state.evaluation or base.heldout)


def complete(job: Job, state: State) -> bool:
    """Done: the lineage holds the target samples and its validation curve flattened."""
    now = lineage(state)
    return now.samples >= job.recipe.target_samples and now.converged


def passed_milestones(state: State, evaluation: dict[str, Any]) -> dict[str, Any]:
    """State.milestones with `evaluation` recorded for each milestone the lineage reached and had none for."""
    now = lineage(state)
    new = {str(m): {"samples": now.samples, "steps": now.steps, "chunk": now.chunks, "version": evaluation["version"],
                    "score": evaluation["score"], "iou": evaluation["iou"], "geo_f1": evaluation["geo_f1"]}
           for m in MILESTONES if now.samples >= m and str(m) not in now.milestones}
    for m, point in new.items():
        log.info("milestone %s samples: held-out score %.3f at %d samples", m, point["score"], point["samples"])
    return state.milestones | new
