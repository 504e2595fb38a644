"""``torchrun`` process groups for the trainers: gloo on CPU, nccl on CUDA; one process = rank 0 of 1."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def dist_info() -> tuple[int, int]:
    """(rank, world size) of this process (0, 1 outside a process group)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed() -> tuple[int, int]:
    """Join the ``torchrun`` process group when launched by it (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist_info()


def all_gather_cat(x: torch.Tensor) -> torch.Tensor:
    """``x`` of every rank concatenated along dim 0 in rank order (the same shape on every rank); ``x`` itself
    outside a process group."""
    rank, world = dist_info()
    if world == 1:
        return x
    parts = [torch.empty_like(x) for _ in range(world)]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts)


def all_mean(value: float) -> float:
    """The mean of a scalar over the ranks (the scalar itself outside a process group)."""
    if dist_info()[1] == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t[0]) / dist_info()[1]


def average_gradients(parameters) -> None:
    """All-reduce every parameter's gradient to the mean over the ranks (DDP's reduction, done by hand)."""
    world = dist_info()[1]
    if world == 1:
        return
    for p in parameters:
        if p.grad is not None:
            dist.all_reduce(p.grad)
            p.grad /= world


def gather_objects(obj):
    """Rank 0 gets ``[obj of rank 0, obj of rank 1, ...]``, the others None; ``[obj]`` outside a group."""
    rank, world = dist_info()
    if world == 1:
        return [obj]
    out = [None] * world if rank == 0 else None
    dist.gather_object(obj, out, dst=0)
    return out
