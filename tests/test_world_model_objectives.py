"""L_WM of METHOD.md 12 on tiny tensors: the mixture likelihood, the KL terms, posterior matching, masking,
and the KL warm-up (issue 8)."""

import math

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from agent.world_model import Gaussian, WorldModelArgs, WorldModelNet, condition, full_input
from agent.world_model_mixture import Mixture
from learner.world_model_objectives import distortion, gaussian_kl, kl_terms, log_likelihood, world_model_loss

torch.set_num_threads(1)
LEVELS = torch.arange(256) * (2 / 255) - 1  # the 256 values of [-1, 1]


def one_channel_mixture(channel: int, k: int = 3, seed: int = 0) -> Mixture:
    """A mixture over 256 cells in a row where every channel but `channel` is a point mass at -1."""
    g = torch.Generator().manual_seed(seed)
    means = torch.full((1, 5, k, 1, 256), -1.0)
    log_scales = torch.full((1, 5, k, 1, 256), -12.0)
    means[:, channel] = torch.rand(k, 1, 1, generator=g) * 2 - 1
    log_scales[:, channel] = torch.rand(k, 1, 1, generator=g) * 2 - 4
    coeffs = torch.zeros(1, 7, k, 1, 256)
    if channel == 2:  # R | r, B, G: its mean moves with the (fixed) earlier channels
        coeffs[:, 4:] = torch.tensor([0.5, -0.3, 0.8]).view(1, 3, 1, 1, 1)
    return Mixture(torch.randn(1, k, 1, 1, generator=g).expand(1, k, 1, 256), means, log_scales, coeffs)


@pytest.mark.parametrize("channel", [0, 1, 2, 3, 4])
def test_each_channel_is_a_pmf_over_the_256_levels(channel: int) -> None:
    x = torch.full((1, 5, 1, 256), -1.0)
    x[0, channel, 0] = LEVELS
    p = log_likelihood(one_channel_mixture(channel), x).exp()
    assert p.shape == (1, 1, 256)
    assert p.sum().item() == pytest.approx(1.0, abs=1e-4)


def test_point_masses_at_the_edges() -> None:
    mix = one_channel_mixture(0)
    mix.means[:, 0] = 1.0
    mix.log_scales[:, 0] = -12.0
    x = torch.full((1, 5, 1, 256), -1.0)
    x[0, 0] = 1.0
    assert log_likelihood(mix, x).abs().max().item() < 1e-4  # all mass on the highest level


def test_gaussian_kl_matches_torch() -> None:
    g = torch.Generator().manual_seed(0)
    q = Gaussian(torch.randn(2, 3, 4, 4, generator=g), torch.randn(2, 3, 4, 4, generator=g) * 0.5)
    p = Gaussian(torch.randn(2, 3, 4, 4, generator=g), torch.randn(2, 3, 4, 4, generator=g) * 0.5)
    expected = kl_divergence(Normal(q.mean, q.log_std.exp()), Normal(p.mean, p.log_std.exp())).sum(dim=(1, 2, 3))
    assert torch.allclose(gaussian_kl(q, p), expected, atol=1e-5)
    assert torch.allclose(gaussian_kl(q, q), torch.zeros(2), atol=1e-6)
    # one cell: KL(N(1, 1) || N(0, 1)) = 1/2
    one = Gaussian(torch.ones(1, 1, 1, 1), torch.zeros(1, 1, 1, 1))
    zero = Gaussian(torch.zeros(1, 1, 1, 1), torch.zeros(1, 1, 1, 1))
    assert gaussian_kl(one, zero).item() == pytest.approx(0.5)


def tiny_pass(seed: int = 0, latents: tuple[int, ...] = (1, 1)):
    torch.manual_seed(seed)
    net = WorldModelNet(WorldModelArgs(scale=1, widths=(8, 8), latents=latents, z_channels=2, mixtures=2))
    bev = torch.rand(2, 5, 8, 8)
    observed = torch.zeros(2, 8, 8, dtype=torch.bool)
    observed[:, :4] = True
    x_full, _ = full_input(bev, torch.ones_like(observed), 1)
    out = net(x_full, condition(bev, observed, torch.zeros_like(observed), 1))
    return net, out, x_full


