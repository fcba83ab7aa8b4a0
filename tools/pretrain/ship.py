"""The ship stage: the evaluated checkpoint into the package as the prior, when it beats the shipped one.

The prior is `dslp.safetensors` in half precision (floating tensors only; BatchNorm's counters stay integers;
the agent loads it into its float32 net), its manifest `dslp.json` (version 1, no parent: the root of the
lineage an agent and its learner start from; the model args of the checkpoint unchanged, so its input
layers travel with it) and `recipe.json` (the recipe and its lineage over all chunks: towns, samples, steps,
CPU-hours, held-out scores and milestones; tools/pretrain/lineage.py), whose totals the manifest repeats.
`--commit` commits exactly these files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import subprocess
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import save as save_tensors

from agent.weights.manifest import Manifest
from agent.weights.prior import MANIFEST_NAME, RECIPE_NAME, load_prior
from learner.weights import WeightsDir, write_atomic
from tools.pretrain.job import Job
from tools.pretrain.scoring import recipe_record
from tools.pretrain.state import PretrainError, State

log = logging.getLogger(__name__)

MAX_PRIOR_BYTES = 5 * 1024 * 1024  # what the package may carry
WEIGHTS_NAME = "dslp.safetensors"


def shipped_score(package_dir: Path) -> float:
    """The held-out score in the shipped prior's manifest; -inf when none is shipped."""
    path = package_dir / MANIFEST_NAME
    if not path.is_file():
        return -math.inf
    return Manifest.from_json(path.read_text()).metrics.get("heldout_score", -math.inf)


def half_bytes(model: torch.nn.Module) -> bytes:
    """The state dict as safetensors bytes, floating tensors in float16."""
    state = {k: (v.half() if v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in model.state_dict().items()}
    return save_tensors(state)


def write_prior(job: Job, state: State) -> tuple[list[Path], str]:
    """Write the evaluated checkpoint into job.package_dir as the prior; the files written and its sha256."""
    ev = state.evaluation
    model, source = WeightsDir(job.learner / "weights").load(ev["version"])
    blob = half_bytes(model)
    if len(blob) > MAX_PRIOR_BYTES:
        raise PretrainError(f"the prior would be {len(blob) / 2**20:.1f} MiB, over the package's "
                            f"{MAX_PRIOR_BYTES / 2**20:.0f} MiB: train a smaller net ([learner] model args)")
    record = recipe_record(job, state) | {"version": ev["version"], "heldout": ev}
    metrics = {"heldout_score": ev["score"], "cpu_hours": record["cpu_hours"]}
    metrics |= {f"heldout_{k}": ev[k] for k in ("iou", "geo_f1") if ev[k] is not None}
    metrics |= {f"heldout_score_at_{m}_samples": p["score"] for m, p in record["milestones"].items()}
    metrics |= {k if k.startswith("val_") else f"val_{k}": v for k, v in source.metrics.items()}  # the checkpoint's
    sha = hashlib.sha256(blob).hexdigest()
    manifest = Manifest(version=1, parent=None, sha256=sha, size_bytes=len(blob), model_args=source.model_args,
                        step=source.step, created_unix_s=time.time(), metrics=metrics,
                        data_range={"samples": record["samples"], "towns": len(record["towns"]),
                                    "chunks": record["chunks"]})
    job.package_dir.mkdir(parents=True, exist_ok=True)
    files = [job.package_dir / WEIGHTS_NAME, job.package_dir / MANIFEST_NAME, job.package_dir / RECIPE_NAME]
    write_atomic(files[0], blob)
    write_atomic(files[1], manifest.to_json().encode())
    write_atomic(files[2], json.dumps(record, indent=1).encode())
    load_prior(files[1])  # what an agent will do with it: verified, or the ship fails here
    log.info("shipped v%d as the prior (%d B, held-out score %.3f) in %s", ev["version"], len(blob), ev["score"],
             job.package_dir)
    return files, sha


def commit(files: list[Path], message: str) -> str:
    """`git add` and `git commit` exactly `files` in their repository; the new commit's hash."""
    repo = files[0].parent
    git = ["git", "-C", str(repo)]
    names = [str(f.resolve()) for f in files]
    for cmd in (["add", "--", *names], ["commit", "-m", message, "--only", "--", *names]):
        done = subprocess.run(git + cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise PretrainError(f"git {cmd[0]} in {repo} failed: {done.stderr.strip() or done.stdout.strip()}")
    return subprocess.run(git + ["rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()


def shipped(job: Job, state: State) -> bool:
    """Whether the evaluated checkpoint has been decided on (nothing to decide before an evaluation)."""
    return not state.evaluation or state.ship.get("version") == state.evaluation["version"]


def ship(job: Job, state: State, _deadline: float) -> Iterator[State]:
    """Ship the evaluated checkpoint if it beats the shipped prior (and commit it with `job.commit`)."""
    ev, before = state.evaluation, shipped_score(job.package_dir)
    decision = {"version": ev["version"], "score": ev["score"], "shipped_score": before, "shipped": False}
    synced = state.synced_sha
    if ev["score"] > before:
        files, synced = write_prior(job, state)
        decision["shipped"] = True
        if job.commit:
            decision["commit"] = commit(files, commit_message(ev, before))
    else:
        log.info("v%d scores %.3f, the shipped prior %.3f: not shipped", ev["version"], ev["score"], before)
    # the shipped prior is now this cache's own: a later chunk here goes on from its checkpoint
    yield replace(state, ship=decision | {"shipped_score": None if math.isinf(before) else before}, synced_sha=synced)


def commit_message(ev: dict, before: float) -> str:
    """The commit message: the new prior's held-out scores against the one it replaces."""
    was = "none shipped before" if math.isinf(before) else f"the shipped prior scored {before:.3f}"
    return (f"agent/models/prior: pretrained prior, held-out score {ev['score']:.3f} (graph IoU "
            f"{_num(ev['iou'])}, lane map GEO F1 {_num(ev['geo_f1'])}); {was}")


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"
