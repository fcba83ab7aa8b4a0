"""The predictive world model: a small hierarchical VAE that completes partial BEV observations (docs/method.md §12).

Pure torch: the agent runs it, the learner trains it (learner/world_model/objectives.py). Two
bottom-up encoders with one architecture, q_theta on the full world x*_full (the nine BEV layers) and q_phi
on the partial observation x (nine layers + mask m); one top-down path whose stochastic layers each
have a prior head and one posterior head per encoder; a head to the discretised logistic mixture of
agent/models/world_model/mixture.py. `complete_batch` is the agent's rejection sampler.

Ours (docs/method.md §12): the model works on 1.6 m cells, n = N / scale px with scale =
1.6 m / the crop's resolution (`grid_scale`: 32 px for the 256 px crop at 0.2 m and for the fast profile's
128 px at 0.4 m). Inputs and targets are area-reduced to that grid (`reduce`), and a sample is
upsampled back and fills only the cells x did not observe (`composite`): our roads are 6-13 m wide
(4-8 cells), so the completion that matters (how roads continue) survives at 1.6 m, while the fine
detail DSLP uses in observed cells (lane markings) is kept exactly. On 0.8 m cells a training
step costs too much to learn within the learner's CPU rounds. Road enters the model as its
decision (r > 0.5 -> 1, else 0): the paper's x*_full is a completed road mask, and a Beta posterior
(0.64-0.96 on our road cells) would never reach r_hat = 1, so neither F (docs/method.md §9) nor the
rejection test could hold.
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

from agent.models.world_model.mixture import (
    CHANNELS,
    EPS,
    GROUND,
    HEAD_PARAMETERS,
    INTENSITY,
    Mixture,
    R,
    quantise,
    sample_mixture,
    split_head,
)
from core.errors import ConfigError

log = logging.getLogger(__name__)

ROAD_ONE = 254.5 / 255  # r_hat counts as 1 from here: quantised values, never float equality (docs/method.md §9)
CELL_M = 1.6  # side of the model's cells in m, whatever the crop's resolution (module docstring)
SCALES = (1, 2, 4, 8)  # reductions the model supports
MAX_TRIES = 10  # rejection sampling: up to 10 top-down passes per completion (docs/method.md §12)


@dataclass(frozen=True, slots=True)
class WorldModelArgs:
    """Architecture of the world model; it travels with every weights file (like agent.model.ModelArgs)."""

    map_channels: int = CHANNELS  # replay/schema.py LAYERS (docs/method.md §2); q_phi sees one more, the mask m
    scale: int = 8  # the model works at N / scale px of CELL_M: `grid_scale` of the crop (8 at 0.2 m/px, 4 at 0.4)
    widths: tuple[int, ...] = (32, 48, 64, 64)  # channels of level l, at N / (scale 2^l) px
    latents: tuple[int, ...] = (2, 3, 4, 3)  # stochastic layers of level l (12: docs/method.md §12 asks 8-16)
    enc_blocks: int = 1  # residual blocks per level in each bottom-up encoder
    z_channels: int = 8  # channels of every z_k
    bottleneck_ratio: float = 0.25  # inner width of the residual blocks / their width
    mixtures: int = 10  # logistic components of p(x|z)

    def __post_init__(self) -> None:
        if len(self.widths) != len(self.latents) or not self.widths:
            raise ValueError(f"widths {self.widths} and latents {self.latents} need one entry per level")
        if self.scale not in SCALES or sum(self.latents) < 1:
            raise ValueError("scale must be 1, 2, 4 or 8, and there must be at least one latent layer")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able fields, for the weights manifest."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldModelArgs:
        """Inverse of `to_dict` (JSON lists become tuples); unknown or missing keys raise TypeError."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    @property
    def multiple_px(self) -> int:
        """The grid side N must be a multiple of this (the reduction, then one halving per level but the last)."""
        return self.scale * 2 ** (len(self.widths) - 1)


def grid_scale(resolution_m: float) -> int:
    """The `scale` that reduces a crop of `resolution_m` m/px to the model's 1.6 m cells: 8 at 0.2 m, 4 at 0.4 m."""
    scale = round(CELL_M / resolution_m)
    if scale not in SCALES or abs(scale * resolution_m - CELL_M) > 1e-6:
        raise ConfigError(f"the world model works on {CELL_M} m cells, so the crop's resolution_m must be "
                          f"{CELL_M} m / 1, 2, 4 or 8 (1.6, 0.8, 0.4 or 0.2), got {resolution_m}")
    return scale


def grid_mismatch(args: WorldModelArgs, size_px: int, resolution_m: float) -> str | None:
    """Why a world model of `args` cannot complete crops of `size_px` at `resolution_m`, or None."""
    if abs(args.scale * resolution_m - CELL_M) > 1e-6:
        return (f"the world model reduces by {args.scale}, i.e. {args.scale * resolution_m:g} m cells on a "
                f"{resolution_m} m/px crop, not its {CELL_M} m: its weights were trained on another grid; train it "
                f"on this one ([learner.labels] resolution_m = {resolution_m})")
    if size_px % args.multiple_px:
        return f"the crop's {size_px} px are not a multiple of the world model's {args.multiple_px} px"
    return None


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


