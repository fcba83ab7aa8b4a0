"""The optimiser's state beside each weights version, so a restarted learner resumes where it stopped.

Stored as safetensors (never pickle): Adam's exp_avg, exp_avg_sq and step per parameter, keyed by
the parameter's name.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from core.errors import WeightsError


def save_optimizer(path: Path, optimizer: torch.optim.Optimizer, model: torch.nn.Module) -> None:
    """Write Adam's per-parameter state to `path` (written beside the weights, atomically)."""
    names = {id(p): n for n, p in model.named_parameters()}
    tensors = {}
    for p, state in optimizer.state.items():
        for k, v in state.items():
            tensors[f"{names[id(p)]}::{k}"] = torch.as_tensor(v).detach().cpu().contiguous().clone()
    tmp = path.with_name(f".{path.name}.tmp")
    save_file(tensors, str(tmp))
    tmp.replace(path)


def load_optimizer(path: Path, optimizer: torch.optim.Optimizer, model: torch.nn.Module) -> bool:
    """Restore Adam's state from `path` if it exists; False when there is none."""
    if not path.exists():
        return False
    try:
        tensors = load_file(str(path))
    except SafetensorError as e:
        raise WeightsError(f"optimiser state {path} is unreadable ({e}); delete it to start Adam afresh") from None
    params = dict(model.named_parameters())
    for name, value in tensors.items():
        pname, k = name.rsplit("::", 1)
        if pname in params:
            optimizer.state[params[pname]][k] = value.to(params[pname].device)
    return True