def test_elbo_plus_posterior_matching_adds_up() -> None:
    _, out, x_full = tiny_pass()
    full_obs = torch.ones(2, 8, 8, dtype=torch.bool)
    parts = world_model_loss(out, x_full, full_obs, pm_weight=1.0)
    n_dims = 8 * 8 * 5
    kl_p = sum(gaussian_kl(d.full, d.prior) for d in out.layers) / n_dims
    kl_m = sum(gaussian_kl(d.full, d.partial) for d in out.layers) / n_dims
    dist = -log_likelihood(out.mixture, x_full).sum(dim=(1, 2)) / n_dims
    assert parts.distortion.item() == pytest.approx(dist.mean().item(), rel=1e-5)
    assert parts.kl_prior.item() == pytest.approx(kl_p.mean().item(), rel=1e-5)
    assert parts.kl_match.item() == pytest.approx(kl_m.mean().item(), rel=1e-5)
    assert parts.total.item() == pytest.approx((dist + kl_p + kl_m).mean().item(), rel=1e-5)
    half = world_model_loss(out, x_full, full_obs, pm_weight=0.5)
    assert half.total.item() == pytest.approx((dist + kl_p + 0.5 * kl_m).mean().item(), rel=1e-5)
    assert kl_terms(out.layers, n_dims)[0].shape == (2,)


def test_kl_warmup_weights_the_pull_on_q_theta_only() -> None:
    _, out, x_full = tiny_pass()
    full_obs = torch.ones(2, 8, 8, dtype=torch.bool)
    n_dims = 8 * 8 * 5
    kl_p, kl_m, to_phi = kl_terms(out.layers, n_dims)
    assert torch.allclose(to_phi, kl_m)  # the same value, only the gradient differs
    warm = world_model_loss(out, x_full, full_obs, kl_weight=0.25)
    cold = world_model_loss(out, x_full, full_obs)
    assert warm.kl_prior.item() == cold.kl_prior.item() and warm.kl_match.item() == cold.kl_match.item()
    assert warm.total.item() == pytest.approx((warm.distortion + 0.25 * kl_p.mean() + kl_m.mean()).item(), rel=1e-5)

    def grads(weight: float) -> tuple[float, float]:
        net, out, x_full = tiny_pass(latents=(0, 1))  # one layer: no later KL sees z_1 through the top-down state
        _, _, to_phi = kl_terms(out.layers, n_dims)
        parts = world_model_loss(out, x_full, full_obs, kl_weight=weight)
        (parts.total - parts.distortion).backward()  # the KL terms alone
        per = [sum(p.grad.abs().sum().item() for n, p in net.named_parameters() if key in n and p.grad is not None)
               for key in ("q_full", "q_partial")]
        return per[0], per[1]

    full_at_0, partial_at_0 = grads(0.0)
    full_at_1, partial_at_1 = grads(1.0)
    assert full_at_0 == 0 and full_at_1 > 0  # at weight 0 no KL pulls on q_theta's heads
    assert partial_at_0 == pytest.approx(partial_at_1, rel=1e-5)  # q_phi learns at full strength throughout


def test_distortion_is_masked_and_normalised_per_observed_dimension() -> None:
    _, out, x_full = tiny_pass()
    mask = torch.zeros(2, 8, 8, dtype=torch.bool)
    mask[:, 2:5, 1:7] = True  # 18 cells
    d = distortion(out.mixture, x_full, mask)
    ll = log_likelihood(out.mixture, x_full)
    assert torch.allclose(d, -(ll * mask).sum(dim=(1, 2)) / (18 * 5))
    changed = x_full.clone()
    changed[:, :, 6:] = -changed[:, :, 6:]  # edit only unobserved cells
    assert torch.allclose(distortion(out.mixture, changed, mask), d)
    assert math.isfinite(d.sum().item())


def test_posterior_matching_pulls_on_both_encoders() -> None:
    net, out, x_full = tiny_pass()
    _, kl_match, _ = kl_terms(out.layers, 8 * 8 * 5)
    kl_match.mean().backward()
    grad_full = sum(p.grad.abs().sum() for n, p in net.named_parameters() if "q_full" in n and p.grad is not None)
    grad_partial = sum(p.grad.abs().sum() for n, p in net.named_parameters() if "q_partial" in n and p.grad is not None)
    assert grad_full > 0 and grad_partial > 0  # not detached (METHOD.md 12)
