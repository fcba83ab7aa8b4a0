"""The predictive world model: a small hierarchical VAE that completes partial BEV observations (METHOD.md 12).

Pure torch: the agent runs it, the learner trains it (learner/world_model_objectives.py). Two
bottom-up encoders with one architecture, q_theta on the full world x*_full (5 channels) and q_phi
on the partial observation x (5 channels + mask m); one top-down path whose stochastic layers each
have a prior head and one posterior head per encoder; a decoder to a discretised logistic mixture
factorised as p(r) p(eps|r) p(B|r) p(G|B,r) p(R|G,B,r). `complete` is the agent's rejection sampler.

Ours (METHOD.md 12, budget): the hierarchy runs at N / stem_stride px, so there are no latents and no
bias map at full resolution; only the mixture head works at N x N.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional

from agent.model import network_input

log = logging.getLogger(__name__)

ROAD_ONE = 254.5 / 255  # r_hat counts as 1 from here: quantised values, never float equality (METHOD.md 9)
LEVELS = 255  # the mixture is discretised to 256 levels over [-1, 1] (METHOD.md 12)
# mean coefficients of the factorised output, in chain order: eps|r, B|r, G|r, G|B, R|r, R|B, R|G
N_COEFFS = 7
MIN_LOG_SCALE = -7.0
R, EPS, RED, GREEN, BLUE = range(5)  # channel order of the BEV (METHOD.md 2)


@dataclass(frozen=True, slots=True)
class WorldModelArgs:
    """Architecture of the world model; it travels with every weights file (like agent.model.ModelArgs)."""

    map_channels: int = 5  # r, eps, R, G, B (METHOD.md 2); q_phi sees one more, the mask m
    stem_stride: int = 2  # the hierarchy runs at N / stem_stride px (128 at 256)
    widths: tuple[int, ...] = (32, 48, 64, 64, 64, 64)  # channels of level l, at N / (stem_stride 2^l) px
    latents: tuple[int, ...] = (0, 2, 3, 3, 2, 2)  # stochastic layers of level l (12: METHOD.md 12 asks 8-16)
    enc_blocks: int = 1  # residual blocks per level in each bottom-up encoder
    z_channels: int = 8  # channels of every z_k
    bottleneck_ratio: float = 0.25  # inner width of the residual blocks / their width
    mixtures: int = 10  # logistic components of p(x|z)
    out_features: int = 16  # channels of the full-resolution layer before the mixture head

    def __post_init__(self) -> None:
        if len(self.widths) != len(self.latents) or not self.widths:
            raise ValueError(f"widths {self.widths} and latents {self.latents} need one entry per level")
        if self.stem_stride not in (1, 2, 4) or sum(self.latents) < 1:
            raise ValueError("stem_stride must be 1, 2 or 4, and there must be at least one latent layer")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields, for the weights manifest."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldModelArgs:
        """Inverse of `to_dict` (JSON lists become tuples); unknown or missing keys raise TypeError."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    @property
    def multiple_px(self) -> int:
        """The grid side must be a multiple of this (the stem, then one halving per level but the last)."""
        return self.stem_stride * 2 ** (len(self.widths) - 1)


class Gaussian(NamedTuple):
    """A diagonal Gaussian over one z_k: (B, z_channels, h, w) each."""

    mean: Tensor
    log_std: Tensor

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        """A reparameterised draw."""
        noise = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        return self.mean + self.log_std.exp() * noise


class LayerDists(NamedTuple):
    """The three distributions of one stochastic layer during training."""

    prior: Gaussian  # p(z_k | z_>k)
    full: Gaussian  # q_theta(z_k | z_>k, x*_full)
    partial: Gaussian  # q_phi(z_k | z_>k, x, m)


class Mixture(NamedTuple):
    """Per-cell parameters of the discretised logistic mixture, K components, at N x N."""

    logits: Tensor  # (B, K, N, N) mixture weights, shared by the five channels
    means: Tensor  # (B, 5, K, N, N) unconditioned means mu_c in [-1, 1] space
    log_scales: Tensor  # (B, 5, K, N, N)
    coeffs: Tensor  # (B, 7, K, N, N) raw; tanh maps them to (-1, 1), N_COEFFS order


class TrainOutput(NamedTuple):
    """What the training pass gives the objectives."""

    mixture: Mixture
    layers: list[LayerDists]  # top (coarsest) first


