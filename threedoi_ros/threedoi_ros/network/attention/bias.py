"""SAM's decomposed relative-position bias (MViTv2): its two factors per query, and the one-hot
code of a key grid that turns their sum into a dot product.

For a query i and a key j on an h x w grid, bias[i, j] = q_i . R_h[row(i) - row(j)] +
q_i . R_w[col(i) - col(j)] = rel_h[i, row(j)] + rel_w[i, col(j)].
"""

from __future__ import annotations

import functools

import torch
from torch.nn import functional as F


def offset_tables(size: tuple[int, int], rel_pos_h: torch.Tensor, rel_pos_w: torch.Tensor) -> torch.Tensor:
    """The two position tables stacked, each with its rows in reverse order of offset.

    For an axis of n positions the checkpoint stores 2n - 1 rows, row o + n - 1 for the offset
    o = query minus key (no interpolation at the model's fixed input size); reversed, a query's
    offsets to the keys 0, 1, ... of its axis are consecutive rows.
    """
    for axis, n, table in (("h", size[0], rel_pos_h), ("w", size[1], rel_pos_w)):
        if table.shape[0] != 2 * n - 1:
            raise ValueError(f"relative position table rel_pos_{axis} has {table.shape[0]} rows, expected {2 * n - 1}")
    return torch.cat([rel_pos_h.flip(0), rel_pos_w.flip(0)])


def rel_pos_terms(
    q: torch.Tensor,
    rel_pos_h: torch.Tensor,
    rel_pos_w: torch.Tensor,
    size: tuple[int, int],
    keys: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two factors of the bias, per query on its grid.

    For queries q (B, heads, rows*cols, C), unscaled, on the top-left `size` = (rows, cols) of a key
    grid `keys` = (h, w) (the same grid by default), returns rel_h (B, heads, rows, cols, h) and
    rel_w (B, heads, rows, cols, w) with bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)].

    Both are strided views of one product of q with every table row (`offset_tables`): query i
    reads the run of rows that starts at its own row (column), so no per-offset table is expanded
    and q is not permuted.
    """
    rows, cols = size
    h, w = keys or size
    batch, heads, length, channels = q.shape
    tables = offset_tables((h, w), rel_pos_h, rel_pos_w).to(q.dtype)
    width = tables.shape[0]
    # q head by head (a view of the qkv projection's output) against both tables in one product:
    # products[head, b * length + i, o] = q_i . tables[o]
    products = torch.bmm(q.transpose(0, 1).reshape(heads, batch * length, channels), tables.T.expand(heads, -1, -1))
    per_batch, per_head = length * width, batch * length * width
    # rel_h[.., r, c, r'] = products[.., r * cols + c, (h - 1 - r) + r']: one row further, one offset back
    rel_h = products.as_strided((batch, heads, rows, cols, h), (per_batch, per_head, cols * width - 1, width, 1), h - 1)
    rel_w = products.as_strided(
        (batch, heads, rows, cols, w), (per_batch, per_head, cols * width, width - 1, 1), 2 * h - 1 + w - 1
    )
    return rel_h, rel_w


@functools.lru_cache(maxsize=8)
def position_code(h: int, w: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(h * w, h + w): for each token of an h x w grid, the one-hot codes of its row and column, so
    that [rel_h_i, rel_w_i] . code_j = bias[i, j].

    Built once per grid and dtype; callers only read it. Made outside inference mode, so a later
    call with autograd can use it."""
    with torch.inference_mode(False):
        token = torch.arange(h * w, device=device)
        return torch.cat([F.one_hot(token // w, h), F.one_hot(token % w, w)], dim=-1).to(dtype)
