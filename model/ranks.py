"""The processes of one training run under torch.distributed: this one's rank, how many there are, and what
they reduce together (the stop flag, the logged losses). Outside torch.distributed: rank 0 of 1."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class Ranks:
    distributed: bool
    rank: int
    world: int

    @classmethod
    def of_this_process(cls) -> Ranks:
        """As the caller initialised torch.distributed (or did not)."""
        distributed = dist.is_available() and dist.is_initialized()
        return cls(distributed, dist.get_rank() if distributed else 0, dist.get_world_size() if distributed else 1)

    def wrap(self, core: torch.nn.Module, device: torch.device) -> torch.nn.Module:
        """The network as the steps call it: in DDP under torch.distributed, itself otherwise."""
        if not self.distributed:
            return core
        return DistributedDataParallel(core, device_ids=[device.index] if device.type == "cuda" else None)

    def most(self, value: int, device: torch.device) -> int:
        """The largest of every rank's `value`; NCCL reduces on the GPU, gloo on the CPU."""
        if not self.distributed:
            return value
        flag = torch.tensor([value], device=device if dist.get_backend() == "nccl" else torch.device("cpu"))
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return int(flag.item())

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The mean over the ranks of `values` (reduced in place)."""
        if self.distributed:
            dist.all_reduce(values)
            values /= self.world
        return values
