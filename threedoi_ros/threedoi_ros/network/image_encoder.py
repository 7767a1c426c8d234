"""SAM's ViT image encoder (ViTDet backbone): windowed and global attention with decomposed
relative-position bias, then a convolutional neck down to 256 channels.

Module and parameter names follow the released checkpoint (`image_encoder.*`).
"""

from __future__ import annotations

import functools

import torch
from torch import nn
from torch.nn import functional as F

from . import amx_attention
from .config import EncoderConfig
from .layers import LayerNorm2d, MLPBlock, linear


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
    q: torch.Tensor, rel_pos_h: torch.Tensor, rel_pos_w: torch.Tensor, size: tuple[int, int], keys: tuple[int, int] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The two factors of the decomposed relative-position bias (MViTv2/SAM), per query on its grid.

    For queries q (B, heads, rows*cols, C), unscaled, on the top-left `size` = (rows, cols) of a key
    grid `keys` = (h, w) (the same grid by default), returns rel_h (B, heads, rows, cols, h) and
    rel_w (B, heads, rows, cols, w) with bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)], that is
    q_i . R_h[row(i) - row(j)] + q_i . R_w[col(i) - col(j)].

    Both are strided views of one product of q with every table row (`offset_tables`): query i
    reads the run of rows that starts at its own row (column), so no per-offset table is expanded
    and q is not permuted. For a windowed bf16 block this builds the mask about 1 ms sooner (3.9
    against 4.9 ms, paired runs); for a global one it costs the same.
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
    rel_w = products.as_strided((batch, heads, rows, cols, w), (per_batch, per_head, cols * width, width - 1, 1), 2 * h - 1 + w - 1)
    return rel_h, rel_w


# Query rows per fused-attention call in global blocks: bounds the materialised bias to
# heads x 1024 x 4096 values (200 MB in fp32) instead of the authors' heads x 4096 x 4096.
QUERY_CHUNK = 1024


def biased_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + bias) v for (B, heads, L, d) tensors and the decomposed bias.

    Exact forms; which is faster depends on the arithmetic and the length (measured on AMX, per
    block: global fp32 masked 0.38 s, folded 0.61 s; global bf16 masked 0.19 s, folded 0.12 s,
    folded by quadrants 0.11 s, the package's AMX kernel 0.07 s; 14x14 windows bf16 masked 15 to
    16 ms, folded 30 ms, the AMX kernel 11 ms). Folding by quadrants needs the CPU kernel's
    log-sum-exp and a grid of even sides. The AMX kernel takes no spare keys (`spare_keys`): any
    after the key grid are dropped.
    """
    if amx_attention.runs(q.dtype, q.device, q.shape[-1], (rel_h.shape[-1], rel_w.shape[-1])):
        keys = rel_h.shape[-1] * rel_w.shape[-1]
        return amx_attention.biased_attention(q, k[..., :keys, :], v[..., :keys, :], rel_h, rel_w)
    if q.dtype != torch.float32 and q.shape[-2] > FOLD_MIN_LENGTH:
        quadrants = q.device.type == "cpu" and _FUSED_CPU_ATTENTION is not None and rel_h.shape[-1] % 2 == 0 and rel_w.shape[-1] % 2 == 0
        return folded_attention(q, k, v, rel_h, rel_w, quadrants)
    return masked_attention(q, k, v, rel_h, rel_w)


# The fast path folds the bias into q and k for global attention only (4096 tokens), where the
# mask would be heads x 4096 x 4096; a 14x14 window's mask is small and cheaper than the wider heads.
FOLD_MIN_LENGTH = 1024


def masked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor) -> torch.Tensor:
    """The bias as an additive mask; for long sequences built a chunk of grid rows at a time into
    one buffer. Keys after the key grid's h * w (`spare_keys`) are masked out. A window's mask is
    small, and its single call's token-major output is returned as it is (copying it cost 0.6 ms
    per block)."""
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    query_rows, query_cols = rel_h.shape[-3], rel_h.shape[-2]
    spare = k.shape[-2] - h * w
    code = None if q.dtype == torch.float32 else mask_code(h, w, spare, q.dtype, q.device)
    if q.shape[-2] <= QUERY_CHUNK:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=_bias(rel_h, rel_w, code, spare))
    out = torch.empty_like(q)
    chunk = max(1, QUERY_CHUNK // query_cols)
    buffer = _mask_buffer(rel_h, rel_w, chunk, spare) if code is None else None
    for top in range(0, query_rows, chunk):
        rows = slice(top, min(top + chunk, query_rows))
        into = buffer[..., : rows.stop - rows.start, :, :] if buffer is not None else None
        bias = _bias(rel_h[..., rows, :, :], rel_w[..., rows, :, :], code, spare, into)
        queries = slice(rows.start * query_cols, rows.stop * query_cols)
        out[..., queries, :] = F.scaled_dot_product_attention(q[..., queries, :], k, v, attn_mask=bias)
    return out


def spare_keys(tokens: int, dtype: torch.dtype) -> int:
    """Keys to append to a window of `tokens` so that their number is a multiple of 16, where the
    mask is a product with `mask_code` (bf16/fp16): the CPU kernel runs such lengths faster (196 ->
    208 keys per 14x14 window: 9.7 against 8.0 ms per bf16 block). Zeros, and masked out. None in
    float32, whose broadcast mask builds the wider rows slower than the kernel gains (a windowed
    block 6 ms slower)."""
    return 0 if dtype in (torch.float32, torch.float64) else -tokens % 16


def _mask_buffer(rel_h: torch.Tensor, rel_w: torch.Tensor, rows: int, spare: int) -> torch.Tensor:
    """(..., rows, query columns, h * w + spare) for the float32 mask of `rows` grid rows of
    queries against an h x w grid of keys, its spare keys' columns already -inf."""
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    buffer = rel_h.new_empty((*rel_h.shape[:-3], rows, rel_h.shape[-2], h * w + spare))
    buffer[..., h * w :] = float("-inf")
    return buffer


