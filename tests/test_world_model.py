"""The world model of docs/method.md §12: shapes, args, the reduced grid, input conditioning, the composite, the
mixture head's scale bounds and the rejection sampler."""

import numpy as np
import pytest
import torch

from agent.models.world_model.mixture import HEAD_PARAMETERS, MAX_ROAD_LOG_SCALE, MIN_LOG_SCALE, quantise, split_head
from agent.models.world_model.net import (
    ROAD_ONE,
    WorldModelArgs,
    WorldModelNet,
    complete,
    complete_batch,
    composite,
    condition,
    count_parameters,
    coverage,
    full_input,
    grid_mismatch,
    grid_scale,
    reduce,
)
from core.errors import ConfigError

torch.set_num_threads(1)
TINY = WorldModelArgs(scale=2, widths=(8, 8, 8), latents=(1, 1, 1), z_channels=4, mixtures=3)
N = 16


def tiny(seed: int = 0) -> WorldModelNet:
    torch.manual_seed(seed)
    return WorldModelNet(TINY).eval()


def with_road(net: WorldModelNet, mean: float, log_scale: float) -> WorldModelNet:
    """Set the mixture head so that every component's road mean and log-scale are these constants."""
    k = TINY.mixtures
    with torch.no_grad():
        head = net.decoder.head
        head.weight[k : 2 * k].zero_()  # parameter-major layout: block 1 is the means of channel r
        head.bias[k : 2 * k].fill_(mean)
        head.weight[10 * k : 11 * k].zero_()  # block 1 + 9 is the log-scales of channel r
        head.bias[10 * k : 11 * k].fill_(log_scale)
    return net


def inputs(b: int = 1):
    torch.manual_seed(1)
    bev = torch.rand(b, 9, N, N)
    observed = torch.zeros(b, N, N, dtype=torch.bool)
    observed[:, N // 2 :] = True
    traj = torch.zeros(b, N, N, dtype=torch.bool)
    traj[:, 2:14, 8] = True
    return bev, observed, traj


def test_shapes_of_the_training_and_inference_passes() -> None:
    net, n = tiny(), N // 2
    bev, observed, traj = inputs(2)
    x_full, full_observed = full_input(bev, observed, 2)
    x_cond = condition(bev, observed, traj, 2)
    assert x_full.shape == (2, 9, n, n) and full_observed.shape == (2, n, n) and x_cond.shape == (2, 10, n, n)
    out = net(x_full, x_cond)
    assert out.mixture.logits.shape == (2, 3, n, n)
    assert out.mixture.means.shape == out.mixture.log_scales.shape == (2, 9, 3, n, n)
    assert out.mixture.coeffs.shape == (2, 11, 3, n, n)
    assert len(out.layers) == 3  # one per stochastic layer, coarsest first
    assert [d.prior.mean.shape[-1] for d in out.layers] == [2, 4, 8]  # n / 2^l
    assert all(d.full.mean.shape == d.partial.log_std.shape == (2, 4, *d.prior.mean.shape[-2:]) for d in out.layers)
    with torch.inference_mode():
        sample = net.sample(net.encode(x_cond))
    assert sample.shape == (2, 9, n, n) and sample.min() >= 0 and sample.max() <= 1
    assert torch.allclose(sample * 255, torch.round(sample * 255), atol=1e-4)  # quantised to k/255


def test_default_args_and_grid_rule() -> None:
    args = WorldModelArgs()
    assert args.multiple_px == 64 and args.scale == 8 and sum(args.latents) == 12  # 256 px works at 32 px
    assert WorldModelArgs.from_dict(args.to_dict()) == args
    assert WorldModelArgs.from_dict({**args.to_dict(), "widths": [32, 48, 64, 64]}) == args
    net = WorldModelNet()
    assert count_parameters(net, inference_only=True) < count_parameters(net)
    with pytest.raises(ValueError, match="multiple of 8 px"):
        tiny().encode(torch.zeros(1, 6, 6, 6))
    with pytest.raises(ValueError, match="one entry per level"):
        WorldModelArgs(widths=(8, 8), latents=(1,))


def test_the_model_grid_follows_the_crop_resolution() -> None:
    # 1.6 m cells on every profile: the fast profile's 128 px at 0.4 m works at 32 px, like 256 px at 0.2 m
    assert (grid_scale(0.2), grid_scale(0.4), grid_scale(0.8), grid_scale(1.6)) == (8, 4, 2, 1)
    for bad in (0.3, 0.1, 3.2):
        with pytest.raises(ConfigError, match="1.6 m cells"):
            grid_scale(bad)
    fast = WorldModelArgs(scale=grid_scale(0.4))
    assert grid_mismatch(fast, 128, 0.4) is None and grid_mismatch(WorldModelArgs(), 256, 0.2) is None
    assert "3.2 m cells" in grid_mismatch(WorldModelArgs(), 128, 0.4)  # scale-8 weights on the fast crop
    assert "multiple of the world model's 32 px" in grid_mismatch(fast, 80, 0.4)


def reduction_case():
    """A 4 x 4 crop in 2 x 2 blocks: all seen, 3 of 4 road | half seen, 1 of 2 road | unseen | a quarter seen, road."""
    bev = torch.zeros(1, 9, 4, 4)
    bev[0, 0] = torch.tensor([[0.9, 0.8, 0.7, 0.2], [0.6, 0.3, 0.3, 0.1], [0.9, 0.9, 0.9, 0.2], [0.9, 0.9, 0.4, 0.9]])
    bev[0, 1] = 0.2
    bev[0, 1, 0, 0] = 0.6
    bev[0, 2:] = 0.4
    observed = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.bool)[None]
    return bev, observed


