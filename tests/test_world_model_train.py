"""World-model training (docs/method.md §12): pairs from samples, a few steps lower the loss, skipped updates,
weights on their own version line with save/load/hot-swap, DSLP batches on completions, the scores."""

import itertools
import json

import numpy as np
import pytest
import torch

from agent.lanes.raster import Grid
from agent.models.world_model.mixture import sample_mixture
from agent.models.world_model.net import WorldModelArgs, WorldModelNet, complete, condition, full_input
from core.errors import ReplayError, WeightsError
from learner.config import AugmentConfig, LabelConfig, WorldModelTrainConfig
from learner.labels import LabelMaker
from learner.weights import WeightsDir
from learner.world_model.data import Completer, PairMaker, collate_pairs, completed_batches, pair_batches
from learner.world_model.evaluation import completion_scores, disagreement, iou
from learner.world_model.synthetic import synthetic_sample
from learner.world_model.train import WorldModelLearner, warmup_lr

torch.set_num_threads(1)
TINY = WorldModelArgs(scale=2, widths=(8, 8, 8), latents=(1, 1, 1), z_channels=4, mixtures=3)
GRID = Grid(size_px=32, resolution_m=1.6)
CFG = WorldModelTrainConfig(lr=1e-2, warmup_steps=0, kl_warmup_steps=0, ema_decay=0.5, batch_size=2)


def samples(seed: int, count: int) -> list:
    rng = np.random.default_rng(seed)
    return [synthetic_sample(rng, GRID, seq=i) for i in range(count)]


def learner(batches, seed: int = 0, cfg: WorldModelTrainConfig = CFG, args: WorldModelArgs = TINY) -> WorldModelLearner:
    torch.manual_seed(seed)
    return WorldModelLearner(cfg, batches, model=WorldModelNet(args))


def fixed_batches():
    maker = PairMaker(GRID, AugmentConfig(), train=False, condition="present")
    return itertools.repeat(collate_pairs([maker.make(s, np.random.default_rng(0)) for s in samples(0, 2)]))


def test_pairs_condition_on_the_present_trajectories_only() -> None:
    sample = next(s for s in samples(3, 10) if len(s.trajectories) == 1)  # the ego alone, heading up
    rng = np.random.default_rng(0)
    present = PairMaker(GRID, AugmentConfig(), train=False, condition="present").make(sample, rng)
    everything = PairMaker(GRID, AugmentConfig(), train=False, condition="all").make(sample, rng)
    assert present.present.shape == present.full.shape == (9, 32, 32)
    assert np.all(everything.traj >= present.traj)
    # t <= t_s: the ego's cells end at the centre; with "all" they run on to the top edge
    assert present.traj[17:].sum() > 0 and present.traj[:15].sum() == 0 and everything.traj[:15].sum() > 0
    assert np.all(present.full_observed >= present.observed)
    assert np.array_equal(present.observed, sample.present_count > 0)  # identity crop on the same grid
    batch = next(pair_batches(samples(4, 5), PairMaker(GRID, AugmentConfig(), train=True, condition="present"),
                              2, np.random.default_rng(1)))
    assert batch.present.shape == (2, 9, 32, 32) and batch.traj.dtype == torch.bool


def test_a_few_steps_lower_the_loss() -> None:
    wm = learner(fixed_batches())
    stats = wm.run(20)
    losses = [s.loss for s in stats]
    assert np.mean(losses[-5:]) < 0.9 * losses[0]
    assert stats[-1].distortion < stats[0].distortion
    assert [s.step for s in stats] == list(range(1, 21)) and not any(s.skipped for s in stats)
    assert all(s.samples == 2 and np.isfinite(s.grad_norm) for s in stats)


def test_warmup_and_skipped_updates() -> None:
    assert [warmup_lr(1e-3, i, 4) for i in range(6)] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3])
    assert warmup_lr(1e-3, 0, 0) == 1e-3
    cfg = CFG.model_copy(update={"grad_clip_norm": 1e-6, "skip_grad_norm": 1e-6})  # every gradient is above the bound
    wm = learner(fixed_batches(), cfg=cfg)
    before = {k: v.clone() for k, v in wm.model.state_dict().items()}
    stats = wm.run(2)
    assert all(s.skipped for s in stats) and wm.skipped == 2 and wm.global_step == 2
    assert all(torch.equal(before[k], v) for k, v in wm.model.state_dict().items())
    with pytest.raises(ReplayError, match="ran out"):
        learner(iter([])).step()
    with pytest.raises(ValueError, match="skip_grad_norm"):
        WorldModelTrainConfig(grad_clip_norm=10.0, skip_grad_norm=5.0)


