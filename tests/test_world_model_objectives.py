"""L_WM of docs/method.md §12 on tiny tensors: the mixture likelihood, the KL terms, posterior matching, masking,
and what the training objective adds against posterior collapse: KL warm-up, free bits, the road term."""

import math

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from agent.models.world_model.mixture import N_COEFFS, Mixture
from agent.models.world_model.net import Gaussian, WorldModelArgs, WorldModelNet, condition, full_input
from learner.world_model.objectives import (
    distortion,
    gaussian_kl,
    kl_terms,
    log_likelihood,
    road_nll,
    world_model_loss,
)

torch.set_num_threads(1)
LEVELS = torch.arange(256) * (2 / 255) - 1  # the 256 values of [-1, 1]


def one_channel_mixture(channel: int, k: int = 3, seed: int = 0) -> Mixture:
    """A mixture over 256 cells in a row where every channel but `channel` is a point mass at -1."""
    g = torch.Generator().manual_seed(seed)
    means = torch.full((1, 9, k, 1, 256), -1.0)
    log_scales = torch.full((1, 9, k, 1, 256), -12.0)
    means[:, channel] = torch.rand(k, 1, 1, generator=g) * 2 - 1
    log_scales[:, channel] = torch.rand(k, 1, 1, generator=g) * 2 - 4
    coeffs = torch.zeros(1, N_COEFFS, k, 1, 256)
    if channel == 2:  # R | r, B, G: its mean moves with the (fixed) earlier channels
        coeffs[:, 4:7] = torch.tensor([0.5, -0.3, 0.8]).view(1, 3, 1, 1, 1)
    if channel == 6:  # intensity | ground
        coeffs[:, 8] = 0.7
    return Mixture(torch.randn(1, k, 1, 1, generator=g).expand(1, k, 1, 256), means, log_scales, coeffs)


@pytest.mark.parametrize("channel", range(9))
def test_each_channel_is_a_pmf_over_the_256_levels(channel: int) -> None:
    x = torch.full((1, 9, 1, 256), -1.0)
    x[0, channel, 0] = LEVELS
    p = log_likelihood(one_channel_mixture(channel), x).exp()
    assert p.shape == (1, 1, 256)
    assert p.sum().item() == pytest.approx(1.0, abs=1e-4)


def test_point_masses_at_the_edges() -> None:
    mix = one_channel_mixture(0)
    mix.means[:, 0] = 1.0
    mix.log_scales[:, 0] = -12.0
    x = torch.full((1, 9, 1, 256), -1.0)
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
    bev = torch.rand(2, 9, 8, 8)
    observed = torch.zeros(2, 8, 8, dtype=torch.bool)
    observed[:, :4] = True
    x_full, _ = full_input(bev, torch.ones_like(observed), 1)
    out = net(x_full, condition(bev, observed, torch.zeros_like(observed), 1))
    return net, out, x_full


def test_elbo_plus_posterior_matching_adds_up() -> None:
    _, out, x_full = tiny_pass()
    full_obs = torch.ones(2, 8, 8, dtype=torch.bool)
    parts = world_model_loss(out, x_full, full_obs, pm_weight=1.0)
    n_dims = 8 * 8 * 9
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


def head_grads(weight: float, free_nats: float = 0.0) -> dict[str, float]:
    """Absolute KL-term gradient summed over each head kind, on a one-layer net (no later KL sees z_1)."""
    net, out, x_full = tiny_pass(latents=(0, 1))
    parts = world_model_loss(out, x_full, torch.ones(2, 8, 8, dtype=torch.bool), kl_weight=weight,
                             free_nats=free_nats, road_weight=0.0)
    (parts.objective - parts.distortion).backward()  # the KL terms alone
    return {key: sum(p.grad.abs().sum().item() for n, p in net.named_parameters() if key in n and p.grad is not None)
            for key in ("q_full", "q_partial", "prior")}


def test_kl_warmup_weights_the_pull_on_q_theta_only() -> None:
    _, out, x_full = tiny_pass()
    full_obs = torch.ones(2, 8, 8, dtype=torch.bool)
    kl_p, kl_m = kl_terms(out.layers, 8 * 8 * 9)
    warm = world_model_loss(out, x_full, full_obs, kl_weight=0.25, road_weight=0.0)
    cold = world_model_loss(out, x_full, full_obs, road_weight=0.0)
    assert warm.kl_prior.item() == cold.kl_prior.item() and warm.total.item() == cold.total.item()
    # the objective counts each KL once per side: the pull on q_theta (x kl_weight) and the teaching of p, q_phi
    pulled = warm.distortion + (0.25 + 1) * (kl_p.mean() + kl_m.mean())
    assert warm.objective.item() == pytest.approx(pulled.item(), rel=1e-5)
    at_0, at_1 = head_grads(0.0), head_grads(1.0)
    assert at_0["q_full"] == 0 and at_1["q_full"] > 0  # at weight 0 no KL pulls on q_theta's heads
    assert at_0["q_partial"] == pytest.approx(at_1["q_partial"], rel=1e-5)  # q_phi learns at full strength throughout
    assert at_0["prior"] == pytest.approx(at_1["prior"], rel=1e-5) and at_0["prior"] > 0  # and so does the prior


