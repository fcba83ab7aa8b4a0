"""Training loss of the world model, docs/method.md §12: the ELBO on x_full plus posterior matching.

    L_WM = distortion(x*_full | z) + sum_k KL(q_theta || p) / n_dims + w_pm sum_k KL(q_theta || q_phi) / n_dims

with z ~ q_theta, all on the model's reduced grid (agent/models/world_model/net.py). The distortion is the negative
log-likelihood of the factorised discretised logistic mixture, masked to the cells observed in x_full
and normalised by (observed cells x 9) (ours: x_full is itself partial); n_dims = H W 9. The
posterior-matching KL is not detached, so it pulls on q_theta too.

Ours, against the posterior collapse that made every completion a coin flip: training back-
propagates `objective`. It differs from L_WM in two ways, and each is a no-op at its neutral setting
(kl_weight 1, free_nats 0, road_weight 0). The road's capped scale, agent/models/world_model/mixture.py, also helps.
- Each KL is split by side. Its pull on q_theta (the other side detached) is weighted by kl_weight during
  a warm-up and floored per layer at free_nats per latent dimension (free bits, as in IAF): below the
  floor it does not pull at all. The prior and q_phi always learn from the full KL to a detached
  q_theta. At kl_weight 1 and free_nats 0 the gradient is L_WM's.
- road_weight adds the road channel's own NLL. The road is a small share of the distortion (one binary
  channel of nine, next to continuous colour, intensity and the lidar layers), and on a fixed batch of four pairs even a
  deterministic autoencoder (no KL at all) left road at chance after 600 steps, while with this term z
  carries the road within ~150 steps (docs/world_model.md).
Pure functions on batched tensors; every term is a per-sample value, the losses their batch means.
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import torch
from torch import Tensor
from torch.nn import functional

from agent.models.world_model.mixture import CHANNELS, LEVELS, Mixture, R, conditional_means
from agent.models.world_model.net import Gaussian, LayerDists, TrainOutput

log = logging.getLogger(__name__)

MAP_CHANNELS = CHANNELS  # replay/schema.py LAYERS
_EDGE = 0.999  # x below -EDGE is the lowest level, above +EDGE the highest (PixelCNN++)
_MIN_DELTA = 1e-5  # below this bin mass, use the density at the bin centre times the bin width


class WmLossParts(NamedTuple):
    """The world-model loss and its terms (scalars, batch means, nats per dimension unless said)."""

    objective: Tensor  # what training back-propagates; its value counts each KL once per side
    total: Tensor  # L_WM
    distortion: Tensor
    kl_prior: Tensor
    kl_match: Tensor
    road: Tensor  # the road channel's NLL per observed cell (nats per cell, not per dimension)


def _level_log_probs(x: Tensor, means: Tensor, log_scales: Tensor) -> Tensor:
    """(B, C, K, n, n) log-mass of x's level (B, C, n, n) under each discretised logistic (B, C, K, n, n)."""
    inv_s = torch.exp(-log_scales)
    centred = x[:, :, None] - means
    plus = inv_s * (centred + 1 / LEVELS)
    minus = inv_s * (centred - 1 / LEVELS)
    log_cdf_plus = plus - functional.softplus(plus)  # log sigmoid(plus): the lowest level's mass
    log_one_minus_cdf_minus = -functional.softplus(minus)  # the highest level's mass
    delta = torch.sigmoid(plus) - torch.sigmoid(minus)
    mid = inv_s * centred
    log_pdf_mid = mid - log_scales - 2 * functional.softplus(mid) - math.log(LEVELS / 2)
    inner = torch.where(delta > _MIN_DELTA, torch.log(delta.clamp(min=1e-12)), log_pdf_mid)
    xs = x[:, :, None].expand_as(means)
    return torch.where(xs < -_EDGE, log_cdf_plus, torch.where(xs > _EDGE, log_one_minus_cdf_minus, inner))


def log_likelihood(mix: Mixture, x: Tensor) -> Tensor:
    """(B, N, N) log p(x) per cell, summed over the nine channels, x (B, 9, N, N) on the 256 levels in [-1, 1]."""
    log_probs = _level_log_probs(x, conditional_means(mix, x), mix.log_scales)
    joint = log_probs.sum(dim=1) + functional.log_softmax(mix.logits, dim=1)  # (B, K, N, N)
    return torch.logsumexp(joint, dim=1)


def distortion(mix: Mixture, x: Tensor, observed: Tensor) -> Tensor:
    """(B,) -log p(x|z) over the cells observed in x_full, per dimension: / (observed cells x 9)."""
    nll = -(log_likelihood(mix, x) * observed).sum(dim=(1, 2))
    return nll / (observed.sum(dim=(1, 2)).clamp(min=1) * MAP_CHANNELS)


