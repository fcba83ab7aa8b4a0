"""The world-model trainer: `WorldModelLearner.step()` takes one AdamW step on the next pair batch (docs/method.md §12).

It runs in the same learner rounds as the DSLP `Learner` (same `step()` / `run(num_steps)` verbs),
with the reference recipe scaled to a CPU: decoupled weight decay, linear warm-up then a constant
rate, global-norm clipping, an update skipped when the gradient norm is not finite or above a bound,
and an EMA of the weights that inference uses and the weights store publishes. Ours, against
posterior collapse: the KLs' pull on q_theta ramps linearly from 0 to 1 over `kl_warmup_steps`, is
floored per layer (`free_nats_per_latent`), and the road channel's NLL is added with `road_weight`
(learner/world_model/objectives.py).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from agent.models.world_model.net import WorldModelArgs, WorldModelNet, condition, full_input
from core.errors import ReplayError
from learner.config import WorldModelTrainConfig
from learner.world_model.data import PairBatch
from learner.world_model.objectives import world_model_loss

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class WmStepStats:
    """What one world-model optimiser step did; losses in nats per dimension, before the update."""

    step: int  # global step after this one (skipped steps count)
    loss: float  # L_WM: distortion + kl_prior + pm_weight * kl_match (training follows its objective)
    distortion: float
    kl_prior: float
    kl_match: float
    road_nll: float  # nats per observed cell
    lr: float
    grad_norm: float  # global L2 norm before clipping
    skipped: bool  # True: the gradient was not finite or above skip_grad_norm, no update
    seconds: float
    samples: int


def warmup_lr(base_lr: float, step: int, warmup_steps: int) -> float:
    """Linear warm-up over the first `warmup_steps` steps, then constant (docs/method.md §12, reference optimiser)."""
    return base_lr * min(1.0, (step + 1) / warmup_steps) if warmup_steps else base_lr


class WorldModelLearner:
    """Trains a world model on pair batches; `step()` once, `run(num_steps)` for a round, `feed` between rounds."""

    def __init__(
        self,
        cfg: WorldModelTrainConfig,
        batches: Iterable[PairBatch],
        *,
        model: WorldModelNet | None = None,
        seed: int = 0,
        step: int = 0,
    ) -> None:
        self._cfg = cfg
        self._batches = iter(batches)
        if model is None:
            torch.manual_seed(seed)
            model = WorldModelNet(WorldModelArgs())
        self.model = model
        self.optimizer = torch.optim.AdamW(
            model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
        )
        self._ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
        self.global_step = step
        self.skipped = 0

    def feed(self, batches: Iterable[PairBatch]) -> None:
        """Train on `batches` from now on (a new round's pairs)."""
        self._batches = iter(batches)

    @property
    def inference_model(self) -> WorldModelNet:
        """The EMA of the weights, what completions use and what gets published (eval mode)."""
        return self._ema.module.eval()

    def step(self) -> WmStepStats:
        """One optimiser step on the next batch; ReplayError when the batches run out."""
        t0 = time.perf_counter()
        try:
            batch = next(self._batches)
        except StopIteration:
            msg = "the pair source ran out: feed the world-model learner an endless sample stream"
            raise ReplayError(msg) from None
        cfg = self._cfg
        lr = warmup_lr(cfg.lr, self.global_step, cfg.warmup_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.model.train()
        scale = self.model.args.scale
        x_full, full_observed = full_input(batch.full, batch.full_observed, scale)
        out = self.model(x_full, condition(batch.present, batch.observed, batch.traj, scale))
        kl_weight = warmup_lr(1.0, self.global_step, cfg.kl_warmup_steps)  # the KLs' pull ramps up
        parts = world_model_loss(out, x_full, full_observed, pm_weight=cfg.pm_weight, kl_weight=kl_weight,
                                 free_nats=cfg.free_nats_per_latent, road_weight=cfg.road_weight)
        self.optimizer.zero_grad(set_to_none=True)
        parts.objective.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip_norm).item()
        # skip an update whose gradient is not finite or above the bound (docs/method.md §12, reference optimiser)
        skipped = not math.isfinite(grad_norm) or grad_norm > cfg.skip_grad_norm
        if skipped:
            self.skipped += 1
            log.warning("world-model step %d skipped: gradient norm %.1f", self.global_step + 1, grad_norm)
        else:
            self.optimizer.step()
            self._ema.update_parameters(self.model)
        self.global_step += 1
        return WmStepStats(
            step=self.global_step, loss=parts.total.item(), distortion=parts.distortion.item(),
            kl_prior=parts.kl_prior.item(), kl_match=parts.kl_match.item(),
            road_nll=parts.road.item(), lr=lr, grad_norm=grad_norm,
            skipped=skipped, seconds=time.perf_counter() - t0, samples=len(batch.present),
        )

    def run(self, num_steps: int) -> list[WmStepStats]:
        """A round of `num_steps` steps."""
        stats = [self.step() for _ in range(num_steps)]
        if stats:
            last = stats[-1]
            log.info("world-model round done: %d steps, step %d, loss %.4f", num_steps, last.step, last.loss)
        return stats