def _bias(rel_h: torch.Tensor, rel_w: torch.Tensor, code: torch.Tensor | None, spare: int, out: torch.Tensor | None = None) -> torch.Tensor:
    """bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)] as an (..., queries, h * w + spare) mask for
    an h x w grid of keys, from the factors on the queries' grid (`rel_pos_terms`), -inf for the
    spare keys.

    In float32 a broadcast sum (into `out` when given); in bf16/fp16 that broadcast is ten times
    slower than the same sum as a product with the keys' `mask_code`, which gives identical bits
    (each entry adds exactly two terms, or -inf) on the matrix units.
    """
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    if code is not None:
        selector = rel_h.new_tensor(_SELECTOR).expand(*rel_h.shape[:-1], len(_SELECTOR))
        return torch.cat([rel_h, rel_w, selector], dim=-1).flatten(-3, -2) @ code.T
    out = _mask_buffer(rel_h, rel_w, rel_h.shape[-3], spare) if out is None else out
    torch.add(rel_h[..., :, None], rel_w[..., None, :], out=out[..., : h * w].unflatten(-1, (h, w)))
    return out.flatten(-3, -2)


@functools.lru_cache(maxsize=8)
def position_code(h: int, w: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(h * w, h + w): for each token of an h x w grid, the one-hot codes of its row and column.

    Built once per grid and dtype (2.7 ms for the 64 x 64 grid, 4 times per encoding otherwise);
    callers only read it. Made outside inference mode, so a later call with autograd can use it."""
    with torch.inference_mode(False):
        token = torch.arange(h * w, device=device)
        return torch.cat([F.one_hot(token // w, h), F.one_hot(token % w, w)], dim=-1).to(dtype)


# What each query's terms are followed by in the mask product: 1 against the keys' spare column,
# then zeros to a multiple of 4 columns (28 + 4 = 32 for a 14x14 window, a whole tile of the
# matrix units; 28 columns ran 15% slower).
_SELECTOR = (1.0, 0.0, 0.0, 0.0)


@functools.lru_cache(maxsize=8)
def mask_code(h: int, w: int, spare: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(h * w + spare, h + w + 4): `position_code` for the grid's keys, then for `spare` keys after
    them a row that is -inf in the column the `_SELECTOR` picks; zeros elsewhere."""
    with torch.inference_mode(False):
        code = torch.zeros((h * w + spare, h + w + len(_SELECTOR)), dtype=dtype, device=device)
        code[: h * w, : h + w] = position_code(h, w, dtype, device)
        code[h * w :, h + w] = float("-inf")
        return code


# The CPU fused kernel called directly, for the log-sum-exp it returns beside the output.
_FUSED_CPU_ATTENTION = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)


