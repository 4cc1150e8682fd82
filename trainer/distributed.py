"""Ranks: the processes that train one run together, one per device (torchrun, or `--nproc`).

A run on W ranks computes what it computes on one: the global batch of a step is a function of
(seed, step) alone (data.batch_rows), rank r trains the contiguous slice [r B/W, (r+1) B/W) of it,
and every random draw of a sample is made for the whole global batch and sliced by position
(train.step_draws), never drawn per rank. Losses are pooled sums over all-reduced counts
(losses.py), so the gradient DDP (or FSDP, `--fsdp`) averages is the global batch's. On one rank
nothing here talks to a process group, and a run is what it always was.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist

from cache_schemas.errors import G3VLAError


@dataclass(frozen=True)
class Ranks:
    rank: int = 0
    world: int = 1
    local_rank: int = 0  # the rank on this machine: which of its devices to use
    local_world: int = 1  # ranks on this machine: how its CPU cores are shared

    @property
    def is_main(self) -> bool:
        """Rank 0 logs, writes checkpoints and writes the policy."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def share(self, global_batch: int, accum: int) -> int:
        """Samples per micro-step on one rank; a global batch that does not divide is refused."""
        if global_batch % (self.world * accum):
            raise G3VLAError(f"batch size {global_batch} does not divide over {self.world} rank(s) x {accum} accumulation step(s)")
        return global_batch // (self.world * accum)

    def first_position(self, global_batch: int, accum: int, micro: int) -> int:
        """Position in the global batch of the first sample of micro-step `micro` on this rank."""
        return self.rank * (global_batch // self.world) + micro * self.share(global_batch, accum)


ONE_RANK = Ranks()


def ranks_from_env() -> Ranks:
    """What torchrun (or `--nproc`) tells a rank through its environment; one rank without it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return Ranks(
        rank=int(os.environ.get("RANK", "0")),
        world=world,
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        local_world=int(os.environ.get("LOCAL_WORLD_SIZE", str(world))),
    )


def rank_device(device: torch.device, ranks: Ranks) -> torch.device:
    """Each rank on a machine takes its own GPU (cuda:LOCAL_RANK); CPU ranks share the CPU."""
    if device.type != "cuda" or not ranks.distributed:
        return device
    if ranks.local_rank >= torch.cuda.device_count():
        raise G3VLAError(f"rank {ranks.rank} needs GPU {ranks.local_rank}, but this machine has {torch.cuda.device_count()}")
    torch.cuda.set_device(ranks.local_rank)
    return torch.device("cuda", ranks.local_rank)


def start_group(ranks: Ranks, device: torch.device) -> bool:
    """Join the process group (NCCL between GPUs, gloo between CPU processes), unless the launcher
    (Ray Train) already has; True when it was started here, and so is ended here."""
    if not ranks.distributed or dist.is_initialized():
        return False
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo", rank=ranks.rank, world_size=ranks.world)
    return True


def end_group() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def all_sum(x: torch.Tensor) -> torch.Tensor:
    """x summed over the ranks (in place, returned); x itself on one rank."""
    if dist.is_initialized():
        dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return x


def barrier() -> None:
    if dist.is_initialized():
        dist.barrier()


def shard(policy: torch.nn.Module, units: list[torch.nn.Module]) -> None:
    """FSDP (torch's fully_shard), in place: each unit's parameters, gradients and optimiser state
    live in 1/W shards and are gathered for its forward and backward only. Once per run: a stage
    change only flips requires_grad, which FSDP follows per parameter."""
    from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method

    for unit in units:
        fully_shard(unit)
        for method in getattr(unit, "forward_methods", ()):  # a unit's entry points other than forward
            register_fsdp_forward_method(unit, method)
    fully_shard(policy)


def is_sharded(policy: torch.nn.Module) -> bool:
    from torch.distributed.fsdp import FSDPModule

    return isinstance(policy, FSDPModule)


def wrap(policy: torch.nn.Module, ranks: Ranks, device: torch.device) -> torch.nn.Module:
    """The module a stage steps: DDP over the parameters that train now, the sharded policy, or the
    policy itself. DDP is built per stage, because it registers its gradient hooks for the
    parameters that require a gradient when it is built, and a stage change changes which do."""
    if not ranks.distributed or is_sharded(policy):
        return policy
    return torch.nn.parallel.DistributedDataParallel(
        policy, device_ids=[device.index] if device.type == "cuda" else None, broadcast_buffers=False
    )


@contextmanager
def gradient_sync(model: torch.nn.Module, on: bool) -> Iterator[None]:
    """Inside, a backward pass all-reduces (DDP) or reduce-scatters (FSDP) its gradients only when
    `on`: the micro-steps of an accumulation leave them local until the last one."""
    if on or not dist.is_initialized():
        yield
    elif isinstance(model, torch.nn.parallel.DistributedDataParallel):
        with model.no_sync():
            yield
    else:
        model.set_requires_gradient_sync(False)
        try:
            yield
        finally:
            model.set_requires_gradient_sync(True)


def local_tensor(x: torch.Tensor) -> torch.Tensor:
    """A sharded (DTensor) reduction as a plain tensor, every rank holding the whole value."""
    return x.full_tensor() if hasattr(x, "full_tensor") else x
