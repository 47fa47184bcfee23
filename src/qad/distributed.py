"""Multi-process training with torchrun: gloo on CPU, NCCL on GPUs.

Every rank draws the same global batch and trains on its slice ``batch[rank::world]``; gradients are
averaged across ranks after each backward pass (what DistributedDataParallel does, done explicitly
because one decision step calls the model several times before the backward pass). Only rank 0 writes.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def init_from_env(device: str = "cpu") -> tuple[int, int]:
    """Join the process group torchrun describes in the environment; (rank, world) = (0, 1) without it."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return 0, 1
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend=backend)
    return dist.get_rank(), dist.get_world_size()


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def average_gradients(model: torch.nn.Module) -> None:
    """Average every parameter's gradient over the ranks, in one flat all-reduce per dtype."""
    if not is_distributed():
        return
    world = dist.get_world_size()
    params = [p for p in model.parameters() if p.requires_grad]
    # a parameter no rank used keeps grad None, as in one process (the optimizer then skips it)
    used = torch.tensor([p.grad is not None for p in params], dtype=torch.int32)
    dist.all_reduce(used, op=dist.ReduceOp.MAX)
    reduced = [p for p, anywhere in zip(params, used.tolist()) if anywhere]
    for p in reduced:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    grads_all = [p.grad for p in reduced if p.grad is not None]  # all of them: set above
    for dtype in dict.fromkeys(g.dtype for g in grads_all):
        grads = [g for g in grads_all if g.dtype == dtype]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()


def gather_lists(items: list) -> list:
    """Concatenate a list from every rank (rank order)."""
    if not is_distributed():
        return items
    out: list = [None] * dist.get_world_size()
    dist.all_gather_object(out, items)
    return [x for part in out for x in part]


def shard(items: list, rank: int, world: int) -> list:
    return items[rank::world]


def barrier() -> None:
    if is_distributed():
        dist.barrier()
