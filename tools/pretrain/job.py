"""One run of the recipe: the recipe, where its cache is, where a shipped prior and the report go."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from tools.experiments.collect import drives_dir
from tools.pretrain.plan import Recipe

REPO = Path(__file__).resolve().parents[2]


def default_cache() -> Path:
    """`$DSLP_CACHE/pretrain`, else ~/.cache/dslp/pretrain."""
    root = os.environ.get("DSLP_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "dslp") / "pretrain"


@dataclass(frozen=True, slots=True)
class Job:
    """The recipe and its places; every path the stages write is under `cache`, `package_dir` or `docs`."""

    recipe: Recipe
    cache: Path
    package_dir: Path  # where the prior is shipped (agent/weights/prior.py `packaged_prior_dir`)
    docs: Path = REPO / "docs" / "results"  # pretrain.md
    commit: bool = False  # ship: git add + commit the prior's files
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)  # drives in parallel

    @property
    def drives(self) -> Path:
        """The drives' run directories (tools/experiments/collect.py layout)."""
        return drives_dir(self.recipe.profile(), self.cache)

    @property
    def store(self) -> Path:
        """The merged replay store of every finished training drive."""
        return self.cache / "store"

    @property
    def learner(self) -> Path:
        """The learner's --out: weights/ (one checkpoint per round), metrics.jsonl, logs/."""
        return self.cache / "learner"
