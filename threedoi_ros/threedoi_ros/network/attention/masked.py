"""The bias as an additive mask for torch's fused attention: exact in every dtype and on every
device, and the back-end for windows and for float32."""

from __future__ import annotations

import functools

import torch
from torch.nn import functional as F

from ..layers import records_grad
from .bias import position_code

# Query rows per fused-attention call: bounds the materialised mask to heads x 1024 x keys values
# (200 MB in float32 for a global block) instead of heads x 4096 x 4096.
QUERY_CHUNK = 1024

# What each query's terms are followed by in the mask product (`mask_code`): 1 against the keys'
# spare column, then zeros to a multiple of 4 columns (28 + 4 = 32 for a 14x14 window, a whole
# tile of the matrix units).
_SELECTOR = (1.0, 0.0, 0.0, 0.0)


def spare_keys(tokens: int, dtype: torch.dtype) -> int:
    """Zero keys to append after `tokens` keys so that their number is a multiple of 16 (the CPU
    kernel runs such lengths faster), where the mask is a product with `mask_code` (bf16/fp16).
    None in float32, whose broadcast mask builds the wider rows slower than the kernel gains."""
    return 0 if dtype in (torch.float32, torch.float64) else -tokens % 16


def masked_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor
) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + bias) v with the bias as a mask.

    q (B, heads, L, d) on the top-left rows x cols of the key grid; k, v (B, heads, h * w + spare,
    d), the keys after the grid's h * w (`spare_keys`) masked out; rel_h, rel_w as `rel_pos_terms`
    gives them. Long sequences build the mask a chunk of grid rows at a time into one buffer (a
    fresh one per chunk under autograd, where `out=` is not differentiable). A single call's
    token-major output is returned as it is.
    """
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    query_rows, query_cols = rel_h.shape[-3], rel_h.shape[-2]
    spare = k.shape[-2] - h * w
    code = None if q.dtype == torch.float32 else mask_code(h, w, spare, q.dtype, q.device)
    if q.shape[-2] <= QUERY_CHUNK:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=_bias(rel_h, rel_w, code, spare))
    out = torch.empty_like(q)
    chunk = max(1, QUERY_CHUNK // query_cols)
    buffer = _mask_buffer(rel_h, rel_w, chunk, spare) if code is None and not records_grad(rel_h, rel_w) else None
    for top in range(0, query_rows, chunk):
        rows = slice(top, min(top + chunk, query_rows))
        into = buffer[..., : rows.stop - rows.start, :, :] if buffer is not None else None
        bias = _bias(rel_h[..., rows, :, :], rel_w[..., rows, :, :], code, spare, into)
        queries = slice(rows.start * query_cols, rows.stop * query_cols)
        out[..., queries, :] = F.scaled_dot_product_attention(q[..., queries, :], k, v, attn_mask=bias)
    return out


def _mask_buffer(rel_h: torch.Tensor, rel_w: torch.Tensor, rows: int, spare: int) -> torch.Tensor:
    """(..., rows, query columns, h * w + spare) for the float32 mask of `rows` grid rows of
    queries against an h x w grid of keys, its spare keys' columns already -inf."""
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    buffer = rel_h.new_empty((*rel_h.shape[:-3], rows, rel_h.shape[-2], h * w + spare))
    buffer[..., h * w :] = float("-inf")
    return buffer


def _bias(
    rel_h: torch.Tensor, rel_w: torch.Tensor, code: torch.Tensor | None, spare: int, out: torch.Tensor | None = None
) -> torch.Tensor:
    """bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)] as an (..., queries, h * w + spare) mask for
    an h x w grid of keys, -inf for the spare keys.

    In float32 a broadcast sum (into `out` when given; under autograd a new tensor, the same bits).
    In bf16/fp16 the same sum as a product with the keys' `mask_code`, which gives identical bits
    (each entry adds exactly two terms, or -inf) and runs on the matrix units instead of a slow
    low-precision broadcast.
    """
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    if code is not None:
        selector = rel_h.new_tensor(_SELECTOR).expand(*rel_h.shape[:-1], len(_SELECTOR))
        return torch.cat([rel_h, rel_w, selector], dim=-1).flatten(-3, -2) @ code.T
    if records_grad(rel_h, rel_w):
        bias = (rel_h[..., :, None] + rel_w[..., None, :]).flatten(-2)
        if spare:
            bias = torch.cat([bias, bias.new_full((*bias.shape[:-1], spare), float("-inf"))], dim=-1)
        return bias.flatten(-3, -2)
    out = _mask_buffer(rel_h, rel_w, rel_h.shape[-3], spare) if out is None else out
    torch.add(rel_h[..., :, None], rel_w[..., None, :], out=out[..., : h * w].unflatten(-1, (h, w)))
    return out.flatten(-3, -2)


@functools.lru_cache(maxsize=8)
def mask_code(h: int, w: int, spare: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(h * w + spare, h + w + 4): `position_code` for the grid's keys, then for `spare` keys after
    them a row that is -inf in the column the `_SELECTOR` picks; zeros elsewhere."""
    with torch.inference_mode(False):
        code = torch.zeros((h * w + spare, h + w + len(_SELECTOR)), dtype=dtype, device=device)
        code[: h * w, : h + w] = position_code(h, w, dtype, device)
        code[h * w :, h + w] = float("-inf")
        return code
