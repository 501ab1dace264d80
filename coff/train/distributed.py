"""torch.distributed helpers: process-group setup from torchrun's environment, buffer sync.

Launch: ``torchrun --nproc_per_node N -m coff.cli train ...``; gloo on CPU, NCCL on CUDA.
Each rank trains on its shard of every epoch (coff.train.dataset.epoch_batches); DDP averages
the gradients, so all ranks hold identical weights after every step.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_from_env(device: torch.device) -> DistInfo:
    """Join the process group described by RANK / WORLD_SIZE (set by torchrun); no-op if absent."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistInfo()
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=world_size)
    return DistInfo(rank, world_size, local_rank)


def broadcast_buffers(module: nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s buffers (BatchNorm running stats) to every rank.

    DDP broadcasts buffers before each forward, but the last forward of a run updates them
    per rank again; this makes the saved model identical on every rank.
    """
    if dist.is_available() and dist.is_initialized():
        for buf in module.buffers():
            dist.broadcast(buf.data, src)


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def cleanup() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _spawned_worker(rank: int, world_size: int, port: int, fn, kwargs: dict) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    try:
        fn(rank=rank, **kwargs)
    finally:
        cleanup()


def spawn_local(fn, world_size: int, port: int, **kwargs) -> None:
    """Run ``fn(rank=r, **kwargs)`` in ``world_size`` local processes as torchrun would (tests)."""
    import torch.multiprocessing as mp

    mp.spawn(_spawned_worker, args=(world_size, port, fn, kwargs), nprocs=world_size, join=True)
