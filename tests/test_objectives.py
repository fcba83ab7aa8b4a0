"""Losses and metrics of docs/method.md §6 against values computed by hand on tiny tensors."""

import math

import pytest
import torch

from learner.objectives import (
    alpha_ib,
    directional_accuracy,
    dp_loss,
    mode_bins,
    nll_dp,
    nll_slp,
    slp_loss,
    total_loss,
)

LN2 = math.log(2.0)
ZERO = torch.zeros(1, 1, 2, 2)  # logits 0: y_hat = 0.5, every term is ln 2
Y = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])  # N_pos = 1
ALL = torch.ones(1, 2, 2, dtype=torch.bool)
TOP = torch.tensor([[[True, True], [False, False]]])  # D = the top row


def approx(x: torch.Tensor, value: float) -> bool:
    return x.item() == pytest.approx(value, rel=1e-6)


def test_alpha_ib_and_guard() -> None:
    a = alpha_ib(torch.tensor([1.0, 0.0, 5.0]), torch.tensor([4.0, 4.0, 0.0]))
    assert torch.allclose(a, torch.tensor([0.5, 0.25, 1.0]))  # the last: N_obs <- N_pos + 1


def test_slp_alpha_ib_frame() -> None:
    # alpha = 2/4; [0.5 * 3 ln2 + 0.5 * ln2] / (4 + 1)
    assert approx(slp_loss(ZERO, Y, ALL), 0.4 * LN2)


def test_slp_observed_scope() -> None:
    # N_obs = 2, alpha = 1: only the one negative inside D counts, / 3
    assert approx(slp_loss(ZERO, Y, TOP, scope="observed"), LN2 / 3)


def test_slp_constant_mean_and_bce() -> None:
    assert approx(slp_loss(ZERO, Y, ALL, alpha="const", alpha_value=0.1), (0.1 * 3 + 0.9) * LN2 / 5)
    assert approx(slp_loss(ZERO, Y, ALL, alpha="mean", alpha_value=0.122), (0.122 * 3 + 0.878) * LN2 / 5)
    assert approx(slp_loss(ZERO, Y, ALL, alpha="bce"), 4 * LN2 / 5)


def test_slp_no_positives() -> None:
    # alpha = 1/4, four negatives, / 5
    assert approx(slp_loss(ZERO, torch.zeros(1, 2, 2), ALL), 0.25 * 4 * LN2 / 5)


def test_slp_no_observed_cells() -> None:
    none = torch.zeros(1, 2, 2, dtype=torch.bool)
    # N_obs <- N_pos + 1 = 2, alpha = 1: the positive term vanishes; frame negatives 3 ln2 / 3
    assert approx(slp_loss(ZERO, Y, none), LN2)
    assert approx(slp_loss(ZERO, Y, none, scope="observed"), 0.0)


def test_slp_uses_the_logits_and_averages_the_batch() -> None:
    logits = torch.full((2, 1, 2, 2), math.log(3.0))  # y_hat = 0.75: -log(1-y) = ln 4, -log y = ln 4/3
    labels = torch.cat([Y, torch.zeros(1, 2, 2)])
    first = (0.5 * 3 * math.log(4) + 0.5 * math.log(4 / 3)) / 5
    second = 0.25 * 4 * math.log(4) / 5
    assert approx(slp_loss(logits, labels, ALL.expand(2, 2, 2)), (first + second) / 2)


def test_slp_is_finite_for_saturated_logits() -> None:
    logits = torch.tensor([[[[100.0, -100.0], [100.0, -100.0]]]], requires_grad=True)
    loss = slp_loss(logits, Y, ALL)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    assert approx(loss, 0.5 * 100.0 / 5)  # the negative at (1, 0) with logit 100 costs 100 nats


def test_dp_loss_is_masked_kl() -> None:
    logits = torch.zeros(1, 2, 1, 2)  # w_hat = (0.5, 0.5)
    target = torch.tensor([[[[0.75, 1.0]], [[0.25, 0.0]]]])  # cell 0: (0.75, 0.25); cell 1: (1, 0)
    kl0 = 0.75 * math.log(1.5) + 0.25 * math.log(0.5)
    assert approx(dp_loss(logits, target, torch.tensor([[[True, False]]])), kl0)
    assert approx(dp_loss(logits, target, torch.tensor([[[True, True]]])), (kl0 + LN2) / 2)  # w = 0 adds 0
    assert approx(dp_loss(logits, target, torch.tensor([[[False, False]]])), 0.0)


def test_total_is_300_to_1() -> None:
    dp_logits, target = torch.zeros(1, 2, 2, 2), torch.full((1, 2, 2, 2), 0.5)
    parts = total_loss(ZERO, dp_logits, Y, ALL, target, ALL)
    assert approx(parts.dp, 0.0)
    assert approx(parts.total, 300 * 0.4 * LN2)


def test_nll_slp_both_normalisations() -> None:
    slp, slp_star = nll_slp(ZERO, Y, TOP)
    assert approx(slp, 4 * LN2 / 2) and approx(slp_star, LN2)


