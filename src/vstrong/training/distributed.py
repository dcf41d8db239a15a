"""torch.distributed glue: one process or a torchrun / spawn group, same code path.

Launch multi-GPU / multi-node training with ``torchrun --nproc-per-node N -m vstrong.cli.main
train ...``; torchrun sets RANK / WORLD_SIZE / MASTER_ADDR, and :func:`init_distributed`
picks them up. CPU runs use the gloo backend, CUDA runs NCCL.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def all_reduce_sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """Sum a tensor over ranks (in place, returned for chaining)."""
        if self.enabled:
            dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
        return tensor

    def shard(self, items: list[int]) -> list[int]:
        """This rank's share of a work list (round robin), for label / feature caching."""
        return items[self.rank :: self.world_size]


def init_distributed(device: str = "cpu") -> DistContext:
    """Join the process group described by the environment, if any.

    Without WORLD_SIZE > 1 in the environment this is a no-op single-process context.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") and torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    return DistContext(rank=rank, world_size=world, local_rank=local_rank)
