"""The DSLP network: a U-Net with one encoder and two decoders (SLP and DP heads), docs/method.md §5.

Pure torch. `ModelArgs` is the small frozen record that rebuilds the architecture; it travels with
every weights file, so a reader builds the network before it loads the state dict (strictly).
"""

from __future__ import annotations

import logging
import re
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional

from agent.lanes.raster import DIRECTION_BINS
from replay.schema import LAYERS

log = logging.getLogger(__name__)

_BLOCK = re.compile(r"^(\d+)x(\d+)$")
ROAD, EPS, GROUND, INTENSITY = (LAYERS.index(k) for k in ("r", "eps", "ground", "intensity"))


@dataclass(frozen=True, slots=True)
class ModelArgs:
    """Architecture of the DSLP U-Net; the defaults are the reference configuration on our nine input layers
    (1,379,797 params; the paper's five give 1,379,221)."""

    in_channels: int = len(LAYERS)  # docs/method.md §2
    inputs: tuple[str, ...] = LAYERS  # the BEV layers in input order: weights read only the layers they learnt
    encoder: str = "1x16,1x16,1x32,1x32,1x64,1x64,1x128,1x256"  # "LxF" per resolution block
    decoder: str = "1x64,1x64,1x32,1x32,1x16,1x16,1x8,1x8"  # same for each of the two decoders
    features: int = 32  # channels of the decoder output the heads see
    bins: int = DIRECTION_BINS  # M direction bins of the DP head
    negative_slope: float = 0.01  # LeakyReLU
    # the grid the net was trained on: inference must crop the same (docs/method.md §1; the fast profile is 128, 0.4)
    grid_px: int = 256
    resolution_m: float = 0.2

    def __post_init__(self) -> None:
        if self.in_channels != len(self.inputs):
            raise ValueError(f"in_channels {self.in_channels} but {len(self.inputs)} input layers {self.inputs}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON fields (lists, not tuples), for the weights manifest."""
        return asdict(self) | {"inputs": list(self.inputs)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelArgs:
        """Inverse of `to_dict`; unknown keys raise TypeError."""
        return cls(**{k: tuple(v) if k == "inputs" else v for k, v in data.items()})

    @property
    def multiple_px(self) -> int:
        """The grid side must be a multiple of this (one halving per encoder block but the last)."""
        return 2 ** (len(parse_blocks(self.encoder)) - 1)


class DslpOutput(NamedTuple):
    """Logits of both heads; the losses apply log-sigmoid and log-softmax (docs/method.md §5)."""

    slp: Tensor  # (B, 1, H, W) logit of the soft lane probability
    dp: Tensor  # (B, M, H, W) logits over direction bins


def parse_blocks(spec: str) -> list[tuple[int, int]]:
    """"1x16,2x32" -> [(1, 16), (2, 32)]: (conv layers, filters) per resolution block."""
    blocks = []
    for part in spec.split(","):
        m = _BLOCK.match(part.strip())
        if m is None or int(m.group(1)) < 1 or int(m.group(2)) < 1:
            raise ValueError(f"bad block '{part}' in '{spec}': write LxF, e.g. 1x16")
        blocks.append((int(m.group(1)), int(m.group(2))))
    return blocks


def conv_unit(c_in: int, c_out: int, slope: float, stride: int = 1) -> nn.Sequential:
    """Conv 3x3 (no bias) -> BatchNorm -> LeakyReLU, the one building block (docs/method.md §5)."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(slope),
    )


def _stack(c_in: int, layers: int, c_out: int, slope: float) -> nn.Sequential:
    return nn.Sequential(*(conv_unit(c_in if i == 0 else c_out, c_out, slope) for i in range(layers)))


class Encoder(nn.Module):
    """Conv blocks with a stride-2 conv unit after every block but the last; returns the skips by level."""

    def __init__(self, args: ModelArgs) -> None:
        super().__init__()
        blocks = parse_blocks(args.encoder)
        self.blocks = nn.ModuleList()
        self.downs = nn.ModuleList()
        c_in = args.in_channels
        for level, (layers, c_out) in enumerate(blocks):
            self.blocks.append(_stack(c_in, layers, c_out, args.negative_slope))
            if level < len(blocks) - 1:
                self.downs.append(conv_unit(c_out, c_out, args.negative_slope, stride=2))
            c_in = c_out
        self.channels = [c for _, c in blocks]

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, C, N, N) -> features per level, level l at N / 2^l; the last is the bottleneck."""
        feats = []
        for level, block in enumerate(self.blocks):
            x = block(x)
            feats.append(x)
            if level < len(self.downs):
                x = self.downs[level](x)
        return feats


class Decoder(nn.Module):
    """Block 0 on the bottleneck, then per level: bilinear x2, concat [up, skip], conv; 3x3 + sigmoid out."""

    def __init__(self, args: ModelArgs, enc_channels: list[int]) -> None:
        super().__init__()
        blocks = parse_blocks(args.decoder)
        if len(blocks) != len(enc_channels):
            n_enc, n_dec = len(enc_channels), len(blocks)
            raise ValueError(f"decoder has {n_dec} blocks, encoder {n_enc}: give both as many")
        self.blocks = nn.ModuleList()
        c_up = enc_channels[-1]
        for j, (layers, c_out) in enumerate(blocks):
            # skips keyed by level, not by size (docs/method.md §5): block j meets encoder level L-1-j
            c_in = c_up if j == 0 else c_up + enc_channels[-1 - j]
            self.blocks.append(_stack(c_in, layers, c_out, args.negative_slope))
            c_up = c_out
        # the heads see sigmoid features in (0, 1), as in the reference (docs/method.md §5)
        self.out = nn.Sequential(nn.Conv2d(c_up, args.features, 3, padding=1), nn.Sigmoid())

    def forward(self, feats: list[Tensor]) -> Tensor:
        """Encoder features by level -> (B, features, N, N)."""
        x = self.blocks[0](feats[-1])
        for j in range(1, len(self.blocks)):
            x = functional.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = self.blocks[j](torch.cat([x, feats[-1 - j]], dim=1))
        return self.out(x)


class DslpNet(nn.Module):
    """The DSLP U-Net: x_in (B, 9, N, N) in [-1, 1] -> SLP and DP logits at N x N."""

    def __init__(self, args: ModelArgs = ModelArgs()) -> None:
        super().__init__()
        self.args = args
        self.encoder = Encoder(args)
        self.slp_decoder = Decoder(args, self.encoder.channels)
        self.dp_decoder = Decoder(args, self.encoder.channels)
        self.slp_head = nn.Conv2d(args.features, 1, 1)
        self.dp_head = nn.Conv2d(args.features, args.bins, 1)

    def forward(self, x: Tensor) -> DslpOutput:
        """x (B, in_channels, N, N), N a multiple of `args.multiple_px`."""
        n = self.args.multiple_px
        if x.shape[-1] % n or x.shape[-2] % n:
            raise ValueError(f"grid {tuple(x.shape[-2:])} is not a multiple of {n} px (docs/method.md §5)")
        feats = self.encoder(x)
        slp = self.slp_head(self.slp_decoder(feats))  # (B, 1, N, N)
        dp = self.dp_head(self.dp_decoder(feats))  # (B, M, N, N)
        return DslpOutput(slp, dp)


def network_input(bev: Tensor) -> Tensor:
    """BEV (B, 9, N, N) in [0, 1] -> x_in in [-1, 1], with eps := 0.5 where r <= 0.5 and intensity := 0.5
    where ground <= 0.5 (docs/method.md §2)."""
    half = torch.full_like(bev[:, :1], 0.5)
    x = bev.clone()
    x[:, EPS : EPS + 1] = torch.where(bev[:, ROAD : ROAD + 1] <= 0.5, half, bev[:, EPS : EPS + 1])
    x[:, INTENSITY : INTENSITY + 1] = torch.where(bev[:, GROUND : GROUND + 1] <= 0.5, half,
                                                  bev[:, INTENSITY : INTENSITY + 1])
    return x * 2.0 - 1.0


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (BatchNorm affine included, running statistics not)."""
    return sum(p.numel() for p in model.parameters())