def test_reduce_to_the_model_grid() -> None:
    bev, observed = reduction_case()
    x, share = reduce(bev, observed, 2)
    assert share[0].tolist() == [[1.0, 0.5], [0.0, 0.25]]
    level = 2 / 255  # spacing of the 256 levels in [-1, 1]
    # road by majority of the seen cells; unseen: the level at 0.5
    assert torch.allclose(x[0, 0], torch.tensor([[1.0, -1.0], [1 / 255, 1.0]]), atol=1e-6)
    # eps: the mean over the seen cells (0.3 -> -0.4) on road, else the 0.5 fill
    assert torch.allclose(x[0, 1], torch.tensor([[-0.4, 1 / 255], [1 / 255, -0.6]]), atol=level / 2)
    assert torch.allclose(x[0, 2], torch.tensor([[-0.2, -0.2], [-1.0, -0.2]]), atol=level / 2)  # no colour unseen
    assert torch.allclose((x + 1) * 127.5, torch.round((x + 1) * 127.5), atol=1e-4)  # on the 256 levels
    x_full, full_observed = full_input(bev, observed, 2)
    assert torch.equal(x_full, x) and full_observed[0].tolist() == [[True, True], [False, False]]
    assert quantise(torch.tensor([-2.0, 2.0, 0.0])).tolist() == pytest.approx([-1.0, 1.0, 1 / 255], abs=1e-6)


def test_condition_paints_trajectories_and_keeps_the_share() -> None:
    bev, observed = reduction_case()
    traj = torch.zeros(1, 4, 4, dtype=torch.bool)
    traj[0, 3, 0] = True  # dilated 3 x 3 it reaches only the unseen block (1, 0)
    x = condition(bev, observed, traj, 2)
    assert x.shape == (1, 10, 2, 2)
    assert x[0, 0].tolist() == [[1.0, -1.0], [1.0, 1.0]]  # r := 1 in the painted block, unseen before
    assert torch.equal(x[0, 9], reduce(bev, observed, 2)[1][0])  # m: the observed share, not the painted road
    assert torch.equal(x[0, 1:9], reduce(bev, observed, 2)[0][0, 1:])


