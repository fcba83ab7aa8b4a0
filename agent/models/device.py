"""Where a net runs: `cpu` or one CUDA GPU, checked at start so that a missing GPU fails with the fix."""

from __future__ import annotations

import logging

import torch

from core.errors import ConfigError

log = logging.getLogger(__name__)

DEVICES = ("cpu", "cuda")


def torch_device(kind: str, index: int = 0, *, asked: str) -> torch.device:
    """The device `kind` names (GPU `index` for cuda); ConfigError where it does not exist.

    Args:
        asked: how the user asked for it, for the message, e.g. "--device cuda".
    """
    if kind == "cpu":
        return torch.device("cpu")
    if kind != "cuda":
        raise ConfigError(f"{asked}: the device is one of {', '.join(DEVICES)}")
    if not torch.cuda.is_available():
        build = "a build without CUDA" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ConfigError(f"{asked}, but torch {torch.__version__} ({build}) finds no CUDA GPU on this machine: "
                          "use cpu here, or install a CUDA build of torch where an NVIDIA GPU and its driver are")
    count = torch.cuda.device_count()
    if index >= count:
        raise ConfigError(f"{asked}: GPU {index} is asked for and {count} are visible: start at most {count} "
                          "ranks per machine (torchrun --nproc-per-node), or check CUDA_VISIBLE_DEVICES")
    device = torch.device("cuda", index)
    log.info("%s: %s (%s)", asked, device, torch.cuda.get_device_name(device))
    return device