def folded_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, rel_h: torch.Tensor, rel_w: torch.Tensor, quadrants: bool = False) -> torch.Tensor:
    """The bias folded into the dot product, so the fused kernel runs without any mask.

    bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)] is the dot product of [rel_h_i, rel_w_i] with
    the one-hot code of key j's row and column, so q' = [q, rel_h, rel_w] against
    k' = [k, sqrt(d) one-hot] at the kernel's scale 1 / sqrt(d) gives the biased logits. q is thus
    copied, not multiplied (0.4 against 1.7 ms per bf16 block); with d = 64 both scalings are by
    powers of two, so the logits are bit for bit those of [q / sqrt(d), rel_h, rel_w] against
    [k, one-hot] at scale 1. v is zero-padded to the same width because the fused CPU kernel
    needs one head size.

    With `quadrants`, each quadrant of the key grid is attended in turn: its code is half as
    wide, so the heads widen by h/2 + w/2 instead of h + w (to 128 instead of 192 on the 64 x 64
    grid), and the four partial softmaxes merge exactly by their log-sum-exp, which only the CPU
    kernel returns (per global bf16 block here: 117-129 -> 101-109 ms).
    """
    h, w = rel_h.shape[-1], rel_w.shape[-1]
    rows, cols = (h // 2, w // 2) if quadrants else (h, w)
    dim = q.shape[-1]
    lead = q.shape[:-2]
    width = dim + rows + cols
    # Each part written once into place (concatenating and padding cost 9 against 6 ms a block).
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
        out, log_sum = _FUSED_CPU_ATTENTION(q_folded, keys, values, scale=dim**-0.5)[:2]
        parts.append((out[..., :dim], log_sum))
    return _merge_softmaxes(parts)


def _merge_softmaxes(parts: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """One attention output from (output, log-sum-exp) pairs over disjoint sets of keys.

    Each part's share of the whole softmax is its exp(log-sum-exp), normalised in at least
    float32. The weighted sum runs in the parts' own dtype, one rounding per part: in bf16 3.6
    against 6.4 ms per global block for a float32 sum of blocks of rows, with the fast path's
    agreement with the exact one unchanged within its noise (mask IoU min 0.973 -> 0.971, mean
    0.987, depth error 0.88 -> 0.89%). The result is token-major like the kernel's own output, so
    that the heads' concatenation after it is a view.
    """
    first = parts[0][0]
    batch, heads, length, dim = first.shape
    log_sums = torch.stack([log_sum for _, log_sum in parts])
    shares = torch.softmax(log_sums.to(torch.promote_types(log_sums.dtype, torch.float32)), dim=0).to(first.dtype).unsqueeze(-1)
    merged = first.new_empty((batch, length, heads, dim)).transpose(1, 2)
    torch.mul(first, shares[0], out=merged)
    for (out, _), share in zip(parts[1:], shares[1:]):
        merged.addcmul_(out, share)
    return merged


class Attention(nn.Module):
    """Multi-head self-attention over a (B, H, W, C) token grid with relative-position bias,
    windowed (`window` > 0, SAM's non-global blocks) or global."""

    def __init__(self, dim: int, num_heads: int, input_size: tuple[int, int], window: int = 0) -> None:
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)
        self.rel_pos_h = nn.Parameter(torch.zeros(2 * input_size[0] - 1, head_dim))
        self.rel_pos_w = nn.Parameter(torch.zeros(2 * input_size[1] - 1, head_dim))
        self.window = window

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised tokens (B, H, W, C) -> attention output (B, H, W, C), plus `residual` when
        given, computed in the dtype of the weights (see `set_compute_dtype`)."""
        batch, h, w, _ = x.shape
        qkv = linear(x, self.qkv.weight, self.qkv.bias)
        if self.window:
            # The padded tokens are zeros, so their q, k, v are the qkv bias: fill them in
            # directly rather than running the projection on them.
            grid = (self.window, self.window)
            masked = not amx_attention.runs(qkv.dtype, qkv.device, self.rel_pos_h.shape[-1], grid)
            spare = spare_keys(self.window**2, qkv.dtype) if masked else 0
            groups = window_partition(qkv, self.window, fill=self.qkv.bias, spare=spare)
            out = window_unpartition([self._attend(windows, grid, filled) for windows, filled in groups], self.window, (h, w))
        else:
            out = self._attend(qkv.flatten(1, 2), (h, w)).view(batch, h, w, -1)
        return linear(out, self.proj.weight, self.proj.bias, residual=residual)

    def _attend(self, qkv: torch.Tensor, grid: tuple[int, int], queries: tuple[int, int] | None = None) -> torch.Tensor:
        """(B, tokens, 3C) projections of a grid's tokens, then of any spare keys -> (B, queries,
        C) for the queries on the grid's top-left `queries` = (rows, cols), all by default.

        Only the tokens inside the image are asked: a padded token's output is dropped, so the
        last windows of a row or column attend from their filled part only (per bf16 block of
        25 windows, 4900 -> 4096 queries), while every key, padded or not, is attended to."""
        batch, tokens, _ = qkv.shape
        q, k, v = qkv.view(batch, tokens, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        queries = queries or grid
        q = filled_tokens(q, grid, queries)
        rel_h, rel_w = rel_pos_terms(q, self.rel_pos_h, self.rel_pos_w, queries, grid)
        out = biased_attention(q, k, v, rel_h, rel_w)
        return out.transpose(1, 2).reshape(batch, q.shape[-2], -1)


def filled_tokens(tokens: torch.Tensor, grid: tuple[int, int], filled: tuple[int, int]) -> torch.Tensor:
    """(..., tokens, C) of a grid laid out row-major, any after the grid's dropped -> (..., rows *
    cols, C) of its top-left `filled` = (rows, cols): a view where they are a prefix, else a copy."""
    rows, cols = filled
    return tokens[..., : grid[0] * grid[1], :].unflatten(-2, grid)[..., :rows, :cols, :].flatten(-3, -2)


def _pieces(size: int, window: int) -> list[tuple[slice, int]]:
    """Along one axis: (grid slice, positions filled per window) for the run of whole windows and
    for the last, partly padded window."""
    whole, rest = divmod(size, window)
    pieces = []
    if whole:
        pieces.append((slice(0, whole * window), window))
    if rest:
        pieces.append((slice(whole * window, size), rest))
    return pieces


def _grid_pieces(x: torch.Tensor, window: int) -> list[tuple[torch.Tensor, tuple[int, int]]]:
    """The (B, H, W, C) grid's windows in groups that it fills alike (the whole windows, those
    across its right edge, across its bottom edge, the corner): each group's tokens as a (B,
    rows of windows, rows filled, cols of windows, cols filled, C) view, with (rows, cols) filled."""
    batch, channels = x.shape[0], x.shape[-1]
    groups = []
    for rows, row_len in _pieces(x.shape[1], window):
        for cols, col_len in _pieces(x.shape[2], window):
            shape = (batch, (rows.stop - rows.start) // row_len, row_len, (cols.stop - cols.start) // col_len, col_len, channels)
            groups.append((x[:, rows, cols].view(shape), (row_len, col_len)))
    return groups


def window_partition(x: torch.Tensor, window: int, fill: torch.Tensor | None = None, spare: int = 0) -> list[tuple[torch.Tensor, tuple[int, int]]]:
    """Split (B, H, W, C) into windows of tokens, one group per way the grid fills them
    (`_grid_pieces`): each group (B * n_windows, window * window + spare, C), each window's tokens
    in row-major order, then `spare` zero rows (see `spare_keys`), with the (rows, cols) of it
    that the grid fills. The rest is padding, zeros or the per-channel `fill`; the padded tokens
    are attended to, exactly as in the released model.

    Each token is written once, straight into its window (padding the grid first and then
    permuting it cost three passes: 2.6 against 1.0 ms per bf16 block of 2304 channels).
    """
    pad = torch.zeros((), dtype=x.dtype, device=x.device) if fill is None else fill.to(x.dtype)
    groups = []
    for tokens, (rows, cols) in _grid_pieces(x, window):
        batch, row_windows, _, col_windows, _, channels = tokens.shape
        windows = x.new_empty((batch * row_windows * col_windows, window * window + spare, channels))
        windows[:, window * window :] = 0
        grid = windows[:, : window * window].view(batch, row_windows, col_windows, window, window, channels)
        grid[..., :rows, :cols, :] = tokens.permute(0, 1, 3, 2, 4, 5)
        grid[..., rows:, :, :] = pad
        grid[..., :rows, cols:, :] = pad
        groups.append((windows, (rows, cols)))
    return groups


def window_unpartition(groups: list[torch.Tensor], window: int, size: tuple[int, int]) -> torch.Tensor:
    """(B, H, W, C) from the filled tokens of each group of windows of `window_partition`, each
    (B * n_windows, rows * cols, C): returned contiguous, each token copied once (a strided result
    made the next linear layer broadcast its weight over 64 rows and run as a batched product,
    0.2 s per image)."""
    first = groups[0]
    windows = sum(group.shape[0] for group in groups)
    batch = windows // (-(-size[0] // window) * -(-size[1] // window))
    x = first.new_empty((batch, *size, first.shape[-1]))
    for (tokens, (rows, cols)), group in zip(_grid_pieces(x, window), groups):
        tokens.copy_(group.view(batch, tokens.shape[1], tokens.shape[3], rows, cols, -1).permute(0, 1, 3, 2, 4, 5))
    return x


class Block(nn.Module):
    """Pre-norm transformer block; `window == 0` means global attention."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, window: int, grid: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        size = (window, window) if window > 0 else (grid, grid)
        self.attn = Attention(dim, num_heads, size, window)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = MLPBlock(dim, int(dim * mlp_ratio), nn.GELU)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.attn(self.norm1(x), residual=x)
        return self.mlp(self.norm2(x), residual=x)


