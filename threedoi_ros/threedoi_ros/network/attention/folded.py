"""The bias folded into the dot product, so that torch's fused kernel runs without any mask: the
fast path's back-end for long (global) sequences where the AMX kernel does not run."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from ..layers import records_grad
from .bias import position_code

# The CPU fused kernel called directly, for the log-sum-exp it returns beside the output.
FUSED_CPU_ATTENTION = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)


def folded_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor, quadrants: bool = False
) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + bias) v for (B, heads, h * w, d) q, k, v on an h x w grid.

    bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)] is the dot product of [rel_h_i, rel_w_i] with
    the one-hot code of key j's row and column, so q' = [q, rel_h, rel_w] against
    k' = [k, sqrt(d) one-hot] at the kernel's scale 1 / sqrt(d) gives the biased logits (q is
    copied, not multiplied; with d = 64 both scalings are powers of two, so the logits are bit for
    bit those of [q / sqrt(d), rel_h, rel_w] against [k, one-hot] at scale 1). v is zero-padded to
    the same width because the fused CPU kernel needs one head size.

    With `quadrants` (CPU, even grid sides), each quadrant of the key grid is attended in turn: its
    code is half as wide, so the heads widen by h/2 + w/2 instead of h + w, and the four partial
    softmaxes merge exactly by their log-sum-exp, which only the CPU kernel returns.
    """
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    rows, cols = (h // 2, w // 2) if quadrants else (h, w)
    dim = q.shape[-1]
    lead = q.shape[:-2]
    width = dim + rows + cols
    # Each part written once into place.
    q_folded = q.new_empty((*lead, q.shape[-2], width))
    q_folded[..., :dim] = q
    q_grid = q_folded.unflatten(-2, (h, w))
    k_grid, v_grid = k.unflatten(-2, (h, w)), v.unflatten(-2, (h, w))
    k_folded = k.new_empty((*lead, rows, cols, width))
    k_folded[..., dim:] = position_code(rows, cols, q.dtype, q.device).view(rows, cols, -1) * dim**0.5
    v_padded = v.new_zeros((*lead, rows, cols, width))
    parts = []
    # Quadrants in turn around the grid, so that each one after the first shares its rows or its
    # columns with the one before and only the other half of q's fold is rewritten.
    order = [(0, 0), (0, cols), (rows, cols), (rows, 0)] if quadrants else [(0, 0)]
    for i, (top, left) in enumerate(order):
        if i == 0 or top != order[i - 1][0]:
            q_grid[..., dim : dim + rows] = rel_h[..., top : top + rows]
        if i == 0 or left != order[i - 1][1]:
            q_grid[..., dim + rows :] = rel_w[..., left : left + cols]
        k_folded[..., :dim] = k_grid[..., top : top + rows, left : left + cols, :]
        v_padded[..., :dim] = v_grid[..., top : top + rows, left : left + cols, :]
        keys, values = k_folded.flatten(-3, -2), v_padded.flatten(-3, -2)
        if not quadrants:  # the whole grid at once
            return F.scaled_dot_product_attention(q_folded, keys, values, scale=dim**-0.5)[..., :dim]
        out, log_sum = FUSED_CPU_ATTENTION(q_folded, keys, values, scale=dim**-0.5)[:2]
        parts.append((out[..., :dim], log_sum))
    return _merge_softmaxes(parts)


def _merge_softmaxes(parts: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """One attention output from (output, log-sum-exp) pairs over disjoint sets of keys.

    Each part's share of the whole softmax is its exp(log-sum-exp), normalised in at least
    float32; the weighted sum runs in the parts' own dtype, one rounding per part. The result is
    token-major like the kernel's own output, so that the heads' concatenation after it is a view
    (under autograd, where `out=` is not differentiable, a plain sum).
    """
    first = parts[0][0]
    batch, heads, length, dim = first.shape
    log_sums = torch.stack([log_sum for _, log_sum in parts])
    shares = torch.softmax(log_sums.to(torch.promote_types(log_sums.dtype, torch.float32)), dim=0)
    shares = shares.to(first.dtype).unsqueeze(-1)
    if records_grad(first, log_sums):
        return sum(out * share for (out, _), share in zip(parts, shares))
    merged = first.new_empty((batch, length, heads, dim)).transpose(1, 2)
    torch.mul(first, shares[0], out=merged)
    for (out, _), share in zip(parts[1:], shares[1:]):
        merged.addcmul_(out, share)
    return merged
