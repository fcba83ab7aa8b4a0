"""`dslp-learner --init`: a new learner's first version is the weights its agent started from.

Written as v1 (no parent) of an empty weights directory, it is the live version the first round trains from
and is gated against, so every later version descends from the weights the agent runs (the agent's watcher
takes only versions of the live lineage, agent/weights/watch.py). A directory that already holds versions
resumes from its newest as always; `--init` is then ignored.
"""

from __future__ import annotations

import logging
from pathlib import Path

from agent.weights.check import load_weights
from agent.weights.manifest import Manifest
from agent.weights.prior import is_prior, load_prior, weights_choice
from core.errors import WeightsError
from learner.weights import WeightsDir

log = logging.getLogger(__name__)


def start_from(init: str, weights: WeightsDir) -> Manifest | None:
    """Write the `init` weights (prior | PATH) as the first version of an empty `weights`; None if it has some."""
    if weights.versions():
        log.info("--init %s ignored: %s already holds v%d, resuming from it", init, weights.path,
                 weights.versions()[-1])
        return None
    path = weights_choice(init, "--init")
    if path is None:
        raise WeightsError("--init untrained: leave --init out for an untrained net")
    model, source = load_prior(path) if is_prior(path) else load_weights(Path(path))
    manifest = weights.save(model, parent=None, step=source.step, data_range=source.data_range,
                            metrics=source.metrics)
    log.info("new learner starts from %s (step %d) as v%d", path, source.step, manifest.version)
    return manifest
