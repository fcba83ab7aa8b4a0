"""The world model's output p(x|z): a discretised logistic mixture, p(r) p(eps|r) p(B|r) p(G|B,r) p(R|G,B,r)
p(ground|r) p(intensity|ground) p(height|ground) p(density|ground).

docs/method.md §12 (decoder output; ours: the paper's chain order for the camera's layers, the lidar's after
them, each conditioned on the ground share as eps is on the road). Pure torch, per cell; the net
(agent/models/world_model/net.py) predicts the parameters, the learner scores them (learner/world_model/objectives.py)
and the sampler draws from them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from replay.schema import LAYERS

log = logging.getLogger(__name__)

LEVELS = 255  # the mixture is discretised to 256 levels 2k/255 - 1 over [-1, 1] (docs/method.md §12)
CHANNELS = len(LAYERS)  # modelled per cell, in LAYERS order
# mean coefficients of the factorised output, in chain order: eps|r, B|r, G|r, G|B, R|r, R|B, R|G, then
# ground|r, intensity|ground, height|ground, density|ground
N_COEFFS = 11
MIN_LOG_SCALE = -7.0  # log-scales are floored here, as in PixelCNN++ and VDVAE: a point mass blows up the gradients
# Ours: road is binary on the model grid (its decision, agent/models/world_model/net.py), and a binary channel has a
# flat optimum at an infinite scale (both edge bins hold 1/2 whatever the mean) where training parked the road at
# NLL log 2 with no gradient; capped at scale 1 the road must be carried by the means, i.e. by z.
MAX_ROAD_LOG_SCALE = 0.0
R, EPS, RED, GREEN, BLUE, GROUND, INTENSITY, HEIGHT, DENSITY = range(CHANNELS)  # LAYERS order (docs/method.md §2)


class Mixture(NamedTuple):
    """Per-cell parameters of the discretised logistic mixture, K components, at the model's n x n."""

    logits: Tensor  # (B, K, n, n) mixture weights, shared by the channels
    means: Tensor  # (B, 9, K, n, n) unconditioned means mu_c in [-1, 1] space
    log_scales: Tensor  # (B, 9, K, n, n), >= MIN_LOG_SCALE
    coeffs: Tensor  # (B, 11, K, n, n) raw; tanh maps them to (-1, 1), N_COEFFS order


HEAD_PARAMETERS = 1 + CHANNELS + CHANNELS + N_COEFFS  # per component: weight, means, log-scales, coefficients


def split_head(out: Tensor, k: int) -> Mixture:
    """The head's (B, K HEAD_PARAMETERS, n, n) output, parameter-major, as a Mixture."""
    b, _, n, m = out.shape
    out = out.view(b, HEAD_PARAMETERS, k, n, m)  # each parameter block is contiguous
    log_scales = out[:, 1 + CHANNELS : 1 + 2 * CHANNELS].clamp(min=MIN_LOG_SCALE)
    log_scales = torch.cat([log_scales[:, :1].clamp(max=MAX_ROAD_LOG_SCALE), log_scales[:, 1:]], dim=1)
    return Mixture(out[:, 0], out[:, 1 : 1 + CHANNELS], log_scales, out[:, 1 + 2 * CHANNELS :])


def _chain(mu: Tensor, c: Tensor, value: Callable[[int, Tensor], Tensor]) -> Tensor:
    """(B, 9, ...) conditional means in chain order; `value(ch, mean)` is channel ch's value given its mean
    (x's own for the likelihood, a draw for sampling), which the later channels condition on."""
    means: dict[int, Tensor] = {}

    def at(ch: int, mean: Tensor) -> Tensor:
        means[ch] = mean
        return value(ch, mean)

    r = at(R, mu[:, R])
    at(EPS, mu[:, EPS] + c[:, 0] * r)
    blue = at(BLUE, mu[:, BLUE] + c[:, 1] * r)
    green = at(GREEN, mu[:, GREEN] + c[:, 2] * r + c[:, 3] * blue)
    at(RED, mu[:, RED] + c[:, 4] * r + c[:, 5] * blue + c[:, 6] * green)
    ground = at(GROUND, mu[:, GROUND] + c[:, 7] * r)
    for k, ch in enumerate((INTENSITY, HEIGHT, DENSITY)):
        at(ch, mu[:, ch] + c[:, 8 + k] * ground)
    return torch.stack([means[ch] for ch in range(CHANNELS)], dim=1)


def conditional_means(mix: Mixture, x: Tensor) -> Tensor:
    """(B, 9, K, n, n) means of each channel given the earlier channels of x (B, 9, n, n) in [-1, 1].

    Chain order r -> eps|r, B|r -> G|B,r -> R|G,B,r (docs/method.md §12, ours: the paper's order), then
    ground|r -> intensity, height, density|ground.
    """
    return _chain(mix.means, torch.tanh(mix.coeffs), lambda ch, _mean: x[:, ch : ch + 1])


def sample_mixture(mix: Mixture, generator: torch.Generator | None = None) -> Tensor:
    """Draw x ~ p(x|z) channel by channel in chain order; (B, 9, n, n) in [0, 1], quantised to k/255."""
    comp = _gumbel_argmax(mix.logits, generator)[:, None, None]  # (B, 1, 1, n, n)

    def pick(t: Tensor) -> Tensor:  # (B, C, K, n, n) -> (B, C, n, n) at the drawn component
        return t.gather(2, comp.expand(-1, t.shape[1], -1, -1, -1))[:, :, 0]

    means, scales, coeffs = pick(mix.means), pick(mix.log_scales).exp(), torch.tanh(pick(mix.coeffs))
    noise = torch.rand(means.shape, generator=generator).clamp(1e-5, 1 - 1e-5)
    noise = scales * (torch.log(noise) - torch.log1p(-noise))  # logistic

    drawn: dict[int, Tensor] = {}

    def draw(ch: int, mean: Tensor) -> Tensor:
        drawn[ch] = quantise(mean + noise[:, ch])
        return drawn[ch]

    _chain(means, coeffs, draw)
    return (torch.stack([drawn[ch] for ch in range(CHANNELS)], dim=1) + 1) / 2


def road_probability(mix: Mixture) -> Tensor:
    """(B, n, n) P(r_hat = 1) per cell: the mixture's mass above 0 in [-1, 1] space, which `quantise` rounds to
    level 128 or higher, i.e. r > 0.5 on [0, 1]; a logistic's mass above 0 is sigmoid(mean / scale)."""
    above = torch.sigmoid(mix.means[:, R] / mix.log_scales[:, R].exp())  # (B, K, n, n)
    return (torch.softmax(mix.logits, dim=1) * above).sum(dim=1)


def _gumbel_argmax(logits: Tensor, generator: torch.Generator | None) -> Tensor:
    """(B, K, n, n) logits -> (B, n, n) int64 component draws (the Gumbel-max trick)."""
    u = torch.rand(logits.shape, generator=generator).clamp(1e-5, 1 - 1e-5)
    return (logits - torch.log(-torch.log(u))).argmax(dim=1)


def quantise(x: Tensor) -> Tensor:
    """Values in [-1, 1] space -> the nearest of the 256 levels 2k/255 - 1 (clamped to [-1, 1])."""
    return torch.round((x.clamp(-1, 1) + 1) * (LEVELS / 2)) * (2 / LEVELS) - 1
