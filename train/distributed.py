"""Data-parallel training across processes: torchrun, gloo, DistributedDataParallel.

Launched by `torchrun --nproc_per_node N ...` (the environment then holds
WORLD_SIZE > 1, RANK, LOCAL_RANK, MASTER_ADDR/PORT), the trainer joins a
gloo process group (works on CPU; the model and batches stay where the task puts them),
wraps the model in DistributedDataParallel, and every rank draws its own
disjoint share of each step's clips from the same deterministic order. Only
rank 0 writes logs, checkpoints and the progress bar. At the end every rank
hashes its parameters (`parameter_checksum`) and the hashes are compared: DDP
keeps replicas bitwise identical, so any difference is a bug (a parameter
outside DDP, a rank-dependent update) and raises.

Without torchrun (WORLD_SIZE unset or 1) everything here is a no-op and the
context is rank 0 of 1.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from ponymitsuba.errors import PonymitsubaError

__all__ = ["DistributedContext", "RanksDisagreeError", "check_checksums_agree", "parameter_checksum", "unwrap"]


class RanksDisagreeError(PonymitsubaError, RuntimeError):
    """The ranks' model replicas differ at the end of a distributed run."""


@dataclass
class DistributedContext:
    """This process's place in the run: rank `rank` of `world_size`."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False
    """This context created the process group (and so destroys it on `close`)."""

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_environment(cls) -> DistributedContext:
        """Join the torchrun process group when WORLD_SIZE > 1; otherwise a single process."""
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls()
        owns = False
        if not dist.is_initialized():
            dist.init_process_group("gloo")
            owns = True
        return cls(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")), owns_group=owns)

    def close(self) -> None:
        if self.owns_group and dist.is_initialized():
            # Every rank reaches the end before any tears its gloo pairs down: a rank that destroyed the
            # group while its peer was still in the last collective aborted it (SIGABRT, "terminate called
            # without an active exception"), seen once under heavy load.
            import gc

            gc.collect()  # drop the DDP reducer (it holds the group) before the group goes
            dist.barrier()
            dist.destroy_process_group()
            self.owns_group = False

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """The model, in DistributedDataParallel when distributed (which broadcasts rank 0's weights)."""
        return DistributedDataParallel(model) if self.enabled else model

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def gather(self, obj) -> list:
        """Every rank's `obj` (picklable), in rank order, on every rank."""
        if not self.enabled:
            return [obj]
        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def step_status(self, nonfinite: bool, stop: bool, loss: float) -> tuple[bool, bool, float]:
        """(any rank non-finite, any rank asked to stop, loss averaged over ranks).

        One small all-reduce per step keeps every rank on the same decision: a rank that
        stopped alone would leave the others waiting in DDP's gradient all-reduce for ever.
        """
        if not self.enabled:
            return nonfinite, stop, loss
        status = torch.tensor([float(nonfinite), float(stop), 0.0 if nonfinite else loss], dtype=torch.float64)
        dist.all_reduce(status)
        return bool(status[0] > 0), bool(status[1] > 0), float(status[2]) / self.world_size


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The model inside a DistributedDataParallel wrapper (the model itself otherwise)."""
    return model.module if isinstance(model, DistributedDataParallel) else model


def parameter_checksum(model: torch.nn.Module) -> str:
    """SHA-256 of the exact bytes of every parameter and buffer (names, dtypes and shapes included).

    The same for a model and its DDP wrapper; differs for any change of any bit.
    """
    digest = hashlib.sha256()
    for name, tensor in sorted(unwrap(model).state_dict().items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def check_checksums_agree(checksums: list[str]) -> None:
    """Raise RanksDisagreeError unless every rank's checksum is rank 0's."""
    differing = [rank for rank, checksum in enumerate(checksums) if checksum != checksums[0]]
    if differing:
        raise RanksDisagreeError(
            f"model replicas differ at the end of training: rank(s) {differing} do not match rank 0 "
            f"({', '.join(f'rank {r}: {c[:12]}' for r, c in enumerate(checksums))})"
        )
