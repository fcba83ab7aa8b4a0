"""The tables `dslp-learner` reads: `[learner.*]` (labels, objective, optimiser, augmentation), `[bus]`,
`[replay]`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from agent.lanes.raster import DIRECTION_BINS, KAPPA
from core.config import BusConfig, Section, load
from replay.config import ReplayConfig


class LabelConfig(Section):
    """`[learner.labels]`: the training grid and the targets drawn on it (docs/method.md §1, 3, 4)."""

    size_px: int = Field(128, gt=0, multiple_of=128)  # the fast profile: the CPU learns ~6x more samples/s
    resolution_m: float = Field(0.4, gt=0)
    direction_width_m: float = Field(0.4, gt=0)
    direction_disc_m: float = Field(0.4, gt=0)
    kappa: float = Field(KAPPA, gt=0)
    bins: int = Field(DIRECTION_BINS, gt=1)
    input_crop: Literal["present", "full"] = "present"  # full: past + future observed (docs/method.md §11)
    target: Literal["trajectories", "gt_lanes"] = "trajectories"  # gt_lanes: the supervised twin (sim)


class ObjectiveConfig(Section):
    """`[learner.objective]`: L = slp_weight * L_SLP + L_DP and the paper's ablations (docs/method.md §6)."""

    alpha: Literal["ib", "const", "mean", "bce"] = "ib"
    alpha_value: float = Field(0.1, ge=0, le=1)  # "const" only: "mean" uses the mean alpha_IB the learner computes
    alpha_mean_samples: int = Field(256, gt=0)  # training samples that mean is taken over (logged in every mode)
    negative_scope: Literal["frame", "observed"] = "frame"
    slp_weight: float = Field(300.0, ge=0)


class OptimConfig(Section):
    """`[learner.optim]`: Adam with L2 weight decay, polynomial schedule per round (docs/method.md §7)."""

    batch_size: int = Field(16, gt=0)
    lr: float = Field(2e-3, gt=0)  # ours: short continual rounds (50 steps: val loss 46.9 vs 51.7 at 1e-3, poly 0.9)
    settled_after_steps: int = Field(1000, ge=0)  # weights with this many steps behind them train at settled_lr:
    settled_lr: float = Field(2e-4, gt=0)  # fine-tuning a pretrained net at lr undid it (docs/method.md §7)
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = Field(1e-4, ge=0)
    grad_clip_norm: float = Field(35.0, gt=0)
    lr_power: float = Field(0.0, ge=0)  # 0 = constant within a round
    lr_floor_ratio: float = Field(0.1, gt=0, le=1)


class AugmentConfig(Section):
    """`[learner.augment]`: one geometric draw per sample plus photometric jitter (docs/method.md §8)."""

    geometric: bool = True
    rotation: bool = True
    translation_max_m: float = Field(10.0, ge=0)
    zoom_sigma: float = Field(0.1, ge=0)
    zoom_max: float = Field(0.1, ge=0, lt=1)
    warp_max_ratio: float = Field(0.15, ge=0, lt=0.25)
    warp_mean_ratio: float = Field(0.15, ge=0)
    photometric: bool = True
    intensity_scale_sigma: float = Field(0.2, ge=0)
    intensity_scale_range: tuple[float, float] = (0.6, 1.4)
    colour_jitter: float = Field(0.5, ge=0, lt=1)
    rgb_blur_sigma_max_px: float = Field(2.0, gt=0)
    camera_dropout: float = Field(0.0, ge=0, le=1)  # per training sample: the camera's layers read as unobserved

    @model_validator(mode="after")
    def _ordered_range(self) -> AugmentConfig:
        lo, hi = self.intensity_scale_range
        if not 0 < lo <= 1 <= hi:
            raise ValueError(f"intensity_scale_range {lo}..{hi} must contain 1 with 0 < low (docs/method.md §8)")
        return self


class WorldModelTrainConfig(Section):
    """`[learner.world_model]`: its optimiser and EMA, and DSLP on its completions (docs/method.md §12)."""

    enabled: bool = False
    condition: Literal["present", "all"] = "present"
    tries: int = Field(10, ge=1)
    batch_size: int = Field(4, gt=0)
    lr: float = Field(1e-3, gt=0)
    betas: tuple[float, float] = (0.9, 0.9)
    weight_decay: float = Field(0.01, ge=0)
    warmup_steps: int = Field(100, ge=0)
    kl_warmup_steps: int = Field(500, ge=0)
    free_nats_per_latent: float = Field(0.01, ge=0)
    road_weight: float = Field(4.0, ge=0)
    grad_clip_norm: float = Field(130.0, gt=0)
    skip_grad_norm: float = Field(1000.0, gt=0)
    ema_decay: float = Field(0.999, ge=0, lt=1)
    pm_weight: float = Field(1.0, ge=0)

    @model_validator(mode="after")
    def _skip_above_clip(self) -> WorldModelTrainConfig:
        if self.skip_grad_norm < self.grad_clip_norm:
            raise ValueError("skip_grad_norm must be >= grad_clip_norm: updates above the clip are skipped, not all")
        return self


