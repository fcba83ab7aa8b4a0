"""The gate (learner/gate.py) and the daemon's rounds around it: accept, refuse, roll back, recover, lineage.

A real `LearnerDaemon` on a real store (a short sim drive in two places, tests/learner_support.py), real
weights files; round 2 is made to regress with a learning rate that diverges.
"""

import json
import math

import numpy as np
import pytest
import torch

from agent.lanes.raster import Grid
from learner import train
from learner.checkpoint import load_optimizer
from learner.config import LearnerConfig, LearnerSettings
from learner.daemon import LearnerDaemon
from learner.dataset import validation_examples
from learner.gate import GraphScorer, passes_gate
from learner.split import split_keys
from learner.train import fresh_model
from learner.weights import WeightsDir
from replay.store import ReplayReader

GATED = LearnerConfig()  # gate_tolerance 0.01, gate_graph_tolerance 0


def test_the_gate_needs_a_candidate_better_than_live_weights_that_have_metrics() -> None:
    assert passes_gate({"loss": 0.98}, {"loss": 1.0}, GATED).passed
    assert not passes_gate({"loss": 0.995}, {"loss": 1.0}, GATED).passed  # better, but within the tolerance
    assert not passes_gate({"loss": 1.03}, {"loss": 1.0}, GATED).passed
    assert not passes_gate({"loss": 0.5}, {}, GATED).passed  # nothing to compare with: never live
    assert not passes_gate({}, {"loss": 1.0}, GATED).passed  # not validated: never live
    assert not passes_gate({"loss": math.nan}, {"loss": 1.0}, GATED).passed
    # a lower loss with worse lane graphs stays out (the untrained net's graphs beat an early version's)
    refused = passes_gate({"loss": 0.5, "graph_geo_f1": 0.10}, {"loss": 1.0, "graph_geo_f1": 0.12}, GATED)
    assert not refused.passed and "GEO F1" in refused.reason
    lenient = LearnerConfig(gate_graph_tolerance=0.05)
    assert passes_gate({"loss": 0.5, "graph_geo_f1": 0.10}, {"loss": 1.0, "graph_geo_f1": 0.12}, lenient).passed
    # the graphs decide: better graphs with a slightly higher loss go live, a round whose loss rose further does not
    assert passes_gate({"loss": 1.06, "graph_geo_f1": 0.18}, {"loss": 1.0, "graph_geo_f1": 0.12}, GATED).passed
    worse = passes_gate({"loss": 1.14, "graph_geo_f1": 0.18}, {"loss": 1.0, "graph_geo_f1": 0.12}, GATED)
    assert not worse.passed and "10% above" in worse.reason
    tie = passes_gate({"loss": 1.0, "graph_geo_f1": 0.12}, {"loss": 1.0, "graph_geo_f1": 0.12}, GATED)
    assert not tie.passed and "not above" in tie.reason
    assert passes_gate({"loss": 0.9, "graph_geo_f1": 0.12}, {"loss": 1.0, "graph_geo_f1": 0.12}, GATED).passed
    always = LearnerConfig(publish="always")
    assert passes_gate({"loss": 2.0}, {"loss": 1.0}, always).passed and not passes_gate({}, {}, always).passed


def test_the_graph_scores_are_those_of_lane_graphs_against_trajectories_and_gt(learner_store) -> None:
    reader = ReplayReader(learner_store)
    cfg = LearnerConfig(val_max_samples=4)
    held = validation_examples(reader, split_keys(reader, cfg).held_out, cfg)
    reader.close()
    assert held and all(h.trajectories for h in held) and all(h.gt_lanes for h in held)
    grid = Grid(cfg.labels.size_px, cfg.labels.resolution_m)
    scores = GraphScorer(grid, cap=2).score(fresh_model(cfg), held)
    assert scores["graph_samples"] == 2
    for name in ("graph_geo_f1", "graph_geo_recall", "graph_iou", "gt_graph_geo_f1", "gt_graph_iou"):
        assert 0.0 <= scores[name] <= 1.0, name


