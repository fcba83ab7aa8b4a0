"""Setting up and running the learner process: config, distributed ranks, signals, shutdown."""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from typing import Any

import torch.distributed as dist

from core.bus import require_secure_bus
from core.cli_support import on_stop_signals
from core.config import default_config, dump_toml
from learner.config import load_learner_settings
from learner.daemon import LearnerDaemon
from learner.distributed import start_ranks
from learner.init import start_from
from learner.weights import WeightsDir

log = logging.getLogger(__name__)


def lower_priority(nice: int) -> None:
    """Run at `nice` or lower priority, before any thread or loader starts (they inherit it; Linux nice is per
    thread): training is background work beside the robot's live stages (docs/architecture.md, budgets)."""
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if nice > current:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    log.info("learner at nice %d", max(nice, current))


def run_learner(replay: Path, *, config: Path | None, out: Path, device: str, steps: int | None,
                exit_after: bool, announce: bool = True, overrides: dict[str, Any] | None = None,
                init: str | None = None) -> None:
    """Learn from `replay` on `device` ("cpu" | "cuda") until a signal (or, with `exit_after`, for one round of
    `steps`); under torchrun each rank on its own device. `init`: `--init` (learner/init.py)."""
    settings = load_learner_settings(default_config(config), overrides)
    if announce:  # a learner on an open bus would publish weights anyone can forge: refused before anything starts
        key_env = settings.learner.hmac_key_env
        require_secure_bus(settings.bus, os.environ.get(key_env, "").encode() or None, key_env)
    lower_priority(settings.learner.nice)
    ranks = start_ranks(device)  # ConfigError here, at start, where CUDA is asked for and absent
    stop = threading.Event()
    restore = on_stop_signals(stop, "round")
    out.mkdir(parents=True, exist_ok=True)
    if ranks.rank == 0:  # as loaded: a restart on the other device picks its own values
        (out / "config.toml").write_text(dump_toml(settings))
        if init is not None:
            start_from(init, WeightsDir(out / "weights", hmac_key=os.environ.get(settings.learner.hmac_key_env,
                                                                                  "").encode() or None))
    if ranks.distributed:  # every rank resumes from the version rank 0 may just have written
        dist.barrier()
    cfg = settings.learner.on_device(ranks.device.type)
    log.info("training on %s: batches of %d, %d loader workers, %d threads, %s%s", ranks.device, cfg.optim.batch_size,
             cfg.loader_workers, cfg.torch_threads, cfg.precision, ", pinned memory" if cfg.pin_memory else "")
    try:
        daemon = LearnerDaemon(settings, replay, out, ranks=ranks, announce=announce)
        try:
            if exit_after:
                daemon.round(steps)
            else:
                daemon.serve(stop, max_steps=steps)
        finally:
            daemon.close()
    finally:
        restore()
        if ranks.distributed:
            dist.destroy_process_group()
