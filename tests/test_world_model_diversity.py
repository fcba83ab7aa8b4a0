"""Diversity of the world model's completions by region (learner/world_model/diversity.py): the
mixture's road probability, the regions, and the law of total variance."""

import numpy as np
import pytest
import torch

from agent.lanes.raster import Grid
from agent.models.world_model.mixture import HEAD_PARAMETERS, road_probability, sample_mixture, split_head
from agent.models.world_model.net import WorldModelArgs, WorldModelNet
from learner.config import AugmentConfig
from learner.world_model.data import PairMaker
from learner.world_model.diversity import REGIONS, diversity_scores, regions
from learner.world_model.evaluation import partial_road
from learner.world_model.synthetic import synthetic_sample

torch.set_num_threads(1)
TINY = WorldModelArgs(scale=2, widths=(8, 8, 8), latents=(1, 1, 1), z_channels=4, mixtures=3)
GRID = Grid(size_px=32, resolution_m=0.8)  # TINY reduces by 2: 1.6 m cells


def pairs(seed: int, count: int) -> list:
    rng = np.random.default_rng(seed)
    maker = PairMaker(GRID, AugmentConfig(), train=False, condition="present")
    return [maker.make(synthetic_sample(rng, GRID, seq=i), np.random.default_rng(0)) for i in range(count)]


def test_road_probability_is_the_share_of_road_draws() -> None:
    torch.manual_seed(0)
    k = 3
    mix = split_head(torch.randn(1, k * HEAD_PARAMETERS, 2, 2) * 2, k)
    g = torch.Generator().manual_seed(1)
    draws = torch.stack([sample_mixture(mix, g)[0, 0] > 0.5 for _ in range(4000)]).float().mean(0)
    p = road_probability(mix)[0]
    assert p.shape == (2, 2) and torch.all((p >= 0) & (p <= 1))
    assert torch.allclose(draws, p, atol=0.03)  # 4000 draws: std <= 0.008


def test_regions_split_the_unobserved_cells_twice() -> None:
    pair = pairs(2, 1)[0]
    masks = regions(pair, near_m=4.0, resolution_m=GRID.resolution_m)
    assert tuple(masks) == REGIONS
    unobserved = masks["unobserved"]
    assert np.array_equal(masks["observed"], ~unobserved)
    split = masks["future_road"].astype(int) + masks["future_off_road"] + masks["unseen"]
    assert np.array_equal(split, unobserved.astype(int))  # exactly one of the three per unobserved cell
    assert np.array_equal(masks["near"] ^ masks["far"], unobserved) and not (masks["near"] & masks["far"]).any()
    assert partial_road(pair).any() and not (masks["far"] & partial_road(pair)).any()  # far is off the known road
    assert masks["far"].any() and masks["near"].any()


def test_completions_never_differ_where_x_saw_and_the_variances_add_up() -> None:
    torch.manual_seed(0)
    model = WorldModelNet(TINY)
    scores = diversity_scores(model, pairs(3, 2), resolution_m=GRID.resolution_m, draws=4, tries=2)
    assert set(scores) == set(REGIONS)
    assert scores["observed"].pairs == 2 and scores["observed"].disagreement == 0.0  # x_hat keeps x there
    assert 0 < scores["unobserved"].disagreement <= 1  # an untrained model draws coin flips
    for r in scores.values():
        if r.pairs:
            assert 0 <= r.between_z <= 0.25 and 0 <= r.within_z <= 0.25 and r.between_z + r.within_z <= 0.25 + 1e-9
    with pytest.raises(ValueError, match="at least 2 draws"):
        diversity_scores(model, pairs(3, 1), resolution_m=GRID.resolution_m, draws=1)