def _state(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _adam(optimizer, model) -> dict[str, torch.Tensor]:
    """Adam's moments by parameter name."""
    return {f"{n}:{k}": optimizer.state[p][k].clone() for n, p in model.named_parameters() if p in optimizer.state
            for k in ("exp_avg", "exp_avg_sq")}


@pytest.mark.timeout(600)
def test_a_diverging_round_is_refused_rolled_back_and_the_next_trains_from_the_live_version(
        learner_store, tmp_path, monkeypatch) -> None:
    cfg = LearnerConfig(min_train_samples=4, first_round_steps=3, steps_per_round=3, val_max_samples=4,
                        loader_workers=0, gate_tolerance=0.0, gate_graph_tolerance=1.0, gate_graph_samples=2,
                        optim={"batch_size": 2})  # the loss decides; the graph scores are recorded
    daemon = LearnerDaemon(LearnerSettings(learner=cfg), learner_store, tmp_path, announce=False)
    try:
        untrained = _state(daemon._module)
        # round 1: the first version is validated against the untrained net on the same held-out samples
        first = daemon.round()
        assert first.published is not None and first.published.version == 1 and first.published.parent is None
        assert first.metrics["loss"] < first.live_metrics["loss"] and first.trained_from is None
        v1 = _state(daemon._module)
        assert not _same(v1, untrained)
        adam_v1, step_v1 = _adam(daemon.learner.optimizer, daemon._module), daemon.learner.global_step
        assert adam_v1
        # round 2: a learning rate that diverges; refused, the trainer back on v1 and its Adam state
        with monkeypatch.context() as patch:
            patch.setattr(train, "round_lr", lambda *_: 50.0)
            second = daemon.round()
        assert second.published is None and "loss" in second.gate and second.trained_from == 1
        assert second.metrics["loss"] > second.live_metrics["loss"]
        assert _same(_state(daemon._module), v1) and daemon.learner.global_step == step_v1
        assert _same(_adam(daemon.learner.optimizer, daemon._module), adam_v1)
        # round 3: trains from v1, goes live as v2 with parent 1 and v1's steps plus its own
        third = daemon.round()
    finally:
        daemon.close()
    assert third.trained_from == 1 and third.published is not None, third.gate
    weights = WeightsDir(tmp_path / "weights")
    assert weights.versions() == [1, 2]
    v2 = weights.manifest(2)
    assert (v2.parent, v2.step) == (1, step_v1 + 3)
    for m in (weights.manifest(1), v2):  # every version carries its validation metrics
        assert {"loss", "nll_slp", "nll_dp", "dir_acc", "graph_geo_f1", "gt_graph_geo_f1",
                "train_alpha_ib_mean"} <= m.metrics.keys()
        assert m.data_range["held_out_samples"] > 0 and m.data_range["train_samples"] > 0
    rounds = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["published"] for r in rounds] == [1, None, 2] and [r["trained_from"] for r in rounds] == [None, 1, 1]
    assert all(r["live_val"]["loss"] > 0 and 0 < r["alpha_ib_mean"] <= 1 for r in rounds)
    assert rounds[2]["step"] == step_v1 + 3  # round 2's steps were taken back
    # v1's optimiser state on disk is the one the trainer was put back on
    model = weights.load(1)[0]
    reloaded = torch.optim.Adam(model.parameters())
    assert load_optimizer(tmp_path / "weights" / "v000001.optim.safetensors", reloaded, model)
    assert _same(_adam(reloaded, model), adam_v1)


def test_the_mean_alpha_row_trains_with_the_computed_mean(learner_store, tmp_path) -> None:
    cfg = LearnerConfig(min_train_samples=4, first_round_steps=1, val_max_samples=2, loader_workers=0,
                        gate_graph_samples=0, publish="always", objective={"alpha": "mean"},
                        optim={"batch_size": 2})
    daemon = LearnerDaemon(LearnerSettings(learner=cfg), learner_store, tmp_path, announce=False)
    try:
        result = daemon.round()
        assert daemon.learner.alpha_value == result.alpha_ib_mean != cfg.objective.alpha_value
    finally:
        daemon.close()
    assert 0 < result.alpha_ib_mean < 1 and np.isfinite(result.alpha_ib_mean)
    assert WeightsDir(tmp_path / "weights").manifest(1).metrics["train_alpha_ib_mean"] == result.alpha_ib_mean
