"""The package's own CPU attention kernels (csrc/): softmax(q k^T / sqrt(d) + bias) v in bf16 with
the decomposed relative-position bias added as the logits are made.

One algorithm (csrc/biased_attention.h), two sets of matrix units: AMX tiles
(csrc/biased_attention.cpp) and AVX-512-BF16 dot products (csrc/biased_attention_avx512.cpp).
torch's fused CPU kernel takes no such bias, so without them the global blocks fold the bias into
wider heads (`folded`) and the windows attend with it as a mask (`masked`). setup.py builds both
where it can (x86_64 Linux, torch importable); each is loaded only on a CPU with what it was
compiled for, and `status()` says whether it runs and, if not, why. Design notes:
docs/design/amx-kernel.md.
"""

from __future__ import annotations

import functools
import importlib.machinery
from dataclasses import dataclass
from pathlib import Path

import torch


@dataclass(frozen=True)
class CpuKernel:
    """One build of the kernel: its library, the torch.ops namespace it registers, and the
    instructions its products need (for the status line)."""

    name: str  # as `attention.select` and `describe()` report it
    library: str  # the shared library's stem beside its source
    namespace: str
    needs: str

    def status(self) -> str:
        """'loaded', or why the kernel is not used (checked once per process)."""
        return _status(self)

    def available(self) -> bool:
        return self.status() == "loaded"

    def runs(self, dtype: torch.dtype, device: torch.device, head_dim: int, key_grid: tuple[int, int]) -> bool:
        """Whether the kernel takes attention in `dtype` on `device`, heads of `head_dim`, over an
        h x w grid of keys (exactly h * w keys: no spare ones)."""
        shape = head_dim % 32 == 0 and key_grid[0] % 2 == 0 and key_grid[1] % 2 == 0
        return device.type == "cpu" and dtype == torch.bfloat16 and shape and self.available()

    def attend(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor
    ) -> torch.Tensor:
        """(B, heads, L, d) bf16 q and (B, heads, h * w, d) k, v with the factors of `rel_pos_terms`
        -> (B, heads, L, d), token-major in memory like the fused kernel's output."""
        if not self.available():
            raise RuntimeError(f"the {self.name} is {self.status()}")
        return getattr(torch.ops, self.namespace).biased_attention(q, k, v, rel_h, rel_w, q.shape[-1] ** -0.5)


AMX = CpuKernel("AMX kernel", "_biased_attention", "threedoi", "AMX")
AVX512_BF16 = CpuKernel("AVX-512-BF16 kernel", "_biased_attention_avx512", "threedoi_avx512", "AVX512-BF16")
KERNELS = (AMX, AVX512_BF16)  # in order of preference: AMX's tiles are the faster units


def _library(stem: str) -> Path | None:
    """A built kernel: a shared library beside its source, in a folder that is no Python package,
    so nothing that walks the package's modules loads it on a CPU it was not compiled for."""
    here = Path(__file__).parent / "csrc"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = here / f"{stem}{suffix}"
        if candidate.is_file():
            return candidate
    return None


@functools.cache
def _status(kernel: CpuKernel) -> str:
    library = _library(kernel.library)
    if library is None:
        return "not built (setup.py builds it on x86_64 Linux with torch installed)"
    # Both files are compiled for AVX-512 throughout; torch's capability honours ATEN_CPU_CAPABILITY.
    capability = torch.backends.cpu.get_cpu_capability()
    if capability != "AVX512":
        return f"not loaded: the CPU lacks AVX-512 (torch reports {capability})"
    try:
        torch.ops.load_library(str(library))
    except (OSError, RuntimeError) as error:
        return f"not loaded: {library.name}: {error}"
    if not getattr(torch.ops, kernel.namespace).supported():
        return f"not loaded: the CPU has no {kernel.needs}"
    return "loaded"


def kernel_for(dtype: torch.dtype, device: torch.device, head_dim: int, key_grid: tuple[int, int]) -> CpuKernel | None:
    """The preferred kernel that takes this attention, if any (see `CpuKernel.runs`)."""
    return next((kernel for kernel in KERNELS if kernel.runs(dtype, device, head_dim, key_grid)), None)


def loaded() -> CpuKernel | None:
    """The preferred kernel that loaded on this CPU, if any."""
    return next((kernel for kernel in KERNELS if kernel.available()), None)
