"""Attention with SAM's decomposed relative-position bias, behind one selection point.

`select` picks the back-end for a block from what it computes (dtype, device, head size, key grid,
query count) and says what key layout it needs; every back-end computes the same
softmax(q k^T / sqrt(d) + bias) v:

| back-end             | where                                                  | key layout                     |
| -------------------- | ------------------------------------------------------ | ------------------------------ |
| AMX kernel           | bf16 on a CPU with AMX (`cpu_kernels.AMX.status()`)    | exactly the grid's h * w       |
| AVX-512-BF16 kernel  | bf16 on a CPU with AVX512-BF16 and no AMX              | exactly the grid's h * w       |
| folded by quadrants  | bf16/fp16 on a CPU, more than 1024 queries             | the grid's h * w               |
| folded               | bf16/fp16 elsewhere, more than 1024 queries            | the grid's h * w               |
| masked               | float32 (the exact path), and short sequences          | h * w, then `spare_keys` zeros |

Design notes and the invariants that make each one exact: docs/design/fast-path.md.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import torch

from . import cpu_kernels
from .bias import rel_pos_terms
from .folded import FUSED_CPU_ATTENTION, folded_attention
from .masked import masked_attention, spare_keys

# Above this many queries the low-precision path folds the bias into the heads: a global block's
# mask would be heads x 4096 x 4096, while a window's mask is small and cheaper than wider heads.
FOLD_MIN_LENGTH = 1024

Attend = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class Backend:
    """One way to compute biased attention: `attend(q, k, v, rel_h, rel_w)` with q (B, heads, L, d),
    k and v (B, heads, h * w + spare_keys, d) and the factors of `rel_pos_terms`; the output is
    (B, heads, L, d), possibly token-major in memory."""

    name: str
    spare_keys: int  # zero keys the caller appends after the grid's keys (masked out)
    attend: Attend


def select(dtype: torch.dtype, device: torch.device, head_dim: int, key_grid: tuple[int, int], queries: int) -> Backend:
    """The back-end for `queries` queries of `head_dim` against an h x w `key_grid` of keys."""
    h, w = key_grid
    kernel = cpu_kernels.kernel_for(dtype, device, head_dim, key_grid)
    if kernel is not None:
        return Backend(kernel.name, 0, kernel.attend)
    if dtype != torch.float32 and queries > FOLD_MIN_LENGTH:
        if device.type == "cpu" and FUSED_CPU_ATTENTION is not None and h % 2 == 0 and w % 2 == 0:
            return Backend("folded by quadrants", 0, functools.partial(folded_attention, quadrants=True))
        return Backend("folded", 0, folded_attention)
    return Backend("masked", spare_keys(h * w, dtype), masked_attention)


__all__ = ["Backend", "FOLD_MIN_LENGTH", "rel_pos_terms", "select"]
