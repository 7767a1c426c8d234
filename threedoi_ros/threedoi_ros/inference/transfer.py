"""Device tensors to host arrays through one copy: on a GPU every output of a call crosses the bus
in a single transfer rather than one per tensor (each a synchronising copy of its own)."""

from __future__ import annotations

import numpy as np
import torch

# Each tensor's bytes start at a multiple of this in the packed buffer, so that every dtype can be
# viewed back in place.
_ALIGN = 64


def to_host(tensors: dict[str, torch.Tensor], pack: bool, pinned: bool = False) -> dict[str, np.ndarray]:
    """The tensors' values as numpy arrays, by name.

    `pack`: their bytes are laid out in one buffer on their device and copied to the host at once
    (into page-locked memory with `pinned`, which needs CUDA), then viewed back per tensor; the
    arrays share that host buffer, which is fresh per call. Without it each tensor is copied (or,
    on the CPU, viewed) on its own.
    """
    if not pack:
        return {name: t.detach().cpu().numpy() for name, t in tensors.items()}
    flat = {name: t.detach().contiguous().reshape(-1).view(torch.uint8) for name, t in tensors.items()}
    offsets, total = {}, 0
    for name, data in flat.items():
        offsets[name] = total
        total += -(-data.numel() // _ALIGN) * _ALIGN
    device = next(iter(tensors.values())).device
    packed = torch.empty(total, dtype=torch.uint8, device=device)
    for name, data in flat.items():
        packed[offsets[name] : offsets[name] + data.numel()].copy_(data)
    host = torch.empty(total, dtype=torch.uint8, pin_memory=pinned)
    host.copy_(packed, non_blocking=pinned)
    if pinned:
        torch.cuda.current_stream(device).synchronize()
    return {
        name: host[offsets[name] : offsets[name] + flat[name].numel()].view(t.dtype).view(t.shape).numpy()
        for name, t in tensors.items()
    }