def test_composite_keeps_the_observation_and_fills_the_rest() -> None:
    bev, observed = reduction_case()
    traj = torch.zeros(1, 4, 4, dtype=torch.bool)
    traj[0, 0, 3] = True
    sample = torch.arange(36, dtype=torch.float32).view(1, 9, 2, 2) / 36
    x_hat = composite(sample, bev, observed, traj)
    assert x_hat.shape == (1, 9, 4, 4)
    road = (bev[0, 0] > 0.5) | torch.tensor([[0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    up = sample[0].repeat_interleave(2, 1).repeat_interleave(2, 2)
    assert torch.equal(x_hat[0, 0][observed[0]], road[observed[0]].float())  # the decision, trajectories as road
    assert torch.equal(x_hat[0, 1:][:, observed[0]], bev[0, 1:][:, observed[0]])
    assert torch.equal(x_hat[0][:, ~observed[0]], up[:, ~observed[0]])  # the sample, upsampled, elsewhere


def test_sampler_accepts_the_first_try_that_covers_the_trajectory() -> None:
    net = with_road(tiny(), mean=2.0, log_scale=-5.0)  # r_hat = 1 everywhere
    bev, observed, traj = inputs()
    x_hat, cov, used = complete_batch(net, bev, observed, traj, tries=10)
    assert cov.tolist() == [1.0] and used.tolist() == [1]
    assert torch.all(x_hat[0, 0][~observed[0]] >= ROAD_ONE)  # the sample fills what x did not see


def test_sampler_keeps_the_best_try_when_none_is_accepted() -> None:
    bev, observed, traj = inputs()
    never = with_road(tiny(), mean=-2.0, log_scale=-5.0)  # r_hat = 0 wherever the sample fills in
    _, cov, used = complete_batch(never, bev, observed, traj, tries=4)
    assert cov.tolist() == [0.5] and used.tolist() == [4]  # only the 6 observed (painted) of 12 trajectory cells
    # r_hat = 1 on each filled-in cell with probability ~0.3: replay the tries with the same generator
    sometimes = with_road(tiny(), mean=0.95, log_scale=-3.0)
    seeded = torch.Generator().manual_seed(3)
    x_hat, cov, used = complete_batch(sometimes, bev, observed, traj, tries=5, generator=seeded)
    gen = torch.Generator().manual_seed(3)
    with torch.inference_mode():
        acts = sometimes.encode(condition(bev, observed, traj, TINY.scale))
        draws = [composite(sometimes.sample(acts, gen), bev, observed, traj) for _ in range(5)]
    covs = [coverage(d, traj).item() for d in draws]
    assert max(covs) < 1.0 and used.tolist() == [5]
    best = int(np.argmax(covs))  # the first of the best
    assert cov.item() == pytest.approx(covs[best]) and torch.equal(x_hat, draws[best])


def test_sampler_without_trajectories_and_numpy_entry() -> None:
    bev, observed, _ = inputs()
    none = torch.zeros(1, N, N, dtype=torch.bool)
    _, cov, used = complete_batch(tiny(), bev, observed, none, tries=10)
    assert cov.tolist() == [1.0] and used.tolist() == [1]
    out = complete(tiny(), bev[0].numpy(), observed[0].numpy(), none[0].numpy(), tries=3,
                   generator=torch.Generator().manual_seed(0))
    again = complete(tiny(), bev[0].numpy(), observed[0].numpy(), none[0].numpy(), tries=3,
                     generator=torch.Generator().manual_seed(0))
    assert out.bev.shape == (9, N, N) and out.bev.dtype == np.float32 and out.tries == 1
    assert np.array_equal(out.bev, again.bev)  # seeded: the same draw
    with pytest.raises(ValueError, match="tries"):
        complete_batch(tiny(), bev, observed, none, tries=0)


def test_the_road_scale_is_capped_and_the_others_only_floored() -> None:
    k = 2
    out = torch.zeros(1, k * HEAD_PARAMETERS, 1, 3)
    out[:, 10 * k : 19 * k, 0, 0] = 20.0  # every log-scale far above the cap
    out[:, 10 * k : 19 * k, 0, 1] = -20.0  # and far below the floor
    scales = split_head(out, k).log_scales  # (1, 9, K, 1, 3)
    assert torch.all(scales[:, 0, :, 0, 0] == MAX_ROAD_LOG_SCALE) and torch.all(scales[:, 1:, :, 0, 0] == 20.0)
    assert torch.all(scales[..., 0, 1] == MIN_LOG_SCALE) and torch.all(scales[..., 0, 2] == 0.0)
