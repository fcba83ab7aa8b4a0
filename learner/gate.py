"""Validation on held-out regions, and the gate that decides whether a round's weights go live.

Metrics follow METHOD.md section 6. Without ground-truth lanes (a real robot) the labels are the
held-out samples' own full-window trajectories; the gate compares the total objective.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from agent.models.dslp import DslpNet, network_input
from learner.config import LearnerConfig
from learner.labels import Example
from learner.objectives import directional_accuracy, mode_bins, nll_dp, nll_slp, total_loss
from learner.train import collate


@torch.inference_mode()
def validate(model: DslpNet, examples: Sequence[Example], cfg: LearnerConfig, batch: int = 8) -> dict[str, float]:
    """Mean validation metrics of `model` on `examples` (eval mode; empty dict without examples)."""
    if not examples:
        return {}
    model.eval()
    obj = cfg.objective
    rows: dict[str, list[float]] = {"loss": [], "nll_slp": [], "nll_slp_all": [], "nll_dp": []}
    correct = labelled = 0
    for i in range(0, len(examples), batch):
        b = collate(examples[i:i + batch])
        out = model(network_input(b.bev).contiguous(memory_format=torch.channels_last))  # as the trainer lays it out
        parts = total_loss(out.slp, out.dp, b.slp_label, b.drivable, b.dp_target, b.dp_mask,
                           slp_weight=obj.slp_weight, alpha=obj.alpha, alpha_value=obj.alpha_value,
                           scope=obj.negative_scope)
        rows["loss"] += [parts.total.item()] * len(b.bev)
        per_obs, per_cell = nll_slp(out.slp, b.slp_label, b.drivable)
        rows["nll_slp"] += per_obs.tolist()
        rows["nll_slp_all"] += per_cell.tolist()
        rows["nll_dp"] += [x for x in nll_dp(out.dp, b.dp_target, b.dp_mask).tolist() if np.isfinite(x)]
        ok, n = directional_accuracy(out.dp, mode_bins(b.dp_target, b.dp_mask), b.dp_mask)
        correct, labelled = correct + int(ok.sum()), labelled + int(n.sum())
    metrics = {k: float(np.mean(v)) for k, v in rows.items() if v}
    metrics["dir_acc"] = correct / labelled if labelled else float("nan")
    metrics["val_samples"] = float(len(examples))
    return metrics


def passes_gate(new: dict[str, float], live: dict[str, float] | None, tolerance: float) -> bool:
    """A new version may go live unless its validation loss regresses by more than `tolerance` (relative)."""
    if not live or "loss" not in live or "loss" not in new:
        return True
    return new["loss"] <= live["loss"] * (1.0 + tolerance)
