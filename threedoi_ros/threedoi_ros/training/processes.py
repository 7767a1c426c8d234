"""The processes of one run: a single one, or those torchrun starts (PyTorch distributed: gloo on
CPUs, NCCL on GPUs), which split each optimizer step's loss groups between them.

Each process normalises its loss over its own groups' images, as the authors' processes did
(docs/training.md, quirk Q8); their gradients are summed with every loss already divided by the
step's group count, so a step equals one process computing all the groups and averaging them.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import distributed as dist


@dataclass(frozen=True)
class Processes:
    """This process's rank among `world` processes (`local_rank` on its machine)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Whether this process writes the run's files and validates."""
        return self.rank == 0

    @classmethod
    def from_environment(cls, device: str) -> Processes:
        """One process, or torchrun's (WORLD_SIZE > 1): joins their group on first use."""
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            return cls()
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        return cls(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))

    def device(self, device: str) -> torch.device:
        """`device`, with each process on its own GPU when several share a machine."""
        if self.world > 1 and device == "cuda":
            return torch.device("cuda", self.local_rank)
        return torch.device(device)

    def share(self, groups: Sequence[list[int]]) -> list[list[int]]:
        """This process's consecutive share of a step's loss groups (possibly none)."""
        per_process = -(-len(groups) // self.world)
        return list(groups[self.rank * per_process : (self.rank + 1) * per_process])

    def sum_gradients(self, params: Sequence[torch.Tensor]) -> None:
        """Sum the gradients of `params` over the processes, in place. A parameter that no process
        reached keeps no gradient (AdamW then skips it, as it would in one process)."""
        if self.world == 1:
            return
        reached = torch.tensor([p.grad is not None for p in params], dtype=torch.int32, device=params[0].device)
        dist.all_reduce(reached, op=dist.ReduceOp.MAX)
        chosen = [p for p, r in zip(params, reached.tolist()) if r]
        for p in chosen:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in chosen])
        dist.all_reduce(flat)
        offset = 0
        for p in chosen:
            p.grad.copy_(flat[offset : offset + p.numel()].view_as(p))
            offset += p.numel()

    def sum_values(self, values: Sequence[float], device: torch.device) -> list[float]:
        """Each value summed over the processes (float64)."""
        if self.world == 1:
            return list(values)
        tensor = torch.tensor(values, dtype=torch.float64, device=device)
        dist.all_reduce(tensor)
        return tensor.tolist()

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()