def test_weights_have_their_own_version_line_and_hot_swap(tmp_path) -> None:
    wm = learner(fixed_batches())
    wm.run(2)
    store = WeightsDir(tmp_path, kind="world_model")
    m1 = store.save(wm.inference_model, parent=None, step=wm.global_step)
    assert (m1.kind, m1.version, store.versions()) == ("world_model", 1, [1])
    assert WeightsDir(tmp_path).versions() == []  # the DSLP line is separate
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wm-v000001.json", "wm-v000001.safetensors"]
    live, manifest = store.load()
    assert WorldModelArgs.from_dict(manifest.model_args) == TINY
    pair = next(fixed_batches())
    args = (pair.present[0].numpy(), pair.observed[0].numpy(), pair.traj[0].numpy())

    def draw(model):
        return complete(model, *args, tries=2, generator=torch.Generator().manual_seed(5)).bev

    assert np.array_equal(draw(live), draw(wm.inference_model))
    wm.run(2)
    store.save(wm.inference_model, parent=1, step=wm.global_step)
    newer, m2 = store.load()
    assert m2.parent == 1 and not np.array_equal(draw(newer), draw(live))
    live = newer  # the swap: one reference, between two completions
    bad = tmp_path / "wm-v000003.safetensors"
    store.save(wm.inference_model, parent=2, step=wm.global_step)
    bad.write_bytes(bad.read_bytes()[:-8])
    with pytest.raises(WeightsError, match="does not match"):
        store.load(3)
    assert np.array_equal(draw(live), draw(newer))  # refused weights leave the live ones in place
    data = json.loads((tmp_path / "wm-v000001.json").read_text())
    (tmp_path / "v000001.json").write_text(json.dumps(data))  # world-model weights under a DSLP name
    with pytest.raises(WeightsError, match="not 'dslp'"):
        WeightsDir(tmp_path).load(1)
    with pytest.raises(WeightsError, match="cannot be saved"):
        WeightsDir(tmp_path / "x").save(wm.inference_model, parent=None, step=0)


def test_dslp_trains_on_completions() -> None:
    labels = LabelConfig(size_px=128, resolution_m=0.4)
    grid = Grid(size_px=128, resolution_m=0.4)
    completer = Completer(WorldModelNet(TINY), grid, condition="present", tries=2,
                          generator=torch.Generator().manual_seed(0))
    done = completer.complete(samples(5, 1)[0])
    assert done.present.shape == (9, 128, 128) and done.resolution_m == 0.4 and np.all(done.present_count == 1)
    assert done.full.shape == (9, 128, 128) and done.static_vehicles.shape == (128, 128)
    maker = LabelMaker(labels, AugmentConfig(), train=True)
    batch = next(completed_batches(samples(6, 2), completer, maker, 2, np.random.default_rng(0)))
    assert batch.bev.shape == (2, 9, 128, 128)
    assert torch.equal(batch.drivable, batch.bev[:, 0] > 0)  # D = {r_hat > 0} (docs/method.md §6)


def test_completion_scores_and_their_parts() -> None:
    a = np.zeros((4, 4), bool)
    a[:2] = True
    b = np.zeros((4, 4), bool)
    b[1:3] = True
    everywhere = np.ones((4, 4), bool)
    assert iou(a, b, everywhere) == pytest.approx(4 / 12) and np.isnan(iou(a, b, np.zeros((4, 4), bool)))
    assert disagreement(np.stack([a, b, a]), everywhere) == pytest.approx((0.5 + 0 + 0.5) / 3)
    maker = PairMaker(GRID, AugmentConfig(), train=False, condition="present")
    pairs = [maker.make(s, np.random.default_rng(0)) for s in samples(7, 2)]
    scores = completion_scores(WorldModelNet(TINY), pairs, draws=3, tries=2)
    assert scores.pairs == 2
    assert 0 <= scores.iou_unobserved_partial <= scores.iou_observed_partial <= 1  # nothing is seen unobserved
    assert all(0 <= v <= 1 for v in (scores.diversity_unobserved, scores.coverage, scores.accepted))


def test_the_posterior_does_not_collapse_on_a_fixed_batch() -> None:
    """Under L_WM alone (no road term, no free bits) the KLs go to ~0 and the road stays at chance; with
    the objective's road term and free bits, z carries the road of x_full (q_theta's reconstruction)."""
    args = WorldModelArgs(scale=2, widths=(16, 16, 16), latents=(1, 1, 1), z_channels=4, mixtures=3)
    grid = Grid(64, 0.8)
    maker = PairMaker(grid, AugmentConfig(), train=False, condition="present")
    rng = np.random.default_rng(0)
    batch = collate_pairs([maker.make(synthetic_sample(rng, grid, seq=i), np.random.default_rng(0)) for i in range(4)])
    x_full, full_observed = full_input(batch.full, batch.full_observed, 2)
    x_cond = condition(batch.present, batch.observed, batch.traj, 2)
    truth = x_full[:, 0] > 0

    def train(steps: int, **update: float) -> tuple[float, float]:
        cfg = WorldModelTrainConfig(lr=1e-2, warmup_steps=0, ema_decay=0.5, batch_size=4, kl_warmup_steps=20, **update)
        wm = learner(itertools.repeat(batch), cfg=cfg, args=args)
        stats = wm.run(steps)
        with torch.no_grad():
            road = sample_mixture(wm.model(x_full, x_cond).mixture, torch.Generator().manual_seed(0))[:, 0] > 0.5
        return stats[-1].kl_prior, iou(road.numpy(), truth.numpy(), full_observed.numpy())

    kl, road_iou = train(100)
    assert kl > 0.02 and road_iou > 0.8
    kl, road_iou = train(60, road_weight=0.0, free_nats_per_latent=0.0)
    assert kl < 0.005 and road_iou < 0.4
