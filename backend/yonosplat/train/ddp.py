"""Distributed data-parallel set-up from the environment that ``torchrun`` provides.

One process per device: RANK, WORLD_SIZE and LOCAL_RANK come from torchrun; the backend is
gloo on CPU and NCCL on CUDA. Without those variables everything runs as a single process.
Only rank 0 writes files; every rank computes on its own shard of the data and the
gradients are averaged by DistributedDataParallel.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from .. import precision
from ..errors import InputError


@dataclass(frozen=True)
class DistributedContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def context_from_env() -> DistributedContext:
    """Read torchrun's variables; raise a clear error if they are inconsistent."""
    try:
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError as exc:
        raise InputError(f"RANK/WORLD_SIZE/LOCAL_RANK must be integers (as torchrun sets them): {exc}; "
                         "unset them, or start multi-process training with torchrun") from None
    if not 0 <= rank < world_size:
        raise InputError(f"RANK={rank} is outside WORLD_SIZE={world_size}; start multi-process training with torchrun")
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank)


def device_for_process(requested: str, ctx: DistributedContext) -> torch.device:
    """--device as yonosplat.precision.resolve_device reads it; a CUDA device without an index
    ("auto" or "cuda") becomes the GPU of this process's LOCAL_RANK."""
    device = precision.resolve_device(requested)
    if device.type == "cuda":
        if device.index is None:
            device = torch.device("cuda", ctx.local_rank % torch.cuda.device_count())
        torch.cuda.set_device(device)
    return device


def init_process_group(ctx: DistributedContext, device: torch.device) -> None:
    if ctx.enabled and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, rank=ctx.rank, world_size=ctx.world_size, timeout=timedelta(minutes=30))


def destroy_process_group() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistributedContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.barrier()


def average_scalars(values: dict[str, float], ctx: DistributedContext, device: torch.device) -> dict[str, float]:
    """Mean of each logged number over all ranks (so rank 0 logs the global loss)."""
    if not ctx.enabled or not values:
        return values
    keys = sorted(values)
    packed = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(packed, op=dist.ReduceOp.SUM)
    packed /= ctx.world_size
    return dict(zip(keys, packed.tolist()))
