"""The world model of METHOD.md 12: shapes, args, input conditioning, sampling and the rejection sampler."""

import numpy as np
import pytest
import torch

from agent.world_model import (
    ROAD_ONE,
    WorldModelArgs,
    WorldModelNet,
    complete,
    complete_batch,
    condition,
    count_parameters,
    coverage,
    full_input,
    quantise,
)

torch.set_num_threads(1)
TINY = WorldModelArgs(widths=(8, 8, 8), latents=(1, 1, 1), z_channels=4, mixtures=3, out_features=8)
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
        head.weight[6 * k : 7 * k].zero_()  # block 6 is the log-scales of channel r
        head.bias[6 * k : 7 * k].fill_(log_scale)
    return net


def inputs(b: int = 1):
    torch.manual_seed(1)
    bev = torch.rand(b, 5, N, N)
    observed = torch.zeros(b, N, N, dtype=torch.bool)
    observed[:, N // 2 :] = True
    traj = torch.zeros(b, N, N, dtype=torch.bool)
    traj[:, 2:14, 8] = True
    return bev, observed, traj


def test_shapes_of_the_training_and_inference_passes() -> None:
    net = tiny()
    bev, observed, traj = inputs(2)
    out = net(full_input(bev), condition(bev, observed, traj))
    assert out.mixture.logits.shape == (2, 3, N, N)
    assert out.mixture.means.shape == out.mixture.log_scales.shape == (2, 5, 3, N, N)
    assert out.mixture.coeffs.shape == (2, 7, 3, N, N)
    assert len(out.layers) == 3  # one per stochastic layer, coarsest first
    assert [d.prior.mean.shape[-1] for d in out.layers] == [2, 4, 8]  # N / (stem 2 * 2^l)
    assert all(d.full.mean.shape == d.partial.log_std.shape == (2, 4, *d.prior.mean.shape[-2:]) for d in out.layers)
    with torch.inference_mode():
        x_hat = net.sample(net.encode(condition(bev, observed, traj)))
    assert x_hat.shape == (2, 5, N, N) and x_hat.min() >= 0 and x_hat.max() <= 1
    assert torch.allclose(x_hat * 255, torch.round(x_hat * 255), atol=1e-4)  # quantised to k/255


def test_default_args_and_grid_rule() -> None:
    args = WorldModelArgs()
    assert args.multiple_px == 64 and sum(args.latents) == 12 and args.latents[0] == 0
    assert WorldModelArgs.from_dict(args.to_dict()) == args
    assert WorldModelArgs.from_dict({**args.to_dict(), "widths": [32, 48, 64, 64, 64, 64]}) == args
    net = WorldModelNet()
    assert count_parameters(net, inference_only=True) < count_parameters(net)
    with pytest.raises(ValueError, match="not a multiple of 8"):
        tiny().encode(torch.zeros(1, 6, 12, 12))
    with pytest.raises(ValueError, match="one entry per level"):
        WorldModelArgs(widths=(8, 8), latents=(1,))


def test_condition_paints_trajectories_after_the_mask() -> None:
    bev, observed, traj = inputs()
    bev[:, 0] = 0.2  # no road anywhere: eps := 0.5, i.e. 0 in [-1, 1]
    x = condition(bev, observed, traj)
    assert x.shape == (1, 6, N, N)
    painted = torch.zeros(N, N, dtype=torch.bool)
    painted[1:15, 7:10] = True  # the trajectory cells dilated 3 x 3
    assert torch.equal(x[0, 0] == 1.0, painted)
    assert torch.allclose(x[0, 0][~painted], torch.tensor(-0.6))
    assert torch.all(x[0, 1] == 0.0)
    assert torch.equal(x[0, 5], observed[0].float())  # m from the counts, not from the painted road
    assert torch.allclose(x[0, 2:5], bev[0, 2:5] * 2 - 1)


def test_full_input_is_on_the_256_levels() -> None:
    bev = torch.tensor([0.0, 0.5, 1.0, 0.2, 0.7]).view(1, 5, 1, 1).expand(1, 5, 2, 2).clone()
    x = full_input(bev)
    assert torch.allclose((x + 1) * 127.5, torch.round((x + 1) * 127.5), atol=1e-4)
    # r <= 0.5, so eps := 0.5, whose nearest level is 128/255
    assert x[0, 0, 0, 0] == -1.0 and x[0, 1, 0, 0] == pytest.approx(1 / 255, abs=1e-6)
    assert quantise(torch.tensor([-2.0, 2.0, 0.0])).tolist() == pytest.approx([-1.0, 1.0, 1 / 255], abs=1e-6)


def test_sampler_accepts_the_first_try_that_covers_the_trajectory() -> None:
    net = with_road(tiny(), mean=2.0, log_scale=-5.0)  # r_hat = 1 everywhere
    bev, observed, traj = inputs()
    x_hat, cov, used = complete_batch(net, bev, observed, traj, tries=10)
    assert cov.tolist() == [1.0] and used.tolist() == [1]
    assert torch.all(x_hat[0, 0] >= ROAD_ONE)


def test_sampler_keeps_the_best_try_when_none_is_accepted() -> None:
    bev, observed, traj = inputs()
    never = with_road(tiny(), mean=-2.0, log_scale=-5.0)  # r_hat = 0 everywhere
    _, cov, used = complete_batch(never, bev, observed, traj, tries=4)
    assert cov.tolist() == [0.0] and used.tolist() == [4]
    # r_hat = 1 on each cell with probability ~1/2: replay the tries with the same generator
    sometimes = with_road(tiny(), mean=1.0, log_scale=-3.0)
    seeded = torch.Generator().manual_seed(3)
    x_hat, cov, used = complete_batch(sometimes, bev, observed, traj, tries=5, generator=seeded)
    gen = torch.Generator().manual_seed(3)
    with torch.inference_mode():
        acts = sometimes.encode(condition(bev, observed, traj))
        draws = [sometimes.sample(acts, gen) for _ in range(5)]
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
    assert out.bev.shape == (5, N, N) and out.bev.dtype == np.float32 and out.tries == 1
    assert np.array_equal(out.bev, again.bev)  # seeded: the same draw
    with pytest.raises(ValueError, match="tries"):
        complete_batch(tiny(), bev, observed, none, tries=0)
