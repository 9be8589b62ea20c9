"""Data-parallel training over several processes: `torchrun --nproc_per_node K -m farsight_data.cli
train ...` or `farsight train --nproc K` (which runs torchrun for you).

Every process holds the whole model and the same data; each step's global batch (the same indices a
single process would draw) is dealt out, process r taking items r, r + K, ... . Before each optimiser
step the gradients of that optimiser's parameters are averaged over the processes with one
all_reduce: the reduction DistributedDataParallel performs, done at the optimiser because our models
own their update rules (the GAN steps two optimisers per batch and runs its discriminator twice per
backward, which DDP's module wrapper does not allow). With equal shares of a batch and losses that are
means over it, the averaged gradient is the single-process gradient of the whole batch.

Not equal to one process: BatchNorm statistics (cnn, seg) are per process on the CPU; on CUDA the
models' BatchNorm layers become SyncBatchNorm, which PyTorch implements for GPUs only.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from ..errors import FarsightError


@dataclass(frozen=True)
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    started_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_environment(use_cuda: bool) -> Distributed:
    """Join the process group torchrun describes in the environment (WORLD_SIZE, RANK, MASTER_ADDR...);
    a plain process is a group of one."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    import torch.distributed as dist

    started = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
        started = True
    return Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), started)


def check_batch(batch_size: int, ctx: Distributed) -> None:
    if batch_size % ctx.world_size:
        raise FarsightError(
            f"batch size {batch_size} does not split evenly over {ctx.world_size} processes; "
            f"use a multiple of {ctx.world_size} (the batch size is the global batch)"
        )


def average_gradients(params, world_size: int) -> None:
    """All-reduce (mean) the gradients of `params` in place, in one flat buffer."""
    import torch
    import torch.distributed as dist

    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world_size
    offset = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[offset : offset + n].view_as(g))
        offset += n


def broadcast_state(module) -> None:
    """Give every process rank 0's parameters and buffers."""
    import torch.distributed as dist

    for tensor in module.state_dict().values():
        dist.broadcast(tensor, 0)


def average_terms(terms: dict[str, float], world_size: int) -> dict[str, float]:
    """Loss terms averaged over the processes (each is a mean over its share of the batch)."""
    import torch
    import torch.distributed as dist

    names = sorted(terms)
    values = torch.tensor([float(terms[k]) for k in names], dtype=torch.float64)
    dist.all_reduce(values)
    return {k: float(v) / world_size for k, v in zip(names, values.tolist(), strict=True)}


def barrier_and_leave(ctx: Distributed) -> None:
    if not ctx.enabled:
        return
    import torch.distributed as dist

    dist.barrier()
    if ctx.started_here:
        dist.destroy_process_group()


def torchrun_command(nproc: int, cli_args: list[str]) -> list[str]:
    """The torchrun command line that runs `farsight <cli_args>` on `nproc` local processes."""
    import sys

    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={nproc}",
        "-m",
        "farsight_data.cli",
        *cli_args,
    ]
