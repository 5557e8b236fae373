"""Data-parallel training over several processes (``torchrun``, DistributedDataParallel).

``torchrun --nproc-per-node N $(which pf) train ...`` starts N copies of `pf train`; each reads
its place from the environment torchrun sets (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``LOCAL_WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``) and joins one process group: gloo on
the CPU, NCCL when training on CUDA (each process on ``cuda:LOCAL_RANK``). Without those
variables (or with ``WORLD_SIZE=1``) nothing here is used and training is one plain process.

How N processes stay the run one process would make:

- The global batch is ``TrainConfig.batch_size`` whatever N; each process takes B/N of it. Every
  process draws the same global batch indices from the same seeded generator (the one-process
  sampling stream) and keeps its own contiguous slice (``EpisodeWindows.sample``'s ``shard``):
  disjoint shards, the same windows per step, the same number of steps and the same schedule.
- The loss is a mean over windows, so the mean of the N shard losses is the global batch's loss
  and DDP's gradient average is its gradient; clipping and AdamW then act on identical
  gradients in every process, and the replicas stay identical.
- Only rank 0 validates, writes checkpoints, ``log.jsonl`` and the loss plot and shows the
  progress bar; the others wait for its decision (continue or stop) after every epoch.
- Checkpoints hold the bare network's ``state_dict`` (no ``module.`` prefixes): a checkpoint of
  N processes is one of one process, and either resumes the other.

Dropout (0 in every preset) is the one difference: each process draws its own masks for its
shard, so with dropout > 0 the runs agree in distribution, not bit for bit.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import os
from collections.abc import Mapping

import torch
from torch import nn

log = logging.getLogger(__name__)

#: how long a process waits in a collective (e.g. for rank 0's validation) before failing
TIMEOUT = dt.timedelta(minutes=30)


@dataclasses.dataclass(frozen=True)
class Replicas:
    """Where this process stands among the training processes (one process: the defaults).

    Attributes:
        rank: this process's global rank; rank 0 validates and writes.
        world_size: number of processes.
        local_rank: rank on this machine (selects ``cuda:LOCAL_RANK``).
        local_world_size: processes on this machine (they share its cores).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    def __post_init__(self) -> None:
        if self.world_size < 1:
            raise ValueError(f"world_size must be >= 1, got {self.world_size}")
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank must be in [0, {self.world_size}), got {self.rank}")
        if not 1 <= self.local_world_size <= self.world_size:
            raise ValueError(f"local_world_size must be in [1, {self.world_size}], got {self.local_world_size}")
        if not 0 <= self.local_rank < self.local_world_size:
            raise ValueError(f"local_rank must be in [0, {self.local_world_size}), got {self.local_rank}")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def shard(self) -> tuple[int, int]:
        """``(rank, world_size)``: which slice of each global batch this process trains on."""
        return self.rank, self.world_size

    def local_batch(self, batch_size: int) -> int:
        """This process's windows per step of a global batch of ``batch_size``.

        Raises:
            ValueError: ``batch_size`` is not a multiple of the number of processes.
        """
        if batch_size % self.world_size:
            raise ValueError(f"batch_size {batch_size} does not split over {self.world_size} processes; "
                             f"pass a multiple of {self.world_size}")
        return batch_size // self.world_size

    def default_threads(self) -> int:
        """torch threads per process so that all processes on this machine fit its cores."""
        return max(1, available_cores() // self.local_world_size)

    def mean(self, value: torch.Tensor) -> float:
        """The mean of a scalar over all processes (the global batch's loss), as a float."""
        if not self.enabled:
            return float(value)
        buf = value.detach().reshape(1).clone()
        torch.distributed.all_reduce(buf, op=torch.distributed.ReduceOp.SUM)
        return float(buf) / self.world_size

    def total(self, value: float, device: torch.device | str = "cpu") -> float:
        """The sum of a float over all processes."""
        if not self.enabled:
            return value
        buf = torch.tensor([value], dtype=torch.float64, device=device)
        torch.distributed.all_reduce(buf, op=torch.distributed.ReduceOp.SUM)
        return float(buf)

    def agree(self, flag: bool, device: torch.device | str = "cpu") -> bool:
        """Rank 0's ``flag`` in every process; also a barrier (the others wait for rank 0)."""
        if not self.enabled:
            return flag
        buf = torch.tensor([int(flag)], dtype=torch.int32, device=device)
        torch.distributed.broadcast(buf, src=0)
        return bool(buf.item())

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def from_env(environ: Mapping[str, str] | None = None) -> Replicas:
    """The ``Replicas`` that torchrun's environment describes (one process when it is absent).

    Raises:
        ValueError: ``WORLD_SIZE`` > 1 without ``RANK``, or values out of range.
    """
    env = os.environ if environ is None else environ
    world = int(env.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Replicas()
    if "RANK" not in env:
        raise ValueError(f"WORLD_SIZE={world} but no RANK: start the processes with torchrun")
    return Replicas(rank=int(env["RANK"]), world_size=world, local_rank=int(env.get("LOCAL_RANK", env["RANK"])),
                    local_world_size=int(env.get("LOCAL_WORLD_SIZE", world)))


def resolve_device(device: str, replicas: Replicas) -> torch.device:
    """The training device of this process: ``auto`` = CUDA if present; with several processes a
    bare ``cuda`` becomes ``cuda:LOCAL_RANK`` (one GPU per process).

    Raises:
        ValueError: CUDA asked for but absent, or a fixed ``cuda:I`` for several processes.
    """
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        if replicas.local_world_size > 1:
            if dev.index is not None:
                raise ValueError(f"device {device!r} names one GPU for {replicas.local_world_size} processes; "
                                 "pass --device cuda (each process takes cuda:LOCAL_RANK)")
            if replicas.local_rank >= torch.cuda.device_count():
                raise ValueError(f"{replicas.local_world_size} processes on this machine but "
                                 f"{torch.cuda.device_count()} GPUs")
            dev = torch.device("cuda", replicas.local_rank)
    return dev


def start(replicas: Replicas, device: torch.device) -> bool:
    """Join the process group (gloo on the CPU, NCCL on CUDA) unless it is up already.

    Rendezvous is torchrun's ``MASTER_ADDR``/``MASTER_PORT`` (``env://``). Processes other than
    rank 0 log warnings and errors only, so the log reads like one process's.

    Returns:
        True when this call started the group (the caller then ends it with ``stop``).
    """
    if not replicas.enabled or torch.distributed.is_initialized():
        return False
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.distributed.init_process_group(backend, rank=replicas.rank, world_size=replicas.world_size,
                                         timeout=TIMEOUT, device_id=device if device.type == "cuda" else None)
    if not replicas.is_main:
        logging.getLogger("services").setLevel(logging.WARNING)
    log.info("process group up: %d processes (%s), this is rank %d", replicas.world_size, backend, replicas.rank)
    return True


def stop() -> None:
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


class _RolloutForward(nn.Module):
    """``net.rollout`` as a module's ``forward``: DDP synchronises gradients of what runs through
    its forward (it arms the reducer there), and the k-step rollout is the whole forward pass."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net.rollout(*inputs)


class DistributedRollout(nn.parallel.DistributedDataParallel):
    """A network replicated over the process group, with the network's ``rollout`` signature.

    ``train_step`` calls ``rollout`` and ``parameters`` on it as on the bare network; checkpoints
    are made from ``network`` (the bare one), so they carry no ``module.`` prefixes.
    """

    def __init__(self, net: nn.Module, device: torch.device) -> None:
        super().__init__(_RolloutForward(net), device_ids=[device.index] if device.type == "cuda" else None)

    @property
    def network(self) -> nn.Module:
        return self.module.net

    def rollout(self, *inputs: torch.Tensor) -> torch.Tensor:
        """(B, k, N, 3) rollout of this process's shard; its backward averages the gradients."""
        return self(*inputs)


def replicate(net: nn.Module, replicas: Replicas, device: torch.device) -> nn.Module:
    """``net`` wrapped for DDP when there are several processes, else ``net`` itself."""
    return DistributedRollout(net, device) if replicas.enabled else net