def test_at_full_weight_without_free_bits_the_gradient_is_l_wm() -> None:
    grads = []
    for objective in (True, False):
        net, out, x_full = tiny_pass()
        parts = world_model_loss(out, x_full, torch.ones(2, 8, 8, dtype=torch.bool), road_weight=0.0)
        kl_p, kl_m = kl_terms(out.layers, 8 * 8 * 9)  # both sides undetached: L_WM's own gradient
        (parts.objective if objective else parts.distortion + (kl_p + kl_m).mean()).backward()
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None]))
    assert torch.allclose(grads[0], grads[1], atol=1e-6)


def test_free_bits_stop_the_pull_below_the_floor() -> None:
    _, out, _ = tiny_pass(latents=(0, 1))
    layer = out.layers[0]
    kl = torch.cat([gaussian_kl(layer.full, layer.prior), gaussian_kl(layer.full, layer.partial)])  # nats; 2x8x8 dims
    dims = out.layers[0].full.mean[0].numel()
    below, above = head_grads(1.0, free_nats=2 * kl.max().item() / dims), head_grads(1.0, free_nats=0.0)
    assert above["q_full"] > 0 and below["q_full"] == 0  # under the floor the KL does not pull on q_theta
    assert below["prior"] == pytest.approx(above["prior"], rel=1e-5)  # the prior and q_phi still learn
    assert below["q_partial"] == pytest.approx(above["q_partial"], rel=1e-5)
    tiny = head_grads(1.0, free_nats=0.5 * kl.min().item() / dims)  # a floor below both samples' KL changes nothing
    assert tiny["q_full"] == pytest.approx(above["q_full"], rel=1e-5)


def test_road_term_is_the_road_channels_marginal_nll() -> None:
    mix = one_channel_mixture(0)  # every other channel is a point mass at -1, so log p(x) = log p(r)
    x = torch.full((1, 9, 1, 256), -1.0)
    x[0, 0, 0] = LEVELS
    observed = torch.ones(1, 1, 256, dtype=torch.bool)
    assert road_nll(mix, x, observed).item() == pytest.approx(-log_likelihood(mix, x).mean().item(), abs=1e-4)
    observed[0, 0, 128:] = False
    assert road_nll(mix, x, observed).item() == pytest.approx(-log_likelihood(mix, x)[0, 0, :128].mean().item(),
                                                              abs=1e-4)
    _, out, x_full = tiny_pass()
    full_obs = torch.ones(2, 8, 8, dtype=torch.bool)
    plain, weighted = (world_model_loss(out, x_full, full_obs, road_weight=w) for w in (0.0, 3.0))
    assert weighted.total.item() == plain.total.item()  # L_WM itself does not change
    assert weighted.objective.item() == pytest.approx((plain.objective + 3 * plain.road).item(), rel=1e-5)


def test_distortion_is_masked_and_normalised_per_observed_dimension() -> None:
    _, out, x_full = tiny_pass()
    mask = torch.zeros(2, 8, 8, dtype=torch.bool)
    mask[:, 2:5, 1:7] = True  # 18 cells
    d = distortion(out.mixture, x_full, mask)
    ll = log_likelihood(out.mixture, x_full)
    assert torch.allclose(d, -(ll * mask).sum(dim=(1, 2)) / (18 * 9))
    changed = x_full.clone()
    changed[:, :, 6:] = -changed[:, :, 6:]  # edit only unobserved cells
    assert torch.allclose(distortion(out.mixture, changed, mask), d)
    assert math.isfinite(d.sum().item())


def test_posterior_matching_pulls_on_both_encoders() -> None:
    net, out, x_full = tiny_pass()
    _, kl_match = kl_terms(out.layers, 8 * 8 * 9)
    kl_match.mean().backward()
    grad_full = sum(p.grad.abs().sum() for n, p in net.named_parameters() if "q_full" in n and p.grad is not None)
    grad_partial = sum(p.grad.abs().sum() for n, p in net.named_parameters() if "q_partial" in n and p.grad is not None)
    assert grad_full > 0 and grad_partial > 0  # not detached (docs/method.md §12)
