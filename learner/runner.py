"""Setting up and running the learner process: config, distributed ranks, signals, shutdown."""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import torch.distributed as dist

from core.cli_support import on_stop_signals
from core.config import default_config, dump_toml
from learner.config import load_learner_settings
from learner.daemon import LearnerDaemon

log = logging.getLogger(__name__)


def run_learner(replay: Path, *, config: Path | None, out: Path, device: str, steps: int | None,
                exit_after: bool, announce: bool = True) -> None:
    """Learn from `replay` until a signal (or, with `exit_after`, for one round of `steps`)."""
    settings = load_learner_settings(default_config(config))
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:  # torchrun: gloo on CPU, nccl on GPU
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    stop = threading.Event()
    restore = on_stop_signals(stop, "round")
    out.mkdir(parents=True, exist_ok=True)
    if not distributed or dist.get_rank() == 0:
        (out / "config.toml").write_text(dump_toml(settings))
    daemon = LearnerDaemon(settings, replay, out, device=device, announce=announce)
    try:
        if exit_after:
            daemon.round(steps)
        else:
            daemon.serve(stop, max_steps=steps)
    finally:
        daemon.close()
        restore()
        if distributed:
            dist.destroy_process_group()