class TrainOutput(NamedTuple):
    """What the training pass gives the objectives."""

    mixture: Mixture  # at n x n
    layers: list[LayerDists]  # top (coarsest) first


class Bottleneck(nn.Module):
    """GELU, 1x1 -> 3x3 -> 3x3 -> 1x1 (docs/method.md §12, Reference); residual when c_in == c_out is asked for."""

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
    """A bottom-up encoder on the reduced grid: stem, residual blocks, average-pool down; activations by level."""

    def __init__(self, args: WorldModelArgs, in_channels: int) -> None:
        super().__init__()
        w = args.widths
        self.stem = nn.Conv2d(in_channels, w[0], 3, padding=1)
        self.levels = nn.ModuleList(
            nn.Sequential(*(Bottleneck(c, _mid(args, c), c, residual=True) for _ in range(args.enc_blocks)))
            for c in w
        )
        self.widen = nn.ModuleList(nn.Conv2d(w[i], w[i + 1], 1) for i in range(len(w) - 1))

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, C, n, n) -> activations of level l, (B, widths[l], n / 2^l, same)."""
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
        """Inference: z ~ q_phi at temperature 1 (docs/method.md §12, Inference 2)."""
        _, feat = self._prior(h)
        z = self._posterior(self.q_partial, h, act_partial).sample(generator)
        return self.res(h + feat + self.z_proj(z))


class TopDown(nn.Module):
    """From a learned per-channel bias at the coarsest level down to the model grid n; then the mixture head."""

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
        self.k = args.mixtures
        self.out = nn.Conv2d(w[0], w[0], 3, padding=1)
        self.head = nn.Conv2d(w[0], args.mixtures * HEAD_PARAMETERS, 1)

    def run(self, acts: list[Tensor], step: Callable[[LatentLayer, Tensor, int], Tensor]) -> Mixture:
        """Top-down over the levels, coarsest first; `step(layer, h, level)` advances one stochastic layer."""
        h = self.bias.expand(acts[-1].shape[0], -1, *acts[-1].shape[-2:])
        for level in reversed(range(len(self.res))):
            for layer in self.layers[level]:
                h = step(layer, h, level)
            h = self.res[level](h)
            if level > 0:
                h = self.narrow[level - 1](functional.interpolate(h, scale_factor=2.0, mode="nearest"))
        return split_head(self.head(functional.gelu(self.out(h))), self.k)


class WorldModelNet(nn.Module):
    """The HVAE on the reduced grid: `forward` is the training pass, `encode` + `sample` the inference path."""

    def __init__(self, args: WorldModelArgs = WorldModelArgs()) -> None:
        super().__init__()
        self.args = args
        self.enc_full = BottomUp(args, args.map_channels)  # q_theta
        self.enc_partial = BottomUp(args, args.map_channels + 1)  # q_phi, the layers + m
        self.decoder = TopDown(args)

    def _check(self, x: Tensor) -> None:
        n = 2 ** (len(self.args.widths) - 1)
        if x.shape[-1] % n or x.shape[-2] % n:
            raise ValueError(f"reduced grid {tuple(x.shape[-2:])} is not a multiple of {n} px for these "
                             f"world-model args: the crop side must be a multiple of {self.args.multiple_px} px")

    def forward(self, x_full: Tensor, x_cond: Tensor) -> TrainOutput:
        """Training: x_full (B, 9, n, n) from `full_input` and x_cond (B, 10, n, n) from `condition`."""
        self._check(x_full)
        acts_full, acts_partial = self.enc_full(x_full), self.enc_partial(x_cond)
        layers: list[LayerDists] = []

        def step(layer: LatentLayer, h: Tensor, level: int) -> Tensor:
            h, dists = layer.train_step(h, acts_full[level], acts_partial[level])
            layers.append(dists)
            return h

        return TrainOutput(self.decoder.run(acts_full, step), layers)

    def encode(self, x_cond: Tensor) -> list[Tensor]:
        """The q_phi bottom-up pass, run once per completion (docs/method.md §12, Inference: ours)."""
        self._check(x_cond)
        return self.enc_partial(x_cond)

    def sample(self, acts: list[Tensor], generator: torch.Generator | None = None) -> Tensor:
        """One top-down pass with z ~ q_phi and a draw from p(x|z): (B, 9, n, n) in [0, 1], quantised k/255."""
        mixture = self.decoder.run(acts, lambda layer, h, level: layer.sample_step(h, acts[level], generator))
        return sample_mixture(mixture, generator)


def reduce(bev: Tensor, observed: Tensor, scale: int) -> tuple[Tensor, Tensor]:
    """Area-reduce a BEV to the model grid: x (B, 9, n, n) in [-1, 1] on the 256 levels, observed share (B, n, n).

    A reduced cell is road (1) when most of its observed cells have r > 0.5, else 0, and 0.5 where
    nothing was seen; the other layers are the means over the observed cells, with eps := 0.5 where
    r <= 0.5, intensity := 0.5 where ground <= 0.5, ground 0.5 and the rest 0 where nothing was seen
    (docs/method.md §2).

    Args:
        bev: (B, 9, N, N) in [0, 1], N = n * scale.
        observed: (B, N, N) bool m, from the counts.
    """
    m = observed[:, None].to(bev.dtype)
    share = functional.avg_pool2d(m, scale)
    road = (bev[:, R : R + 1] > 0.5).to(bev.dtype)
    mean = functional.avg_pool2d(torch.cat([road, bev[:, 1:]], dim=1) * m, scale) / share.clamp(min=1e-6)
    seen = share > 0
    half = torch.full_like(share, 0.5)
    x = torch.where(seen, mean, torch.zeros_like(mean))
    x[:, R : R + 1] = torch.where(seen, (mean[:, R : R + 1] > 0.5).to(bev.dtype), half)
    x[:, GROUND : GROUND + 1] = torch.where(seen, mean[:, GROUND : GROUND + 1], half)
    x[:, EPS : EPS + 1] = torch.where(x[:, R : R + 1] > 0.5, mean[:, EPS : EPS + 1], half)
    x[:, INTENSITY : INTENSITY + 1] = torch.where(x[:, GROUND : GROUND + 1] > 0.5, mean[:, INTENSITY : INTENSITY + 1],
                                                  half)
    return quantise(x * 2 - 1), share[:, 0]


def full_input(bev_full: Tensor, full_observed: Tensor, scale: int) -> tuple[Tensor, Tensor]:
    """x*_full on the model grid (q_theta's input and the distortion target, (B, 9, n, n)) and its
    observed cells (B, n, n) bool: those with at least half their area seen."""
    x, share = reduce(bev_full, full_observed, scale)
    return x, share >= 0.5


def dilate3(cells: Tensor) -> Tensor:
    """(B, N, N) bool -> the same dilated by a 3 x 3 square."""
    return functional.max_pool2d(cells[:, None].float(), 3, stride=1, padding=1)[:, 0] > 0


def condition(bev: Tensor, observed: Tensor, traj: Tensor, scale: int) -> Tensor:
    """q_phi's input (B, 10, n, n): the reduced maps with r := 1 where the trajectory cells dilated 3 x 3
    fall, then the observed share as m (docs/method.md §12, Inference 1).

    Args:
        bev: (B, 9, N, N) present BEV in [0, 1].
        observed: (B, N, N) bool m, from the counts (docs/method.md §2).
        traj: (B, N, N) bool cells of the trajectories observed up to t_s (undilated).
    """
    x, share = reduce(bev, observed, scale)
    painted = functional.max_pool2d(dilate3(traj)[:, None].to(x.dtype), scale)[:, 0] > 0
    road = torch.where(painted, torch.ones_like(share), x[:, R])
    return torch.cat([road[:, None], x[:, 1:], share[:, None]], dim=1)


def composite(sample: Tensor, bev: Tensor, observed: Tensor, traj: Tensor) -> Tensor:
    """x_hat (B, 9, N, N) in [0, 1]: the observation where x saw the cell (road as its decision, the
    dilated trajectory cells as road), the upsampled sample (B, 9, n, n) elsewhere (module docstring)."""
    up = functional.interpolate(sample, size=bev.shape[-2:], mode="nearest")
    road = ((bev[:, R] > 0.5) | dilate3(traj)).to(bev.dtype)
    seen = torch.cat([road[:, None], bev[:, 1:]], dim=1)
    return torch.where(observed[:, None], seen, up)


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
    tries: int = MAX_TRIES,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Rejection-sample completions x_hat for a batch (docs/method.md §12, Inference).

    Encodes once, then repeats the top-down pass for the samples not yet accepted, up to `tries`
    times; a sample is accepted when r_hat = 1 on every trajectory cell, otherwise it keeps its best try.
    Inputs as in `condition`. Returns x_hat (B, 9, N, N) in [0, 1] (`composite`), coverage (B,) and
    tries used (B,) int.
    """
    if tries < 1:
        raise ValueError(f"tries must be >= 1, got {tries}")
    acts = model.encode(condition(bev, observed, traj, model.args.scale))
    best = torch.zeros_like(bev)
    best_cov = torch.full((len(bev),), -1.0)
    used = torch.zeros(len(bev), dtype=torch.int64)
    todo = torch.arange(len(bev))
    for _ in range(tries):
        x_hat = composite(model.sample([a[todo] for a in acts], generator), bev[todo], observed[todo], traj[todo])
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

    bev: np.ndarray  # (9, N, N) float32 in [0, 1], sample frame; quantised k/255 where x saw nothing
    coverage: float  # share of trajectory cells with r_hat = 1; 1.0 = accepted
    tries: int  # top-down passes it took


def complete(
    model: WorldModelNet,
    bev: np.ndarray,
    observed: np.ndarray,
    traj: np.ndarray,
    *,
    tries: int = MAX_TRIES,
    generator: torch.Generator | None = None,
) -> Completion:
    """Complete one present crop: bev (9, N, N) in [0, 1], observed and traj (N, N) bool; see `complete_batch`."""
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
