"""The trainer: a few Adam steps on synthetic examples lower the loss; schedule and config as specified."""

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.models.dslp import DslpNet, ModelArgs
from core.errors import ConfigError, ReplayError
from learner.config import LabelConfig, LearnerConfig, LearnerSettings, load_learner_settings
from learner.train import Learner, base_lr, collate, fresh_model, round_lr

torch.set_num_threads(1)
REPO_CONFIG = Path(__file__).resolve().parents[1] / "config.toml"
SMALL = ModelArgs(encoder="1x8,1x8,1x16", decoder="1x8,1x8,1x8", features=8, grid_px=LabelConfig().size_px,
                  resolution_m=LabelConfig().resolution_m)
N = 32


class SyntheticExample:
    """A road band across the frame with one eastbound lane in its middle (the fields of labels.Example)."""

    def __init__(self, rng: np.random.Generator, row: int) -> None:
        self.bev = rng.uniform(0.0, 1.0, size=(9, N, N)).astype(np.float32)
        self.bev[0] = 0.2
        self.bev[0, row - 4 : row + 5] = 0.9
        self.slp_label = np.zeros((N, N), np.uint8)
        self.slp_label[row - 1 : row + 2] = 1
        self.dp_mask = self.slp_label.astype(bool)
        pmf = np.zeros(36, np.float32)
        pmf[[35, 0, 1]] = [0.171, 0.651, 0.171]  # heading 5 deg, bin 0's centre (docs/method.md §4)
        self.dp_target = np.where(self.dp_mask, (pmf / pmf.sum())[:, None, None], 0.0).astype(np.float32)
        self.drivable = self.bev[0] > 0.5


def batches(seed: int = 0):
    rng = np.random.default_rng(seed)
    fixed = collate([SyntheticExample(rng, 10), SyntheticExample(rng, 20)])
    return itertools.repeat(fixed)


def test_a_few_steps_lower_the_loss() -> None:
    torch.manual_seed(0)
    learner = Learner(LearnerConfig(), batches(), model=DslpNet(SMALL))
    stats = learner.run(25)
    losses = [s.loss for s in stats]
    assert np.mean(losses[-5:]) < 0.95 * losses[0] and losses[-1] < losses[len(losses) // 2]
    assert stats[-1].dp < stats[0].dp and stats[-1].slp < stats[0].slp
    assert [s.step for s in stats] == list(range(1, 26)) and learner.global_step == 25
    assert all(s.samples == 2 and np.isfinite(s.grad_norm) for s in stats)


def test_schedule_and_clipping_follow_the_config() -> None:
    cfg = LearnerConfig.model_validate({"optim": {"grad_clip_norm": 1e-3, "lr": 0.01, "lr_power": 0.9}})
    learner = Learner(cfg, batches(), model=DslpNet(SMALL), step=100)
    stats = learner.run(4)
    assert [s.lr for s in stats] == pytest.approx([0.01 * max((1 - i / 4) ** 0.9, 0.1) for i in range(4)])
    assert stats[0].grad_norm > 1e-3 and stats[-1].step == 104
    # the gradients the optimiser used were clipped to the global norm
    grads = torch.cat([p.grad.flatten() for p in learner.model.parameters()])
    assert grads.norm().item() <= 1e-3 * (1 + 1e-5)


def test_weights_with_many_steps_behind_them_train_at_the_settled_rate() -> None:
    cfg = LearnerConfig.model_validate({"optim": {"lr": 0.01, "settled_lr": 0.001, "settled_after_steps": 102}})
    learner = Learner(cfg, batches(), model=DslpNet(SMALL), step=100)
    young = learner.run(3)  # a round keeps the rate it started at, although it ends past the threshold
    settled = learner.run(2)
    assert [s.lr for s in young + settled] == pytest.approx([0.01] * 3 + [0.001] * 2)
    assert base_lr(cfg.optim, 101) == 0.01 and base_lr(cfg.optim, 102) == 0.001


def test_round_lr() -> None:
    assert round_lr(1e-3, 0, 100, 0.9, 0.1) == pytest.approx(1e-3)
    assert round_lr(1e-3, 50, 100, 0.9, 0.1) == pytest.approx(1e-3 * 0.5**0.9)
    assert round_lr(1e-3, 100, 100, 0.9, 0.1) == pytest.approx(1e-4)  # never decays to 0
    assert round_lr(1e-3, 500, 100, 0.9, 0.1) == pytest.approx(1e-4)


def test_exhausted_batches_raise() -> None:
    learner = Learner(LearnerConfig(), iter([]), model=DslpNet(SMALL))
    with pytest.raises(ReplayError, match="ran out"):
        learner.step()


def test_repo_config_matches_the_learner_defaults() -> None:
    assert load_learner_settings(REPO_CONFIG) == LearnerSettings()


def test_a_fresh_net_is_built_for_the_training_grid_and_other_grids_are_refused() -> None:
    cfg = LearnerConfig.model_validate({"labels": {"size_px": 256, "resolution_m": 0.2}})
    net = fresh_model(cfg)
    assert (net.args.grid_px, net.args.resolution_m) == (256, 0.2)
    assert Learner(cfg, batches(), model=net).model.encoder.blocks[0][0][0].weight.is_contiguous(
        memory_format=torch.channels_last)
    with pytest.raises(ConfigError, match="trained on a 256 px, 0.2 m/px grid"):
        Learner(LearnerConfig(), batches(), model=fresh_model(cfg))
