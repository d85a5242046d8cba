"""One training run over several processes: ``torchrun --nproc-per-node N -m cli.main ...``.

torchrun starts N copies of the same command and tells each its place through the environment
(``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``). :class:`Ranks`
reads it. Without torchrun (or with ``WORLD_SIZE=1``) every method is a no-op that returns its
input, so a single-process run executes exactly the code it always did.

With several processes: gloo on the CPU, NCCL on CUDA with ``LOCAL_RANK`` picking the GPU;
gradients are averaged by ``DistributedDataParallel``; rank 0 alone writes to the run directory.
Every collective below must be called by all ranks at the same point, never from rank-0-only
code (that would wait forever for the others).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {value!r}") from None


@dataclass(frozen=True)
class Ranks:
    """This process's place among the processes of one run (torchrun's environment)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> Ranks:
        ranks = cls(_env_int("WORLD_SIZE", 1), _env_int("RANK", 0), _env_int("LOCAL_RANK", 0))
        if ranks.world_size < 1 or not 0 <= ranks.rank < ranks.world_size:
            raise ValueError(f"RANK {ranks.rank} and WORLD_SIZE {ranks.world_size} do not fit "
                             "together (torchrun sets both)")
        return ranks

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes logs, checkpoints and results."""
        return self.rank == 0

    def device(self, device: torch.device) -> torch.device:
        """This rank's device: under torchrun a CUDA device is the GPU of ``LOCAL_RANK``."""
        if not self.distributed or device.type != "cuda":
            return device
        if device.index is not None:
            raise ValueError(f"--device {device} names one GPU for all {self.world_size} "
                             "processes; under torchrun pass --device cuda (or auto): each "
                             "process takes the GPU of its LOCAL_RANK")
        if self.local_rank >= torch.cuda.device_count():
            raise ValueError(f"LOCAL_RANK {self.local_rank} but only "
                             f"{torch.cuda.device_count()} GPUs here: start at most that many "
                             "processes per node")
        return torch.device("cuda", self.local_rank)

    @contextmanager
    def group(self, device: torch.device) -> Iterator[Ranks]:
        """The process group for the duration of a run, destroyed at its end, also on error.

        A group already started by the caller is used and left alone."""
        if not self.distributed or dist.is_initialized():
            yield self
            return
        cuda = device.type == "cuda"
        if cuda:
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if cuda else "gloo", rank=self.rank,
                                world_size=self.world_size, device_id=device if cuda else None)
        try:
            yield self
        finally:
            dist.destroy_process_group()

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def wrap(self, module: nn.Module, device: torch.device) -> nn.Module:
        """``module`` in DistributedDataParallel (gradients averaged over the ranks during
        backward, rank 0's weights broadcast once here); the module itself when alone."""
        if not self.distributed:
            return module
        from torch.nn.parallel import DistributedDataParallel

        # no buffer changes during training (normalisation statistics, RoPE tables): do not
        # broadcast them before every forward
        return DistributedDataParallel(
            module, device_ids=[device.index] if device.type == "cuda" else None,
            broadcast_buffers=False)

    def mean(self, values: dict[str, float], device: torch.device) -> dict[str, float]:
        """Each value averaged over the ranks (the same keys on every rank)."""
        if not self.distributed:
            return values
        keys = list(values)
        total = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64,
                             device=device)
        dist.all_reduce(total)  # SUM: gloo has no AVG
        return {k: float(v) / self.world_size for k, v in zip(keys, total.tolist(), strict=True)}

    def gather(self, obj: object) -> list | None:
        """Every rank's ``obj`` (picklable) as a list on rank 0; None on the others."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size if self.main else None
        dist.gather_object(obj, out, dst=0)
        return out

    def numpy_rng(self, seed: int) -> np.random.Generator:
        """The data sampler's generator: ``seed`` alone when single (as ever), else a stream of
        its own per rank, derived from (seed, rank) so that ranks draw different contexts."""
        if not self.distributed:
            return np.random.default_rng(seed)
        return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(self.rank,)))

    def torch_seed(self, seed: int) -> int:
        """A per-rank torch seed from (seed, rank), for the ELBO's sampling noise."""
        sequence = np.random.SeedSequence(seed, spawn_key=(self.rank,))
        return int(sequence.generate_state(1, np.uint64)[0] >> np.uint64(1))


def is_main_process() -> bool:
    """True unless this is a torchrun worker of rank > 0 (which prints nothing of its own)."""
    return _env_int("RANK", 0) == 0


def weights_digest(module: nn.Module) -> str:
    """sha256 of a module's state (names and exact bytes): equal digests, equal weights."""
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()