class PatchEmbed(nn.Module):
    """16x16 patches to tokens, as (B, H, W, C)."""

    def __init__(self, patch: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The strided convolution as one matrix product over the patches laid out as rows: the
        same sums (fp32 differs by reordering only), 21 -> 3 ms in bf16 and 31 -> 17 ms in fp32.
        The patches are cast to the weights' dtype as they are laid out, in the same pass."""
        batch, channels, height, width = x.shape
        p = self.proj.kernel_size[0]
        rows, cols = height // p, width // p
        laid_out = x.reshape(batch, channels, rows, p, cols, p).permute(0, 2, 4, 1, 3, 5)
        patches = torch.empty(laid_out.shape, dtype=self.proj.weight.dtype, device=x.device).copy_(laid_out).flatten(3)
        return linear(patches, self.proj.weight.flatten(1), self.proj.bias)


class ImageEncoderViT(nn.Module):
    """(B, 3, 1024, 1024) normalised, padded image -> (B, 256, 64, 64) image embedding."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.img_size = config.img_size
        grid = config.grid_size
        self.patch_embed = PatchEmbed(config.patch_size, config.embed_dim)
        self.pos_embed = nn.Parameter(torch.zeros(1, grid, grid, config.embed_dim))
        self.blocks = nn.ModuleList(
            Block(
                config.embed_dim,
                config.num_heads,
                config.mlp_ratio,
                window=0 if i in config.global_attn_indexes else config.window_size,
                grid=grid,
            )
            for i in range(config.depth)
        )
        self.neck = nn.Sequential(
            nn.Conv2d(config.embed_dim, config.out_chans, kernel_size=1, bias=False),
            LayerNorm2d(config.out_chans),
            nn.Conv2d(config.out_chans, config.out_chans, kernel_size=3, padding=1, bias=False),
            LayerNorm2d(config.out_chans),
        )
        self._first_global = min(config.global_attn_indexes, default=config.depth)
        self._padding_cache: tuple[tuple, torch.Tensor] | None = None

    def forward(self, x: torch.Tensor, content_rows: int | None = None) -> torch.Tensor:
        """Each layer computes in its weights' dtype; the residual stream is in the dtype of
        `pos_embed` (see `set_compute_dtype`).

        `content_rows`: the image fills only that many pixel rows at the top of `x`, and the rows
        below are zeros (the model frame's 768 of 1024). The windowed blocks before the first
        global one never look across windows, so windows of zeros alone give every image the same
        tokens: those rows come from `_padding_rows`, and the patch embedding and those blocks run
        on the rows above (for ViT-B 56 of 64 token rows and 20 of 25 windows in blocks 0 and 1).
        """
        rows = self._rows_with_content(content_rows)
        tokens = self.patch_embed(x[..., : rows * self.config.patch_size, :]) + self.pos_embed[:, :rows]
        for block in self.blocks[: self._first_global]:
            tokens = block(tokens)
        if rows < self.config.grid_size:
            tokens = torch.cat([tokens, self._padding_rows(rows).expand(x.shape[0], -1, -1, -1)], dim=1)
        for block in self.blocks[self._first_global :]:
            tokens = block(tokens)
        return self._neck(tokens)

    def _neck(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) tokens -> (B, 256, H, W), computed channels-last: the 1x1 convolution is a
        matrix product over the tokens and each LayerNorm2d a layer norm over the last axis, in
        its float32 weights (the neck 7.2 -> 4.6 ms in bf16, 35 -> 31 ms in float32, paired runs).
        The result is an NCHW view of channels-last memory, which the decoders read token-major
        without a copy."""
        reduce, norm1, conv, norm2 = self.neck
        x = norm1.channels_last(linear(tokens, reduce.weight.flatten(1), None))
        x = conv(x.permute(0, 3, 1, 2).to(conv.weight.dtype)).permute(0, 2, 3, 1)
        return norm2.channels_last(x).permute(0, 3, 1, 2)

    def _rows_with_content(self, content_rows: int | None) -> int:
        """Token rows down to the end of the last row of windows holding any of the image's
        `content_rows` pixel rows (all rows without it)."""
        grid, patch, window = self.config.grid_size, self.config.patch_size, self.config.window_size
        if content_rows is not None and not 0 < content_rows <= self.img_size:
            raise ValueError(f"content_rows: expected 1 to {self.img_size} pixel rows, got {content_rows}")
        if content_rows is None or self._first_global == 0:
            return grid
        return min(grid, -(-content_rows // (patch * window)) * window)

    def _padding_rows(self, rows: int) -> torch.Tensor:
        """(1, grid - rows, grid, C): the tokens of an input of zeros from token row `rows` down,
        after the blocks before the first global one. Computed once and kept until a parameter
        it depends on changes (`load_state_dict`, `set_compute_dtype`)."""
        params = [self.patch_embed.proj.weight, self.patch_embed.proj.bias, self.pos_embed]
        params += [p for block in self.blocks[: self._first_global] for p in block.parameters()]
        key = (rows, *((p.data_ptr(), p._version, p.dtype) for p in params))
        if self._padding_cache is None or self._padding_cache[0] != key:
            grid, patch, weight = self.config.grid_size, self.config.patch_size, self.patch_embed.proj.weight
            zeros = weight.new_zeros((1, 3, (grid - rows) * patch, grid * patch))
            tokens = self.patch_embed(zeros) + self.pos_embed[:, rows:]
            for block in self.blocks[: self._first_global]:
                tokens = block(tokens)
            self._padding_cache = (key, tokens)
        return self._padding_cache[1]


def set_compute_dtype(encoder: ImageEncoderViT, dtype: torch.dtype) -> None:
    """Store the encoder's matrix weights (linear and conv) in `dtype`, once.

    Matrix products then run in that dtype (bf16 on AMX, fp16/bf16 on CUDA) without re-casting
    the weights at every call. In bf16 the residual stream (`pos_embed` and the blocks'
    LayerNorms) follows: bf16 has float32's exponent range, so it cannot overflow, and it saves
    the casts between every norm and product (1.19 -> 1.10 s per ViT-B encoding here; against the
    exact path, mask IoU min 0.985 -> 0.982 and depth error 0.72 -> 0.90%, the rest unchanged).
    fp16 could overflow, so there the residual stream stays float32, as do the position tables
    and the neck's norms in every case.
    """
    for module in encoder.modules():
        if isinstance(module, (nn.Linear, nn.Conv2d)):
            module.to(dtype)
    if dtype == torch.bfloat16:
        encoder.pos_embed.data = encoder.pos_embed.data.to(dtype)
        for block in encoder.blocks:
            block.norm1.to(dtype)
            block.norm2.to(dtype)
