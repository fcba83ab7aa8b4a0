"""Training loss of the world model, METHOD.md section 12: the ELBO on x_full plus posterior matching.

    L_WM = distortion(x*_full | z) + sum_k KL(q_theta || p) / n_dims + w_pm sum_k KL(q_theta || q_phi) / n_dims

with z ~ q_theta, all on the model's reduced grid (agent/world_model.py). The distortion is the negative
log-likelihood of the factorised discretised logistic mixture, masked to the cells observed in x_full
and normalised by (observed cells x 5) (ours: x_full is itself partial); n_dims = H W 5. The
posterior-matching KL is not detached, so it pulls on q_theta too.

Ours (issue 8): during a warm-up both KLs' pull on q_theta is weighted by kl_weight < 1, while q_phi
always learns from the full posterior-matching KL (through a detached copy of q_theta for the rest).
Without it the two KLs collapse the posterior within ~100 steps: z goes unused and the decoder
settles on per-cell marginals, even on a fixed batch of four pairs. At kl_weight = 1 it is L_WM.
Pure functions on batched tensors; every term is a per-sample value, the losses their batch means.
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import torch
from torch import Tensor
from torch.nn import functional

from agent.world_model import Gaussian, LayerDists, TrainOutput
from agent.world_model_mixture import LEVELS, Mixture, conditional_means

log = logging.getLogger(__name__)

MAP_CHANNELS = 5
_EDGE = 0.999  # x below -EDGE is the lowest level, above +EDGE the highest (PixelCNN++)
_MIN_DELTA = 1e-5  # below this bin mass, use the density at the bin centre times the bin width


class WmLossParts(NamedTuple):
    """The total world-model loss and its terms (scalars, batch means, nats per dimension)."""

    total: Tensor
    distortion: Tensor
    kl_prior: Tensor
    kl_match: Tensor


def log_likelihood(mix: Mixture, x: Tensor) -> Tensor:
    """(B, N, N) log p(x) per cell, summed over the five channels, x (B, 5, N, N) on the 256 levels in [-1, 1]."""
    means = conditional_means(mix, x)  # (B, 5, K, N, N)
    inv_s = torch.exp(-mix.log_scales)
    centred = x[:, :, None] - means
    plus = inv_s * (centred + 1 / LEVELS)
    minus = inv_s * (centred - 1 / LEVELS)
    log_cdf_plus = plus - functional.softplus(plus)  # log sigmoid(plus): the lowest level's mass
    log_one_minus_cdf_minus = -functional.softplus(minus)  # the highest level's mass
    delta = torch.sigmoid(plus) - torch.sigmoid(minus)
    mid = inv_s * centred
    log_pdf_mid = mid - mix.log_scales - 2 * functional.softplus(mid) - math.log(LEVELS / 2)
    inner = torch.where(delta > _MIN_DELTA, torch.log(delta.clamp(min=1e-12)), log_pdf_mid)
    xs = x[:, :, None].expand_as(means)
    log_probs = torch.where(xs < -_EDGE, log_cdf_plus, torch.where(xs > _EDGE, log_one_minus_cdf_minus, inner))
    joint = log_probs.sum(dim=1) + functional.log_softmax(mix.logits, dim=1)  # (B, K, N, N)
    return torch.logsumexp(joint, dim=1)


def distortion(mix: Mixture, x: Tensor, observed: Tensor) -> Tensor:
    """(B,) -log p(x|z) over the cells observed in x_full, per dimension: / (observed cells x 5)."""
    nll = -(log_likelihood(mix, x) * observed).sum(dim=(1, 2))
    return nll / (observed.sum(dim=(1, 2)).clamp(min=1) * MAP_CHANNELS)


def gaussian_kl(q: Gaussian, p: Gaussian) -> Tensor:
    """(B,) KL(q || p) of diagonal Gaussians, summed over channels and cells."""
    var_ratio = torch.exp(2 * (q.log_std - p.log_std))
    mean_term = ((q.mean - p.mean) * torch.exp(-p.log_std)) ** 2
    kl = 0.5 * (var_ratio + mean_term - 1) - (q.log_std - p.log_std)
    return kl.sum(dim=(1, 2, 3))


def kl_terms(layers: list[LayerDists], n_dims: int) -> tuple[Tensor, Tensor, Tensor]:
    """(B,) sum_k KL(q_theta || p) / n_dims, (B,) sum_k KL(q_theta || q_phi) / n_dims, and the latter
    with q_theta detached (its gradient reaches q_phi only)."""
    prior = torch.stack([gaussian_kl(d.full, d.prior) for d in layers]).sum(dim=0)
    match = torch.stack([gaussian_kl(d.full, d.partial) for d in layers]).sum(dim=0)
    to_phi = torch.stack([gaussian_kl(Gaussian(*(t.detach() for t in d.full)), d.partial) for d in layers]).sum(0)
    return prior / n_dims, match / n_dims, to_phi / n_dims


def world_model_loss(
    out: TrainOutput, x_full: Tensor, full_observed: Tensor, *, pm_weight: float = 1.0, kl_weight: float = 1.0
) -> WmLossParts:
    """L_WM of METHOD.md 12, batch means; `total` is warmed up by `kl_weight` (module docstring), the parts are not.

    Args:
        out: the training pass on (x*_full, x_cond).
        x_full: (B, 5, n, n) target on the 256 levels in [-1, 1] (`agent.world_model.full_input`).
        full_observed: (B, n, n) bool, cells observed in x_full (the same function's second output).
        pm_weight: w_pm of the posterior-matching term (1 in the reference).
        kl_weight: weight of both KLs' pull on q_theta (1 = L_WM; below 1 only during the warm-up).
    """
    n_dims = x_full.shape[-1] * x_full.shape[-2] * MAP_CHANNELS
    dist = distortion(out.mixture, x_full, full_observed)
    kl_prior, kl_match, kl_to_phi = kl_terms(out.layers, n_dims)
    total = dist + kl_weight * kl_prior + pm_weight * (kl_weight * kl_match + (1 - kl_weight) * kl_to_phi)
    return WmLossParts(total.mean(), dist.mean(), kl_prior.mean(), kl_match.mean())
