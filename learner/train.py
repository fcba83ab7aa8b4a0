"""The DSLP trainer: `Learner.step()` takes one Adam step on the next batch (docs/method.md §6 and 7).

Batches come from any iterable: `sample_batches` turns an iterable of replay `Sample`s into them
(labels and augmentation per sample), so the same trainer runs on a list in a test, on the replay
reader in the daemon, or on a DataLoader whose workers build the batches.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import logging
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn import functional
from torch.nn.parallel import DistributedDataParallel

from agent.models.dslp import DslpNet, ModelArgs, network_input
from core.errors import ConfigError, ReplayError
from core.malloc import keep_large_blocks
from learner.config import LearnerConfig, OptimConfig
from learner.distributed import broadcast_state, state_digest
from learner.objectives import total_loss

if TYPE_CHECKING:  # the trainer needs only their shape, not the rasteriser behind them
    from learner.labels import Example, LabelMaker
    from replay.schema import Sample

log = logging.getLogger(__name__)


class Batch(NamedTuple):
    """A stack of examples as tensors; shapes as in `Example` with a leading batch axis B."""

    bev: Tensor  # (B, 9, N, N) float32 in [0, 1], replay/schema.py LAYERS
    slp_label: Tensor  # (B, N, N) float32 {0, 1}
    dp_target: Tensor  # (B, M, N, N) float32
    dp_mask: Tensor  # (B, N, N) bool
    drivable: Tensor  # (B, N, N) bool

    def to(self, device: torch.device, non_blocking: bool = False) -> Batch:
        """The batch on `device`; `non_blocking` copies from pinned memory overlap the GPU's work."""
        return Batch(*(x.to(device, non_blocking=non_blocking) for x in self))


@dataclass(frozen=True, slots=True)
class StepStats:
    """What one optimiser step did."""

    step: int  # global step after this one
    loss: float  # 300 * L_SLP + L_DP, before the update
    slp: float
    dp: float
    lr: float
    grad_norm: float  # global L2 norm before clipping
    seconds: float
    samples: int


def collate(examples: Sequence[Example]) -> Batch:
    """Stack examples into a batch (CPU tensors)."""
    return Batch(
        bev=torch.from_numpy(np.stack([e.bev for e in examples])),
        slp_label=torch.from_numpy(np.stack([e.slp_label for e in examples]).astype(np.float32)),
        dp_target=torch.from_numpy(np.stack([e.dp_target for e in examples])),
        dp_mask=torch.from_numpy(np.stack([e.dp_mask for e in examples])),
        drivable=torch.from_numpy(np.stack([e.drivable for e in examples])),
    )


def sample_batches(
    samples: Iterable[Sample], maker: LabelMaker, batch_size: int, rng: np.random.Generator
) -> Iterator[Batch]:
    """Group `samples` into batches of `batch_size` examples (a short last batch is dropped)."""
    it = iter(samples)
    while chunk := list(itertools.islice(it, batch_size)):
        if len(chunk) < batch_size:
            return
        yield collate([maker.make(s, rng) for s in chunk])


def fresh_model(cfg: LearnerConfig) -> DslpNet:
    """An untrained DSLP net (seeded by `cfg.seed`) for the training grid of `[learner.labels]`."""
    torch.manual_seed(cfg.seed)
    return DslpNet(ModelArgs(grid_px=cfg.labels.size_px, resolution_m=cfg.labels.resolution_m))


def place(model: DslpNet, device: torch.device) -> DslpNet:
    """The net on `device`, channels_last: done before DDP wraps it, which keeps the layout it saw."""
    # channels_last: -35 % CPU per training step at 128 px (tools/bench_train.py), as inference (docs/libraries.md §7)
    return model.to(device, memory_format=torch.channels_last)


def labelled_forward(net: DslpNet, x: Tensor, dp_mask: Tensor) -> tuple[Tensor, Tensor]:
    """`net(x)` for the loss: SLP logits (B, 1, N, N) and DP logits (K, M) of the K cells of `dp_mask.nonzero()`.

    The DP head is a 1x1 conv, per cell (docs/method.md §5), and L_DP reads the labelled cells only, a few %
    of the frame: its head on all N^2 cells and their backward cost a tenth of a CPU step at 128 px and a
    fifth at 256. Same weights and values; the grid was checked against the net's when the Learner was made.
    """
    feats = net.encoder(x)
    slp = net.slp_head(net.slp_decoder(feats))
    b, i, j = dp_mask.nonzero(as_tuple=True)
    cells = net.dp_decoder(feats).permute(0, 2, 3, 1)[b, i, j]  # (K, features)
    head = net.dp_head
    return slp, functional.linear(cells, head.weight.flatten(1), head.bias)


AUTOCAST = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def round_lr(base_lr: float, i: int, steps: int, power: float, floor_ratio: float) -> float:
    """Polynomial decay over a round's planned steps, never below floor_ratio * base (docs/method.md §7, ours)."""
    return base_lr * max((1 - min(i, steps) / steps) ** power, floor_ratio)


def base_lr(opt: OptimConfig, step: int) -> float:
    """The rate of a round from weights `step` steps old: `lr` while young, `settled_lr` from settled_after_steps.

    A pretrained net (the prior has thousands of steps) fine-tuned at the young rate on a new robot's first
    hundred samples forgot its lanes (docs/method.md §7, ours).
    """
    return opt.settled_lr if step >= opt.settled_after_steps else opt.lr


