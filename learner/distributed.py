"""The learner's ranks under `torchrun`: one process per device, gloo on CPUs, nccl on GPUs.

Each rank trains on its own shard of the training keys, DistributedDataParallel averages the
gradients, and rank 0 validates and publishes (docs/architecture.md, "Processes"). BatchNorm running
statistics are not averaged by DDP, so every rank takes rank 0's state at the start and end of a
round: all ranks then hold the weights rank 0 publishes.
"""

from __future__ import annotations

import hashlib
import logging
import os
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from agent.models.device import torch_device
from learner.weights import weights_bytes

log = logging.getLogger(__name__)

Key = tuple[str, int]  # (robot_id, seq), as learner/dataset.py


@dataclass(frozen=True, slots=True)
class Ranks:
    """This process's place among the learner's processes: rank `rank` of `world`, on `device`."""

    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def distributed(self) -> bool:
        """Whether there are other ranks to agree with."""
        return self.world > 1

    def shard(self, keys: Sequence[Key]) -> list[Key]:
        """This rank's share of `keys`: disjoint across ranks, and a key's rank depends on the key alone,
        so ranks that listed the store a moment apart still never train on the same sample."""
        if self.world == 1:
            return list(keys)
        return [k for k in keys if (zlib.crc32(k[0].encode()) + k[1]) % self.world == self.rank]

    def shards(self, new: Sequence[Key], train: Sequence[Key]) -> tuple[list[Key], list[Key]]:
        """This rank's shards of a round's new and training keys."""
        mine_new, mine = self.shard(new), self.shard(train)
        if train and not mine:  # a stream needs samples; rare, with consecutive seqs on alternate ranks
            log.warning("rank %d of %d: no training sample is its own this round; it samples them all", self.rank,
                        self.world)
            mine = list(train)
        if self.distributed:
            log.info("rank %d of %d: %d of %d training samples, %d of %d new", self.rank, self.world, len(mine),
                     len(train), len(mine_new), len(new))
        return mine_new, mine


def start_ranks(kind: str) -> Ranks:
    """Join torchrun's process group if there is one (WORLD_SIZE > 1), each rank on GPU LOCAL_RANK with cuda."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch_device(kind, local_rank, asked=f"--device {kind}")
    if world == 1:
        return Ranks(device=device)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # before the group: nccl binds each rank to its own GPU, not all to cuda:0
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo",
                            device_id=device if device.type == "cuda" else None)
    ranks = Ranks(dist.get_rank(), dist.get_world_size(), device)
    log.info("rank %d of %d on %s (%s)", ranks.rank, ranks.world, device, dist.get_backend())
    return ranks


def broadcast_state(model: nn.Module) -> None:
    """Give every rank rank 0's parameters and buffers (BatchNorm statistics included), in place."""
    for tensor in model.state_dict().values():
        dist.broadcast(tensor, src=0)


def state_digest(model: nn.Module) -> str:
    """sha256 of the model's weights as a published version stores them (its manifest's `sha256`)."""
    return hashlib.sha256(weights_bytes(model)).hexdigest()
