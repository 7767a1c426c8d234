"""The package's own AMX attention kernel (csrc/biased_attention.cpp): softmax(q k^T / sqrt(d) +
bias) v in bf16 with the decomposed relative-position bias added as the logits are made.

torch's fused CPU kernel takes no such bias, so without this kernel the global blocks fold the
bias into wider heads (`folded`) and the windows attend with it as a mask (`masked`). setup.py
builds the kernel where it can (x86_64 Linux, torch importable); it is loaded only on CPUs with
AVX-512 and AMX, the only ones it was compiled for, and `status()` says whether it runs and, if
not, why. Design notes: docs/design/amx-kernel.md.
"""

from __future__ import annotations

import functools
import importlib.machinery
from pathlib import Path

import torch

_LIBRARY_STEM = "_biased_attention"


def _library() -> Path | None:
    """The built kernel: a shared library beside its source, in a folder that is no Python package,
    so nothing that walks the package's modules loads it on a CPU it was not compiled for."""
    here = Path(__file__).parent / "csrc"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = here / f"{_LIBRARY_STEM}{suffix}"
        if candidate.is_file():
            return candidate
    return None


@functools.lru_cache(maxsize=1)
def status() -> str:
    """'loaded', or why the kernel is not used (checked once per process)."""
    library = _library()
    if library is None:
        return "not built (setup.py builds it on x86_64 Linux with torch installed)"
    if torch.backends.cpu.get_cpu_capability() != "AVX512":
        return f"not loaded: the CPU lacks AVX-512 (torch reports {torch.backends.cpu.get_cpu_capability()})"
    try:
        torch.ops.load_library(str(library))
    except (OSError, RuntimeError) as error:
        return f"not loaded: {library.name}: {error}"
    if not torch.ops.threedoi.supported():
        return "not loaded: the CPU has no AMX for oneDNN's packed bf16 kernels"
    return "loaded"


def available() -> bool:
    return status() == "loaded"


def runs(dtype: torch.dtype, device: torch.device, head_dim: int, key_grid: tuple[int, int]) -> bool:
    """Whether the kernel takes attention in `dtype` on `device`, heads of `head_dim`, over an
    h x w grid of keys (exactly h * w keys: no spare ones)."""
    even_grid = key_grid[0] % 2 == 0 and key_grid[1] % 2 == 0
    return device.type == "cpu" and dtype == torch.bfloat16 and head_dim % 32 == 0 and even_grid and available()


def biased_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor
) -> torch.Tensor:
    """(B, heads, L, d) bf16 q and (B, heads, h * w, d) k, v with the factors of `rel_pos_terms`
    -> (B, heads, L, d), token-major in memory like the fused kernel's output."""
    if not available():
        raise RuntimeError(f"the AMX attention kernel is {status()}")
    return torch.ops.threedoi.biased_attention(q, k, v, rel_h, rel_w, q.shape[-1] ** -0.5)