Precision = Literal["fp32", "bf16", "fp16"]  # fp16 trains with a GradScaler; bf16 needs none


class CudaConfig(Section):
    """`[learner.cuda]`: what `dslp-learner --device cuda` uses in place of the CPU's `[learner]` values (per GPU)."""

    batch_size: int = Field(16, gt=0)  # per GPU, i.e. per torchrun rank: the reference's 16 (docs/method.md §7)
    loader_workers: int = Field(4, ge=0)  # label drawing and augmentation are CPU work: a GPU waits on them
    torch_threads: int = Field(2, ge=1)
    precision: Precision = "bf16"  # autocast of the forward pass; the loss and the weights stay fp32
    pin_memory: bool = True  # page-locked batches, copied to the GPU without blocking the trainer


class LearnerConfig(Section):
    """`[learner]`: training of the DSLP model, continually, in rounds."""

    seed: int = 0
    retrain_every_samples: int = Field(100, gt=0)
    retrain_every_s: float = Field(600.0, gt=0)
    steps_per_round: int = Field(50, gt=0)
    first_round_steps: int = Field(10, gt=0)
    min_train_samples: int = Field(32, gt=0)
    new_share: float = Field(0.5, ge=0, le=1)
    val_region_m: float = Field(100.0, gt=0)  # side of the square places the split holds out (learner/split.py)
    val_region_share: float = Field(0.2, gt=0, lt=1)
    val_max_samples: int = Field(64, gt=0)
    publish: Literal["gated", "always"] = "gated"  # always: every validated round goes live (experiment curves)
    gate_tolerance: float = Field(0.01, ge=0, lt=1)  # a candidate's loss must be this share below the live one's
    gate_graph_tolerance: float = Field(0.0, ge=0, le=1)  # ... and its graphs' GEO F1 at most this below theirs
    gate_loss_slack: float = Field(0.10, ge=0)  # graphs decide; the loss may be at most this share above the live one
    gate_graph_samples: int = Field(48, ge=0)  # held-out samples whose fitted lane graphs the gate scores
    loader_workers: int = Field(1, ge=0)
    torch_threads: int = Field(1, ge=1)
    precision: Precision = "fp32"  # on the CPU; `[learner.cuda]` precision on a GPU
    pin_memory: bool = False  # page-locked host batches: pays only with a GPU
    keep_heap: bool = True  # the trainer's freed activations stay in its heap (core/malloc.py keep_large_blocks)
    poll_s: float = Field(2.0, gt=0)
    nice: int = Field(19, ge=0, le=19)  # the learner's own priority: training gets the CPU the live stages leave
    hmac_key_env: str = "DSLP_WEIGHTS_KEY"
    labels: LabelConfig = LabelConfig()
    objective: ObjectiveConfig = ObjectiveConfig()
    optim: OptimConfig = OptimConfig()
    augment: AugmentConfig = AugmentConfig()
    world_model: WorldModelTrainConfig = WorldModelTrainConfig()
    cuda: CudaConfig = CudaConfig()

    def on_device(self, kind: str) -> LearnerConfig:
        """This config as a learner on `kind` ("cpu" | "cuda") trains: on a GPU `[learner.cuda]` replaces
        batch_size, loader_workers, torch_threads, precision and pin_memory."""
        if kind != "cuda":
            return self
        gpu = self.cuda
        return self.model_copy(update={
            "loader_workers": gpu.loader_workers, "torch_threads": gpu.torch_threads, "precision": gpu.precision,
            "pin_memory": gpu.pin_memory, "optim": self.optim.model_copy(update={"batch_size": gpu.batch_size})})


class LearnerSettings(Section):
    """Everything `dslp-learner` reads from config.toml."""

    learner: LearnerConfig = LearnerConfig()
    bus: BusConfig = BusConfig()
    replay: ReplayConfig = ReplayConfig()


def load_learner_settings(path: Path | None, overrides: dict[str, Any] | None = None) -> LearnerSettings:
    """Load config.toml (or defaults) for the learner; `overrides` are dotted keys from the CLI."""
    return load(LearnerSettings, path, overrides)
