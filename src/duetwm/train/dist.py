"""Distributed setup for ``torchrun``: one process per device, DDP with NCCL on GPUs and gloo on CPUs.

``torchrun --nproc-per-node K -m duetwm.train ...`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the
rendezvous variables; :func:`setup` reads them. Without them the run is a single process and every
helper here is a no-op, so the trainer has one code path for 1 and N processes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist

from duetwm.errors import ConfigError


@dataclass
class DistEnv:
    """Where this process sits in the job.

    Attributes:
        rank / world_size / local_rank: as set by torchrun (0 / 1 / 0 for a single process).
        device: the device this process computes on.
        backend: ``nccl``, ``gloo`` or ``None`` (single process, no process group).
        owns_group: :func:`setup` created the process group, so :func:`teardown` destroys it.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        """Rank 0 logs, writes checkpoints and summaries."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.backend is not None


def resolve_device(device: str | None, local_rank: int = 0) -> torch.device:
    """``None``/``auto``: ``cuda:<local_rank>`` when CUDA is available, else CPU; otherwise as given."""
    if device in (None, "auto"):
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {device!r}: CUDA is not available on this machine")
        if dev.index is None:
            dev = torch.device(f"cuda:{local_rank}")
    return dev


def setup(device: str | None = None) -> DistEnv:
    """Initialise the process group if launched by torchrun (``WORLD_SIZE`` > 1), pick the device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world_size == 1:
        return DistEnv(device=dev)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    owns = not tdist.is_initialized()
    if owns:
        tdist.init_process_group(backend=backend, device_id=dev if dev.type == "cuda" else None)
    else:
        backend = tdist.get_backend()
    return DistEnv(
        rank=rank, world_size=world_size, local_rank=local_rank, device=dev, backend=backend, owns_group=owns
    )


def teardown(env: DistEnv) -> None:
    """Destroy the process group this module created (safe to call for single-process runs)."""
    if env.owns_group and tdist.is_initialized():
        tdist.destroy_process_group()


def barrier(env: DistEnv) -> None:
    if env.distributed:
        tdist.barrier()


def all_reduce_sum(t: torch.Tensor, env: DistEnv) -> torch.Tensor:
    """Sum ``t`` over ranks (in place, returned for chaining); identity for one process.

    NCCL only reduces CUDA tensors, so a CPU tensor makes a round trip through the rank's GPU.
    """
    if env.distributed:
        if env.backend == "nccl" and t.device.type != "cuda":
            buf = t.to(env.device)
            tdist.all_reduce(buf, op=tdist.ReduceOp.SUM)
            t.copy_(buf.cpu())
        else:
            tdist.all_reduce(t, op=tdist.ReduceOp.SUM)
    return t
