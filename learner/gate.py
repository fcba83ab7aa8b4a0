"""Validation on the held-out samples, and the gate that decides whether a round's weights go live.

Every candidate is validated, the first one included, and so are the live weights (the untrained net
while nothing is live, else the live version) on the same held-out samples: a candidate with nothing
to compare against never goes live. Two scores, both against the held-out samples' own full-window
trajectories, so a real robot without ground truth is gated the same way:
- the total objective and the metrics of docs/method.md §6 on the trajectory labels;
- what the robot will see: the lane graph fitted (agent/lanes/fit.py, the agent's default fit) to the
  field of up to `gate_graph_samples` of those samples, GEO-scored (agent/eval/map_metrics.py) against
  the sample's trajectories inside its frame. Where the world has ground-truth lanes (simulation) the
  graphs are scored against them too, for the record only (`gt_` metrics).
Where both have graph scores, the graphs decide: the candidate goes live if its graphs' GEO F1 is above
the live weights' (or no more than `gate_graph_tolerance` below it with a loss `gate_tolerance` below
theirs), and its loss is at most `gate_loss_slack` above theirs. In the 20-minute runs of
docs/results/lidar_only.md the graph score moved with the graphs' score against the ground-truth lanes
in all but one of fifteen rounds (that one ahead by 0.010, within the noise of 48 samples), the loss
against it in three (rounds better on the true lanes with a loss 2-11 % higher); in first rounds on a
hundred samples the graph score rose in every round, those worse on the true lanes included, and those
had a loss 7.6-124 % above the live one's (the better ones at most 11 %). Without graph scores the loss
alone must be `gate_tolerance` below the live one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from agent.eval.field_metrics import graph_scores
from agent.eval.map_metrics import crop_lanes, map_scores
from agent.lanes.config import LaneGraphConfig
from agent.lanes.fit import LaneGraphFitter
from agent.lanes.graph import Lanes
from agent.lanes.raster import Grid
from agent.models.dslp import DslpNet, network_input
from agent.perception.bev.input import road_evidence
from learner.config import LearnerConfig
from learner.dataset import HeldOutExample, spread
from learner.labels import Example
from learner.objectives import directional_accuracy, mode_bins, nll_dp, nll_slp, total_loss
from learner.train import collate
from replay.schema import LanePolyline, Trajectory

FEASIBLE_ROAD = 0.5  # F = {r >= 0.5}: the feasible set the agent fits its graphs in (agent/live/inference.py)


@dataclass(frozen=True, slots=True)
class GateDecision:
    """Whether a candidate goes live, and why (one line for the log and metrics.jsonl)."""

    passed: bool
    reason: str


@torch.inference_mode()
def validate(model: DslpNet, examples: Sequence[Example], cfg: LearnerConfig, batch: int = 8, *,
             alpha_value: float | None = None) -> dict[str, float]:
    """Mean validation metrics of `model` on `examples` (eval mode; empty dict without examples).

    `alpha_value`: the α of the "mean" objective (the training data's mean α_IB), default `[learner.objective]`'s.
    """
    if not examples:
        return {}
    model.eval()
    device = next(model.parameters()).device  # the batches go where the net is
    obj = cfg.objective
    rows: dict[str, list[float]] = {"loss": [], "nll_slp": [], "nll_slp_all": [], "nll_dp": []}
    correct = labelled = 0
    for i in range(0, len(examples), batch):
        b = collate(examples[i:i + batch]).to(device)
        out = model(network_input(b.bev).contiguous(memory_format=torch.channels_last))  # as the trainer lays it out
        parts = total_loss(out.slp, out.dp, b.slp_label, b.drivable, b.dp_target, b.dp_mask,
                           slp_weight=obj.slp_weight, alpha=obj.alpha,
                           alpha_value=obj.alpha_value if alpha_value is None else alpha_value,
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


class GraphScorer:
    """Verb: `score(model, held)`, the lane graphs of a model's fields on held-out examples against their truth."""

    def __init__(self, grid: Grid, cap: int) -> None:
        self._fitter = LaneGraphFitter(LaneGraphConfig(), grid)
        self._half_m = grid.extent_m / 2
        self._cap = cap

    @torch.inference_mode()
    def score(self, model: DslpNet, held: Sequence[HeldOutExample]) -> dict[str, float]:
        """Mean `graph_*` (against trajectories) and `gt_graph_*` (against GT lanes) over up to `cap` examples."""
        rows: dict[str, list[float]] = {}
        model.eval()
        device = next(model.parameters()).device
        for i in spread(len(held), self._cap):
            h = held[i]
            out = model(network_input(torch.from_numpy(h.bev)[None].to(device)))
            slp = torch.sigmoid(out.slp)[0, 0].float().cpu().numpy()  # (N, N)
            dp = torch.softmax(out.dp, dim=1)[0].float().cpu().numpy()  # (M, N, N)
            pred = self._fitter.fit(slp, dp, road_evidence(h.bev) >= FEASIBLE_ROAD).lanes()
            for prefix, truth in (("graph", trajectory_lanes(h.trajectories)), ("gt_graph", gt_lanes(h.gt_lanes))):
                for name, value in self._scores(pred, truth, h.drivable).items():
                    rows.setdefault(f"{prefix}_{name}", []).append(value)
        out_metrics = {k: float(np.nanmean(v)) for k, v in rows.items() if np.isfinite(v).any()}
        if "graph_geo_f1" in out_metrics:
            out_metrics["graph_samples"] = float(sum(np.isfinite(rows["graph_geo_f1"])))
        return out_metrics

    def _scores(self, pred: Lanes, truth: Lanes, drivable: np.ndarray) -> dict[str, float]:
        """GEO/TOPO and raster IoU of one graph against one truth, both cut to the frame; NaN without truth."""
        lo, hi = np.full(2, -self._half_m), np.full(2, self._half_m)
        truth = crop_lanes(truth, lo, hi)
        if not truth.xy_m:
            return {}
        m = map_scores(pred, truth)
        raster = graph_scores(list(pred.xy_m), list(truth.xy_m), drivable, self._fitter.grid)
        empty = not pred.xy_m  # no lane predicted where there is one: nothing found, F1 0 (not undefined)
        return {"geo_precision": m.geo_precision, "geo_recall": m.geo_recall,
                "geo_f1": 0.0 if empty else m.geo_f1, "topo_f1": 0.0 if empty else m.topo_f1,
                "iou": raster.iou}


def trajectory_lanes(trajectories: Sequence[Trajectory]) -> Lanes:
    """The trajectories as directed lanes without successors (sample frame), the robot's own evidence."""
    xy = tuple(t.xy_m.astype(np.float64) for t in trajectories if len(t.xy_m) >= 2)
    return Lanes(xy, tuple(() for _ in xy))


def gt_lanes(lanes: Sequence[LanePolyline]) -> Lanes:
    """Ground-truth lane pieces as `Lanes`, successors among the pieces of the same sample kept."""
    kept = [lane for lane in lanes if len(lane.xy_m) >= 2]
    index = {lane.lane_id: i for i, lane in enumerate(kept)}
    return Lanes(tuple(lane.xy_m.astype(np.float64) for lane in kept),
                 tuple(tuple(index[s] for s in lane.successors if s in index) for lane in kept))


def passes_gate(new: dict[str, float], live: dict[str, float], cfg: LearnerConfig) -> GateDecision:
    """Whether validation metrics `new` may replace the live weights' `live` (see the module docstring)."""
    loss, live_loss = new.get("loss", math.nan), live.get("loss", math.nan)
    if not math.isfinite(loss):
        return GateDecision(False, f"the candidate has no finite validation loss ({loss})")
    if cfg.publish == "always":
        return GateDecision(True, "[learner] publish = 'always'")
    if not math.isfinite(live_loss):
        return GateDecision(False, "the live weights have no validation loss to compare with")
    lower_loss = loss < live_loss * (1 - cfg.gate_tolerance)
    f1, live_f1 = new.get("graph_geo_f1", math.nan), live.get("graph_geo_f1", math.nan)
    if not (math.isfinite(f1) and math.isfinite(live_f1)):
        if not lower_loss:
            return GateDecision(False, f"validation loss {loss:.4f} is not {cfg.gate_tolerance:.1%} below "
                                       f"the live {live_loss:.4f}")
        return GateDecision(True, f"validation loss {loss:.4f} < live {live_loss:.4f} (no graph scores)")
    if f1 < live_f1 - cfg.gate_graph_tolerance:
        return GateDecision(False, f"lane-graph GEO F1 {f1:.3f} is below the live {live_f1:.3f}")
    if loss > live_loss * (1 + cfg.gate_loss_slack):
        return GateDecision(False, f"validation loss {loss:.4f} is more than {cfg.gate_loss_slack:.0%} above "
                                   f"the live {live_loss:.4f}")
    if not (f1 > live_f1 or lower_loss):
        return GateDecision(False, f"lane-graph GEO F1 {f1:.3f} is not above the live {live_f1:.3f} and the "
                                   f"validation loss {loss:.4f} is not {cfg.gate_tolerance:.1%} below {live_loss:.4f}")
    return GateDecision(True, f"graph GEO F1 {f1:.3f} vs live {live_f1:.3f}, validation loss {loss:.4f} vs "
                              f"live {live_loss:.4f}")