class Learner:
    """Trains a DSLP net on batches; `step()` once, `run(num_steps)` for a round."""

    def __init__(
        self,
        cfg: LearnerConfig,
        batches: Iterable[Batch],
        *,
        model: DslpNet | None = None,
        device: str | torch.device = "cpu",
        step: int = 0,
        round_steps: int = 1000,
    ) -> None:
        self._cfg = cfg
        if cfg.keep_heap:
            keep_large_blocks()
        self._batches = iter(batches)
        self.device = torch.device(device)
        model = fresh_model(cfg) if model is None else model
        args, labels = getattr(model, "module", model).args, cfg.labels  # DDP wraps the net
        if (args.grid_px, args.resolution_m) != (labels.size_px, labels.resolution_m):
            raise ConfigError(
                f"the weights were trained on a {args.grid_px} px, {args.resolution_m} m/px grid but [learner.labels] "
                f"says {labels.size_px} px, {labels.resolution_m} m/px: set them back, or start from fresh weights"
            )
        if cfg.precision == "bf16" and self.device.type == "cuda" and not torch.cuda.is_bf16_supported():
            raise ConfigError(f"{torch.cuda.get_device_name(self.device)} has no bf16: set [learner.cuda] "
                              f'precision = "fp16" (or "fp32")')
        self.model: nn.Module = model if isinstance(model, DistributedDataParallel) else place(model, self.device)
        dtype = AUTOCAST[cfg.precision]
        self._autocast = functools.partial(torch.autocast, self.device.type, dtype=dtype) if dtype \
            else contextlib.nullcontext
        # fp16 gradients underflow without loss scaling; bf16 has fp32's range and needs none
        self._scaler = torch.amp.GradScaler(self.device.type, enabled=cfg.precision == "fp16")
        opt = cfg.optim
        # torch Adam adds weight_decay * w to the gradient: L2, not decoupled (docs/method.md §7)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=opt.lr, betas=opt.betas, weight_decay=opt.weight_decay
        )
        self.global_step = step
        self.alpha_value = cfg.objective.alpha_value  # "mean": the daemon sets the data's own each round
        self._round_steps = round_steps
        self._round_i = 0
        self._base_lr = base_lr(opt, step)

    def feed(self, batches: Iterable[Batch]) -> None:
        """Train on `batches` from now on (a new round's sample mix)."""
        self._batches = iter(batches)

    def step(self) -> StepStats:
        """One optimiser step on the next batch; ReplayError when the batches run out."""
        t0 = time.perf_counter()
        try:
            batch = next(self._batches).to(self.device, non_blocking=True)
        except StopIteration:
            raise ReplayError("the batch source ran out: feed the learner an endless sample stream") from None
        opt, obj = self._cfg.optim, self._cfg.objective
        lr = round_lr(self._base_lr, self._round_i, self._round_steps, opt.lr_power, opt.lr_floor_ratio)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.model.train()
        x = network_input(batch.bev).contiguous(memory_format=torch.channels_last)
        with self._autocast():
            if isinstance(self.model, DistributedDataParallel):  # its gradient sync hangs on its own forward
                slp, dp = self.model(x)
            else:
                slp, dp = labelled_forward(self.model, x, batch.dp_mask)
        # the loss in fp32 whatever the forward ran in: its logs and 36-bin softmax need the precision
        parts = total_loss(
            slp.float(), dp.float(), batch.slp_label, batch.drivable, batch.dp_target, batch.dp_mask,
            slp_weight=obj.slp_weight, alpha=obj.alpha, alpha_value=self.alpha_value, scope=obj.negative_scope,
        )
        self.optimizer.zero_grad(set_to_none=True)
        self._scaler.scale(parts.total).backward()
        self._scaler.unscale_(self.optimizer)  # clip the true gradients, not the scaled ones
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), opt.grad_clip_norm)
        self._scaler.step(self.optimizer)  # skipped by the scaler when an fp16 gradient overflowed
        self._scaler.update()
        self.global_step += 1
        self._round_i += 1
        return StepStats(
            step=self.global_step, loss=parts.total.item(), slp=parts.slp.item(), dp=parts.dp.item(),
            lr=lr, grad_norm=grad_norm.item(), seconds=time.perf_counter() - t0, samples=len(batch.bev),
        )

    def start_round(self, num_steps: int) -> None:
        """Plan the schedule of a round of exactly `num_steps` steps (docs/method.md §7, ours)."""
        self._round_steps, self._round_i = num_steps, 0
        self._base_lr = base_lr(self._cfg.optim, self.global_step)  # a round keeps the rate it started at

    def run(self, num_steps: int, on_step: Callable[[StepStats], None] | None = None) -> list[StepStats]:
        """A round of `num_steps` steps; `on_step` sees each step's stats (progress display)."""
        self.start_round(num_steps)
        ddp = isinstance(self.model, DistributedDataParallel)
        if ddp:  # every rank starts from rank 0's weights, whatever rank 0 did to its own since (a rollback)
            broadcast_state(self.model.module)
        stats = []
        for _ in range(num_steps):
            stats.append(self.step())
            if on_step is not None:
                on_step(stats[-1])
        if stats:
            log.info("round done: %d steps, step %d, loss %.4f", num_steps, stats[-1].step, stats[-1].loss)
        if ddp:  # DDP averages gradients, not BatchNorm statistics: all ranks keep rank 0's
            broadcast_state(self.model.module)
            log.info("rank %d of %d: weights sha256 %s", dist.get_rank(), dist.get_world_size(),
                     state_digest(self.model.module))
        return stats
