"""The prior: DSLP weights shipped inside the package (tools/pretrain writes them), found via importlib.resources.

`agent/models/prior/` holds `dslp.safetensors` (half precision), `dslp.json` (its manifest, version 1, no
parent: the root of every lineage that starts from it) and `recipe.json` (how it was trained, its data and
held-out scores). The prior is verified like any weights (agent/weights/check.py `verify`).
"""

from __future__ import annotations

import json
import logging
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.weights.check import read_verified
from agent.weights.manifest import Manifest
from core.errors import WeightsError

if TYPE_CHECKING:
    from agent.models.dslp import DslpNet

log = logging.getLogger(__name__)

PRIOR_PACKAGE = "agent.models"  # the prior lives in its `prior/` folder, package data (pyproject.toml)
PRIOR_DIR = "prior"
MANIFEST_NAME = "dslp.json"  # beside it dslp.safetensors (check.py reads the .safetensors beside a .json)
RECIPE_NAME = "recipe.json"


def packaged_prior_dir() -> Path:
    """Where this install keeps the prior (the folder need not exist)."""
    # an installed package is a directory on disk (setuptools never installs ours zipped)
    return Path(str(resources.files(PRIOR_PACKAGE))) / PRIOR_DIR


def packaged_prior() -> Path | None:
    """The packaged prior's manifest, or None when this install ships none."""
    path = packaged_prior_dir() / MANIFEST_NAME
    return path if path.is_file() else None


def is_prior(path: Path | None) -> bool:
    """Whether `path` names the packaged prior's manifest."""
    found = packaged_prior()
    return path is not None and found is not None and Path(path).resolve() == found.resolve()


def load_prior(manifest_path: Path | None = None) -> tuple[DslpNet, Manifest]:
    """The verified prior model and its manifest (default: the packaged one); WeightsError if absent or corrupt."""
    path = manifest_path or packaged_prior()
    if path is None:
        raise WeightsError(f"no prior is packaged in {packaged_prior_dir()}: train one with "
                           "`python -m tools.pretrain run`, or pass --weights untrained")
    try:
        return read_verified(path, "dslp", f"prior {path}", hmac_key=None)  # package data: trusted as the code is
    except WeightsError as e:
        raise WeightsError(f"the packaged prior {path} is refused ({e}); reinstall dslp, or pass "
                           "--weights untrained") from None


def prior_recipe(prior_dir: Path | None = None) -> dict[str, Any] | None:
    """The prior's recipe record (recipe, data, steps, CPU-hours, held-out scores), or None without one."""
    path = (prior_dir or packaged_prior_dir()) / RECIPE_NAME
    return json.loads(path.read_text()) if path.is_file() else None


def weights_choice(text: str | None, flag: str = "--weights") -> Path | None:
    """`--weights prior | untrained | PATH` as the weights to start from (None: an untrained net).

    Left out: the packaged prior when there is one, else untrained (logged once, here).
    """
    if text is None:
        found = packaged_prior()
        if found is None:
            log.info("no prior is packaged with this install: starting from an untrained net "
                     "(`python -m tools.pretrain run` trains one)")
        return found
    if text == "untrained":
        return None
    if text == "prior":
        found = packaged_prior()
        if found is None:
            raise WeightsError(f"{flag} prior: no prior is packaged in {packaged_prior_dir()}; train one with "
                               "`python -m tools.pretrain run`, or pass untrained or a weights PATH")
        return found
    return Path(text)