def road_nll(mix: Mixture, x: Tensor, observed: Tensor) -> Tensor:
    """(B,) -log p(r) per cell observed in x_full: the road channel alone, first in the chain, so its marginal."""
    log_probs = _level_log_probs(x[:, R : R + 1], mix.means[:, R : R + 1], mix.log_scales[:, R : R + 1])[:, 0]
    ll = torch.logsumexp(log_probs + functional.log_softmax(mix.logits, dim=1), dim=1)
    return -(ll * observed).sum(dim=(1, 2)) / observed.sum(dim=(1, 2)).clamp(min=1)


def gaussian_kl(q: Gaussian, p: Gaussian) -> Tensor:
    """(B,) KL(q || p) of diagonal Gaussians, summed over channels and cells."""
    var_ratio = torch.exp(2 * (q.log_std - p.log_std))
    mean_term = ((q.mean - p.mean) * torch.exp(-p.log_std)) ** 2
    kl = 0.5 * (var_ratio + mean_term - 1) - (q.log_std - p.log_std)
    return kl.sum(dim=(1, 2, 3))


def _detached(g: Gaussian) -> Gaussian:
    return Gaussian(g.mean.detach(), g.log_std.detach())


def layer_kls(layers: list[LayerDists]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(K, B) nats per layer: KL(q_theta || p) and KL(q_theta || q_phi) as they pull on q_theta (the other side
    detached), then the same two with q_theta detached, as they teach the prior and q_phi (equal values)."""
    on_theta = [(gaussian_kl(d.full, _detached(d.prior)), gaussian_kl(d.full, _detached(d.partial))) for d in layers]
    on_others = [(gaussian_kl(_detached(d.full), d.prior), gaussian_kl(_detached(d.full), d.partial)) for d in layers]
    prior_theta, match_theta = (torch.stack(t) for t in zip(*on_theta, strict=True))
    prior_other, match_other = (torch.stack(t) for t in zip(*on_others, strict=True))
    return prior_theta, match_theta, prior_other, match_other


def kl_terms(layers: list[LayerDists], n_dims: int) -> tuple[Tensor, Tensor]:
    """(B,) sum_k KL(q_theta || p) / n_dims and (B,) sum_k KL(q_theta || q_phi) / n_dims, gradients to both sides."""
    prior = torch.stack([gaussian_kl(d.full, d.prior) for d in layers]).sum(dim=0)
    match = torch.stack([gaussian_kl(d.full, d.partial) for d in layers]).sum(dim=0)
    return prior / n_dims, match / n_dims


def world_model_loss(
    out: TrainOutput,
    x_full: Tensor,
    full_observed: Tensor,
    *,
    pm_weight: float = 1.0,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    road_weight: float = 0.0,
) -> WmLossParts:
    """L_WM of docs/method.md §12 as batch means, and the objective that trains it (module docstring).

    Args:
        out: the training pass on (x*_full, x_cond).
        x_full: (B, 9, n, n) target on the 256 levels in [-1, 1] (`agent.world_model.full_input`).
        full_observed: (B, n, n) bool, cells observed in x_full (the same function's second output).
        pm_weight: w_pm of the posterior-matching term (1 in the reference).
        kl_weight: weight of both KLs' pull on q_theta (1 = L_WM; below 1 only during the warm-up).
        free_nats: per latent dimension of a layer, the KL below which that layer's KLs stop pulling
            on q_theta (free bits; 0 = L_WM's gradient).
        road_weight: weight of an extra term, the road channel's own NLL per observed cell (0 = L_WM).
    """
    n_dims = x_full.shape[-1] * x_full.shape[-2] * MAP_CHANNELS
    dist = distortion(out.mixture, x_full, full_observed)
    prior_theta, match_theta, prior_other, match_other = layer_kls(out.layers)
    floor = free_nats * torch.tensor([d.full.mean[0].numel() for d in out.layers], dtype=dist.dtype)[:, None]
    pull = prior_theta.clamp(min=floor) + pm_weight * match_theta.clamp(min=floor)  # (K, B); no gradient below
    teach = prior_other + pm_weight * match_other
    road = road_nll(out.mixture, x_full, full_observed)
    objective = dist + road_weight * road + (kl_weight * pull.sum(dim=0) + teach.sum(dim=0)) / n_dims
    kl_prior, kl_match = prior_other.sum(dim=0) / n_dims, match_other.sum(dim=0) / n_dims
    total = dist + kl_prior + pm_weight * kl_match
    return WmLossParts(objective.mean(), total.mean(), dist.mean(), kl_prior.mean(), kl_match.mean(), road.mean())