def test_nll_dp_per_sample_and_empty() -> None:
    logits = torch.zeros(2, 2, 1, 1)
    target = torch.tensor([0.75, 0.25]).view(1, 2, 1, 1).expand(2, 2, 1, 1)
    out = nll_dp(logits, target, torch.tensor([[[True]], [[False]]]))
    assert out[0].item() == pytest.approx(LN2) and torch.isnan(out[1])


def one_hot_target(*bins: int) -> torch.Tensor:
    t = torch.zeros(1, 36, 1, 1)
    t[0, list(bins)] = 1.0 / len(bins)
    return t


def test_mode_bins_picks_peaks_and_the_upper_bin_on_an_edge() -> None:
    t = torch.zeros(1, 36, 1, 1)
    t[0, [4, 5, 6], 0, 0] = torch.tensor([0.171, 0.651, 0.171])  # mode at the centre of bin 5
    t[0, [19, 20], 0, 0] = 0.467  # a mode on the edge between bins 19 and 20: b = 20
    modes = mode_bins(t, torch.ones(1, 1, 1, dtype=torch.bool))
    assert modes[0, :, 0, 0].nonzero().flatten().tolist() == [5, 20]
    assert not mode_bins(t, torch.zeros(1, 1, 1, dtype=torch.bool)).any()


def test_directional_accuracy() -> None:
    peaked = torch.full((1, 36, 1, 1), -30.0)
    peaked[0, 10] = 30.0  # all mass on bin 10
    mask = torch.ones(1, 1, 1, dtype=torch.bool)
    for gt_bin, ok in [(12, 1), (14, 1), (15, 0), (6, 1), (5, 0)]:
        modes = one_hot_target(gt_bin) > 0
        assert directional_accuracy(peaked, modes, mask) == (ok, 1), gt_bin
    # wrap-around: mass on bin 34 is inside the window of bin 2 (34..36+2 -> 34, 35, 0, 1, 2, ...)
    wrapped = torch.full((1, 36, 1, 1), -30.0)
    wrapped[0, 34] = 30.0
    assert directional_accuracy(wrapped, one_hot_target(2) > 0, mask) == (1, 1)


def test_directional_accuracy_checks_every_mode() -> None:
    mask = torch.ones(1, 1, 1, dtype=torch.bool)
    two = one_hot_target(10, 28) > 0
    uniform = torch.zeros(1, 36, 1, 1)  # exactly 9/36 in every window: not > 0.25
    assert directional_accuracy(uniform, two, mask) == (0, 1)
    split = torch.full((1, 36, 1, 1), -30.0)
    split[0, [10, 28]] = 30.0  # half the mass on each mode
    assert directional_accuracy(split, two, mask) == (1, 1)
    one_side = torch.full((1, 36, 1, 1), -30.0)
    one_side[0, 10] = 30.0
    assert directional_accuracy(one_side, two, mask) == (0, 1)
    assert directional_accuracy(split, two, ~mask) == (0, 0)


def test_the_mean_alpha_ib_of_the_training_samples_is_the_mean_of_the_per_sample_values(tmp_path) -> None:
    import itertools

    import numpy as np

    from learner.config import LearnerConfig
    from learner.dataset import AlphaIbMean
    from learner.labels import LabelMaker
    from replay.config import ReplayConfig
    from replay.store import Encoded, ReplayReader, ReplayWriter
    from tests.replay_support import make_sample

    samples = [make_sample("a", seq, n=128) for seq in range(12)]
    writer = ReplayWriter(tmp_path / "replay", ReplayConfig())
    writer.append([Encoded.of(s) for s in samples])
    writer.close()
    cfg = LearnerConfig()  # alpha_mean_samples 256: all 12
    maker = LabelMaker(cfg.labels, cfg.augment, train=False)
    by_hand = {}
    for s in samples:  # (N_pos + 1) / max(N_obs, N_pos + 1) of the unaugmented label (docs/method.md §6)
        ex = maker.make(s, np.random.default_rng(0))
        n_pos, n_obs = float(ex.slp_label.sum()), float(ex.drivable.sum())
        by_hand[(s.robot_id, s.seq)] = (n_pos + 1) / max(n_obs, n_pos + 1)
    assert len(set(by_hand.values())) > 1
    reader = ReplayReader(tmp_path / "replay")
    mean = AlphaIbMean(cfg)
    keys = list(by_hand)
    value = mean.of(reader, keys)
    assert value == pytest.approx(np.mean(list(by_hand.values())), rel=1e-6)
    assert mean.of(reader, keys) == value  # the per-sample values are kept
    capped = AlphaIbMean(LearnerConfig(objective={"alpha_mean_samples": 4})).of(reader, keys)
    assert any(capped == pytest.approx(np.mean(c), rel=1e-6) for c in itertools.combinations(by_hand.values(), 4))
    assert math.isnan(AlphaIbMean(cfg).of(reader, []))
    reader.close()