class Bottleneck(nn.Module):
    """GELU, 1x1 -> 3x3 -> 3x3 -> 1x1 (METHOD.md 12, Blocks); residual when c_in == c_out is asked for."""

    def __init__(self, c_in: int, c_mid: int, c_out: int, *, residual: bool, out_scale: float = 1.0) -> None:
        super().__init__()
        self.residual = residual
        self.c1 = nn.Conv2d(c_in, c_mid, 1)
        self.c2 = nn.Conv2d(c_mid, c_mid, 3, padding=1)
        self.c3 = nn.Conv2d(c_mid, c_mid, 3, padding=1)
        self.c4 = nn.Conv2d(c_mid, c_out, 1)
        with torch.no_grad():
            self.c4.weight.mul_(out_scale)  # VDVAE scales residual branches by 1/sqrt(depth)

    def forward(self, x: Tensor) -> Tensor:
        """(B, c_in, h, w) -> (B, c_out, h, w)."""
        y = self.c4(functional.gelu(self.c3(functional.gelu(self.c2(functional.gelu(self.c1(functional.gelu(x))))))))
        return x + y if self.residual else y


def _mid(args: WorldModelArgs, width: int) -> int:
    return max(4, int(width * args.bottleneck_ratio))


class BottomUp(nn.Module):
    """A bottom-up encoder: stem to N / stem_stride, residual blocks, average-pool down; activations by level."""

    def __init__(self, args: WorldModelArgs, in_channels: int) -> None:
        super().__init__()
        w = args.widths
        self.stem = nn.Conv2d(in_channels, w[0], 3, stride=args.stem_stride, padding=1)
        self.levels = nn.ModuleList(
            nn.Sequential(*(Bottleneck(c, _mid(args, c), c, residual=True) for _ in range(args.enc_blocks)))
            for c in w
        )
        self.widen = nn.ModuleList(nn.Conv2d(w[i], w[i + 1], 1) for i in range(len(w) - 1))

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, C, N, N) -> activations of level l, (B, widths[l], N / (stem_stride 2^l), same)."""
        h = self.stem(x)
        acts = []
        for level, block in enumerate(self.levels):
            h = block(h)
            acts.append(h)
            if level < len(self.widen):
                h = self.widen[level](functional.avg_pool2d(h, 2))
        return acts


class LatentLayer(nn.Module):
    """One stochastic layer: a prior head, a posterior head per encoder, the z projection and a residual block."""

    def __init__(self, args: WorldModelArgs, width: int, scale: float) -> None:
        super().__init__()
        mid, zc = _mid(args, width), args.z_channels
        self.zc = zc
        self.prior = Bottleneck(width, mid, 2 * zc + width, residual=False)
        self.q_full = Bottleneck(2 * width, mid, 2 * zc, residual=False)
        self.q_partial = Bottleneck(2 * width, mid, 2 * zc, residual=False)
        self.z_proj = nn.Conv2d(zc, width, 1)
        with torch.no_grad():
            self.z_proj.weight.mul_(scale)
        self.res = Bottleneck(width, mid, width, residual=True, out_scale=scale)

    def _prior(self, h: Tensor) -> tuple[Gaussian, Tensor]:
        out = self.prior(h)
        return Gaussian(out[:, : self.zc], out[:, self.zc : 2 * self.zc]), out[:, 2 * self.zc :]

    @staticmethod
    def _posterior(head: Bottleneck, h: Tensor, act: Tensor) -> Gaussian:
        mean, log_std = head(torch.cat([h, act], dim=1)).chunk(2, dim=1)
        return Gaussian(mean, log_std)

    def train_step(self, h: Tensor, act_full: Tensor, act_partial: Tensor) -> tuple[Tensor, LayerDists]:
        """Training: z ~ q_theta; returns the next state and the three distributions."""
        prior, feat = self._prior(h)
        full = self._posterior(self.q_full, h, act_full)
        partial = self._posterior(self.q_partial, h, act_partial)
        h = self.res(h + feat + self.z_proj(full.sample()))
        return h, LayerDists(prior, full, partial)

    def sample_step(self, h: Tensor, act_partial: Tensor, generator: torch.Generator | None) -> Tensor:
        """Inference: z ~ q_phi at temperature 1 (METHOD.md 12, Inference 2)."""
        _, feat = self._prior(h)
        z = self._posterior(self.q_partial, h, act_partial).sample(generator)
        return self.res(h + feat + self.z_proj(z))


class TopDown(nn.Module):
    """From a learned per-channel bias at the coarsest level up to N / stem_stride; then the mixture head."""

    def __init__(self, args: WorldModelArgs) -> None:
        super().__init__()
        w = args.widths
        scale = 1.0 / math.sqrt(sum(args.latents) + len(w))
        self.bias = nn.Parameter(torch.zeros(1, w[-1], 1, 1))  # per channel, so any N works
        self.layers = nn.ModuleList(
            nn.ModuleList(LatentLayer(args, w[lv], scale) for _ in range(args.latents[lv])) for lv in range(len(w))
        )
        self.res = nn.ModuleList(Bottleneck(c, _mid(args, c), c, residual=True, out_scale=scale) for c in w)
        self.narrow = nn.ModuleList(nn.Conv2d(w[i + 1], w[i], 1) for i in range(len(w) - 1))
        self.stem_stride = args.stem_stride
        self.k = args.mixtures
        self.out = nn.Conv2d(w[0], args.out_features, 3, padding=1)
        self.head = nn.Conv2d(args.out_features, args.mixtures * (1 + 5 + 5 + N_COEFFS), 1)

    def run(self, acts: list[Tensor], step: Callable[[LatentLayer, Tensor, int], Tensor]) -> Mixture:
        """Top-down over the levels, coarsest first; `step(layer, h, level)` advances one stochastic layer."""
        h = self.bias.expand(acts[-1].shape[0], -1, *acts[-1].shape[-2:])
        for level in reversed(range(len(self.res))):
            for layer in self.layers[level]:
                h = step(layer, h, level)
            h = self.res[level](h)
            if level > 0:
                h = self.narrow[level - 1](functional.interpolate(h, scale_factor=2.0, mode="nearest"))
        return self.mixture(h)

    def mixture(self, h: Tensor) -> Mixture:
        """(B, widths[0], n, n) -> mixture parameters at N = n * stem_stride."""
        h = functional.gelu(self.out(h))  # the 3 x 3 runs at n x n, only the 1 x 1 head at N x N
        if self.stem_stride > 1:
            h = functional.interpolate(h, scale_factor=float(self.stem_stride), mode="bilinear", align_corners=False)
        out = self.head(h)
        b, _, n, m = out.shape
        out = out.view(b, 1 + 5 + 5 + N_COEFFS, self.k, n, m)  # parameter-major: each block is contiguous
        # log-scales are floored at -7, as in PixelCNN++ and VDVAE: a point mass would blow up the gradients
        return Mixture(out[:, 0], out[:, 1:6], out[:, 6:11].clamp(min=MIN_LOG_SCALE), out[:, 11:])


class WorldModelNet(nn.Module):
    """The HVAE: `forward` is the training pass, `encode` + `sample` the inference path."""

    def __init__(self, args: WorldModelArgs = WorldModelArgs()) -> None:
        super().__init__()
        self.args = args
        self.enc_full = BottomUp(args, args.map_channels)  # q_theta
        self.enc_partial = BottomUp(args, args.map_channels + 1)  # q_phi, 5 + m
        self.decoder = TopDown(args)

    def _check(self, x: Tensor) -> None:
        n = self.args.multiple_px
        if x.shape[-1] % n or x.shape[-2] % n:
            raise ValueError(f"grid {tuple(x.shape[-2:])} is not a multiple of {n} px for these world-model args")

    def forward(self, x_full: Tensor, x_cond: Tensor) -> TrainOutput:
        """Training: x_full (B, 5, N, N) and x_cond (B, 6, N, N), both from `full_input` / `condition`."""
        self._check(x_full)
        acts_full, acts_partial = self.enc_full(x_full), self.enc_partial(x_cond)
        layers: list[LayerDists] = []

        def step(layer: LatentLayer, h: Tensor, level: int) -> Tensor:
            h, dists = layer.train_step(h, acts_full[level], acts_partial[level])
            layers.append(dists)
            return h

        return TrainOutput(self.decoder.run(acts_full, step), layers)

    def encode(self, x_cond: Tensor) -> list[Tensor]:
        """The q_phi bottom-up pass, run once per completion (METHOD.md 12, Inference: ours)."""
        self._check(x_cond)
        return self.enc_partial(x_cond)

    def sample(self, acts: list[Tensor], generator: torch.Generator | None = None) -> Tensor:
        """One top-down pass with z ~ q_phi and a draw from p(x|z): (B, 5, N, N) in [0, 1], quantised k/255."""
        mixture = self.decoder.run(acts, lambda layer, h, level: layer.sample_step(h, acts[level], generator))
        return sample_mixture(mixture, generator)


def conditional_means(mix: Mixture, x: Tensor) -> Tensor:
    """(B, 5, K, N, N) means of each channel given the earlier channels of x (B, 5, N, N) in [-1, 1].

    Chain order r -> eps|r, B|r -> G|B,r -> R|G,B,r (METHOD.md 12, ours: the paper's order).
    """
    mu, c = mix.means, torch.tanh(mix.coeffs)
    r, red, green, blue = (x[:, i : i + 1] for i in (R, RED, GREEN, BLUE))
    eps_m = mu[:, EPS] + c[:, 0] * r
    blue_m = mu[:, BLUE] + c[:, 1] * r
    green_m = mu[:, GREEN] + c[:, 2] * r + c[:, 3] * blue
    red_m = mu[:, RED] + c[:, 4] * r + c[:, 5] * blue + c[:, 6] * green
    return torch.stack([mu[:, R], eps_m, red_m, green_m, blue_m], dim=1)


def sample_mixture(mix: Mixture, generator: torch.Generator | None = None) -> Tensor:
    """Draw x ~ p(x|z) channel by channel in chain order; (B, 5, N, N) in [0, 1], quantised to k/255."""
    comp = _gumbel_argmax(mix.logits, generator)[:, None, None]  # (B, 1, 1, N, N)

    def pick(t: Tensor) -> Tensor:  # (B, C, K, N, N) -> (B, C, N, N) at the drawn component
        return t.gather(2, comp.expand(-1, t.shape[1], -1, -1, -1))[:, :, 0]

    means, scales, coeffs = pick(mix.means), pick(mix.log_scales).exp(), torch.tanh(pick(mix.coeffs))
    noise = torch.rand(means.shape, generator=generator).clamp(1e-5, 1 - 1e-5)
    noise = scales * (torch.log(noise) - torch.log1p(-noise))  # logistic

    def draw(mean: Tensor, ch: int) -> Tensor:
        return quantise(mean + noise[:, ch])

    r = draw(means[:, R], R)
    eps = draw(means[:, EPS] + coeffs[:, 0] * r, EPS)
    blue = draw(means[:, BLUE] + coeffs[:, 1] * r, BLUE)
    green = draw(means[:, GREEN] + coeffs[:, 2] * r + coeffs[:, 3] * blue, GREEN)
    red = draw(means[:, RED] + coeffs[:, 4] * r + coeffs[:, 5] * blue + coeffs[:, 6] * green, RED)
    return (torch.stack([r, eps, red, green, blue], dim=1) + 1) / 2


def _gumbel_argmax(logits: Tensor, generator: torch.Generator | None) -> Tensor:
    """(B, K, N, N) logits -> (B, N, N) int64 component draws; a running max over K (argmax over dim 1 is slow)."""
    u = torch.rand(logits.shape, generator=generator).clamp(1e-5, 1 - 1e-5)
    scores = logits - torch.log(-torch.log(u))
    best, comp = scores[:, 0], torch.zeros(scores[:, 0].shape, dtype=torch.int64)
    for k in range(1, scores.shape[1]):
        better = scores[:, k] > best
        best = torch.where(better, scores[:, k], best)
        comp = torch.where(better, k, comp)
    return comp


def quantise(x: Tensor) -> Tensor:
    """Values in [-1, 1] space -> the nearest of the 256 levels 2k/255 - 1 (clamped to [-1, 1])."""
    return torch.round((x.clamp(-1, 1) + 1) * (LEVELS / 2)) * (2 / LEVELS) - 1


def full_input(bev_full: Tensor) -> Tensor:
    """x*_full (B, 5, N, N) in [0, 1] -> q_theta's input and the distortion target: eps := 0.5 where
    r <= 0.5, in [-1, 1], quantised to the 256 levels (METHOD.md 2, 12)."""
    return quantise(network_input(bev_full))


def dilate3(cells: Tensor) -> Tensor:
    """(B, N, N) bool -> the same dilated by a 3 x 3 square."""
    return functional.max_pool2d(cells[:, None].float(), 3, stride=1, padding=1)[:, 0] > 0


def condition(bev: Tensor, observed: Tensor, traj: Tensor) -> Tensor:
    """q_phi's input (B, 6, N, N): eps := 0.5 where r <= 0.5, m, then r := 1 on the trajectory cells
    dilated 3 x 3, the maps in [-1, 1] (METHOD.md 12, Inference 1).

    Args:
        bev: (B, 5, N, N) present BEV in [0, 1].
        observed: (B, N, N) bool m, from the counts (METHOD.md 2).
        traj: (B, N, N) bool cells of the trajectories observed up to t_s (undilated).
    """
    x = network_input(bev)
    road = torch.where(dilate3(traj), torch.ones_like(x[:, R]), x[:, R])
    return torch.cat([road[:, None], x[:, 1:], observed[:, None].to(x.dtype)], dim=1)


def coverage(bev_hat: Tensor, traj: Tensor) -> Tensor:
    """(B,) share of trajectory cells where r_hat = 1; 1 where a sample has none."""
    hit = ((bev_hat[:, R] >= ROAD_ONE) & traj).sum(dim=(1, 2)).float()
    total = traj.sum(dim=(1, 2)).float()
    return torch.where(total > 0, hit / total.clamp(min=1), torch.ones_like(total))


@torch.inference_mode()
def complete_batch(
    model: WorldModelNet,
    bev: Tensor,
    observed: Tensor,
    traj: Tensor,
    *,
    tries: int = 10,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Rejection-sample completions x_hat for a batch (METHOD.md 12, Inference).

    Encodes once, then repeats the top-down pass for the samples not yet accepted, up to `tries`
    times; a sample is accepted when r_hat = 1 on every trajectory cell, otherwise it keeps its best try.
    Returns x_hat (B, 5, N, N) in [0, 1] quantised k/255, coverage (B,) and tries used (B,) int.
    """
    if tries < 1:
        raise ValueError(f"tries must be >= 1, got {tries}")
    acts = model.encode(condition(bev, observed, traj))
    best = torch.zeros_like(bev)
    best_cov = torch.full((len(bev),), -1.0)
    used = torch.zeros(len(bev), dtype=torch.int64)
    todo = torch.arange(len(bev))
    for _ in range(tries):
        x_hat = model.sample([a[todo] for a in acts], generator)
        cov = coverage(x_hat, traj[todo])
        better = cov > best_cov[todo]
        best[todo[better]], best_cov[todo[better]] = x_hat[better], cov[better]
        used[todo] += 1
        todo = todo[best_cov[todo] < 1.0]
        if len(todo) == 0:
            break
    return best, best_cov, used


@dataclass(frozen=True, slots=True)
class Completion:
    """One completed world x_hat, the DSLP input when the world model is on."""

    bev: np.ndarray  # (5, N, N) float32 in [0, 1], quantised to k/255, sample frame
    coverage: float  # share of trajectory cells with r_hat = 1; 1.0 = accepted
    tries: int  # top-down passes it took


def complete(
    model: WorldModelNet,
    bev: np.ndarray,
    observed: np.ndarray,
    traj: np.ndarray,
    *,
    tries: int = 10,
    generator: torch.Generator | None = None,
) -> Completion:
    """Complete one present crop: bev (5, N, N) in [0, 1], observed and traj (N, N) bool; see `complete_batch`."""
    x_hat, cov, used = complete_batch(
        model,
        torch.from_numpy(np.asarray(bev, dtype=np.float32))[None],
        torch.from_numpy(np.asarray(observed, dtype=bool))[None],
        torch.from_numpy(np.asarray(traj, dtype=bool))[None],
        tries=tries,
        generator=generator,
    )
    return Completion(bev=x_hat[0].numpy(), coverage=float(cov[0]), tries=int(used[0]))


def count_parameters(model: nn.Module, inference_only: bool = False) -> int:
    """Parameters; `inference_only` leaves out q_theta and the q_theta heads, which inference never runs."""
    skip = ("enc_full.", ".q_full.") if inference_only else ()
    return sum(p.numel() for name, p in model.named_parameters() if not any(s in name for s in skip))
