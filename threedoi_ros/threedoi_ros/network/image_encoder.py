"""SAM's ViT image encoder (ViTDet backbone): windowed and global attention with decomposed
relative-position bias, then a convolutional neck down to 256 channels.

Module and parameter names follow the released checkpoint (`image_encoder.*`). The attention
itself (its back-ends for each precision and CPU) lives in `network.attention`.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from . import attention
from .config import EncoderConfig
from .layers import LayerNorm2d, MLPBlock, linear, records_grad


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
        `pos_embed` (see `use_compute_dtype`).

        `content_rows`: the image fills only that many pixel rows at the top of `x`, and the rows
        below are zeros (the model frame's 768 of 1024). The windowed blocks before the first
        global one never look across windows, so windows of zeros alone give every image the same
        tokens: those rows come from `_padding_rows`, and the patch embedding and those blocks run
        on the rows above (for ViT-B 56 of 64 token rows and 20 of 25 windows in blocks 0 and 1).
        Under autograd (weights that require grad) every row is computed: a cached result holds no
        graph to differentiate.
        """
        rows = self._rows_with_content(content_rows)
        if records_grad(*self.parameters()):
            rows = self.config.grid_size
        tokens = self.patch_embed(x[..., : rows * self.config.patch_size, :]) + self.pos_embed[:, :rows]
        for block in self.blocks[: self._first_global]:
            tokens = block(tokens)
        if rows < self.config.grid_size:
            tokens = torch.cat([tokens, self._padding_rows(rows).expand(x.shape[0], -1, -1, -1)], dim=1)
        for block in self.blocks[self._first_global :]:
            tokens = block(tokens)
        return self._neck(tokens)

    def use_compute_dtype(self, dtype: torch.dtype) -> None:
        """Store the matrix weights (linear and conv) in `dtype`, once, so that the products run in
        it without re-casting the weights at every call.

        In bf16 the residual stream (`pos_embed` and the blocks' LayerNorms) follows: bf16 has
        float32's exponent range, so it cannot overflow, and it saves a cast between every norm and
        product. fp16 could overflow, so there the residual stream stays float32, as do the position
        tables and the neck's norms in every case.
        """
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                module.to(dtype)
        if dtype == torch.bfloat16:
            self.pos_embed.data = self.pos_embed.data.to(dtype)
            for block in self.blocks:
                block.norm1.to(dtype)
                block.norm2.to(dtype)

    def attention_backends(self) -> str:
        """The back-ends `attention.select` gives the global and the windowed blocks, for logs."""
        names: dict[str, str] = {}
        for block in self.blocks:
            attn, kind = block.attn, "windows" if block.attn.window else "global blocks"
            grid = (attn.window, attn.window) if attn.window else (self.config.grid_size, self.config.grid_size)
            weight, head_dim = attn.qkv.weight, attn.rel_pos_h.shape[-1]
            backend = attention.select(weight.dtype, weight.device, head_dim, grid, grid[0] * grid[1])
            names.setdefault(kind, backend.name)
        if len(set(names.values())) == 1:
            return f"{next(iter(names.values()))} ({' and '.join(names)})"
        return ", ".join(f"{kind} {name}" for kind, name in names.items())

    def _neck(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) tokens -> (B, 256, H, W), computed channels-last: the 1x1 convolution is a
        matrix product over the tokens and each LayerNorm2d a layer norm over the last axis, in
        its float32 weights. The result is an NCHW view of channels-last memory, which the
        decoders read token-major without a copy."""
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
        it depends on changes (`load_state_dict`, `use_compute_dtype`)."""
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
        given, computed in the dtype of the weights."""
        batch, h, w, _ = x.shape
        qkv = linear(x, self.qkv.weight, self.qkv.bias)
        grid = (self.window, self.window) if self.window else (h, w)
        backend = attention.select(qkv.dtype, qkv.device, self.rel_pos_h.shape[-1], grid, grid[0] * grid[1])
        if self.window:
            # The padded tokens are zeros, so their q, k, v are the qkv bias: filled in directly
            # rather than projected.
            groups = window_partition(qkv, self.window, fill=self.qkv.bias, spare=backend.spare_keys)
            outs = [self._attend(backend, windows, grid, filled) for windows, filled in groups]
            out = window_unpartition(outs, self.window, (h, w))
        else:
            tokens = with_spare_keys(qkv.flatten(1, 2), backend.spare_keys)
            out = self._attend(backend, tokens, grid).view(batch, h, w, -1)
        return linear(out, self.proj.weight, self.proj.bias, residual=residual)

    def _attend(
        self,
        backend: attention.Backend,
        qkv: torch.Tensor,
        grid: tuple[int, int],
        queries: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """(B, tokens, 3C) projections of a grid's tokens, then of any spare keys -> (B, queries,
        C) for the queries on the grid's top-left `queries` = (rows, cols), all by default.

        Only the tokens inside the image are asked: a padded token's output is dropped, so the
        last windows of a row or column attend from their filled part only, while every key,
        padded or not, is attended to."""
        batch, tokens, _ = qkv.shape
        q, k, v = qkv.view(batch, tokens, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        queries = queries or grid
        q = filled_tokens(q, grid, queries)
        rel_h, rel_w = attention.rel_pos_terms(q, self.rel_pos_h, self.rel_pos_w, queries, grid)
        out = backend.attend(q, k, v, rel_h, rel_w)
        return out.transpose(1, 2).reshape(batch, q.shape[-2], -1)


def with_spare_keys(tokens: torch.Tensor, spare: int) -> torch.Tensor:
    """(B, L, C) tokens followed by `spare` rows of zeros (a back-end's spare keys)."""
    return torch.cat([tokens, tokens.new_zeros((tokens.shape[0], spare, tokens.shape[2]))], dim=1) if spare else tokens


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


def _grid_pieces(x: torch.Tensor, window: int) -> Iterator[tuple[torch.Tensor, tuple[int, int]]]:
    """The (B, H, W, C) grid's windows in groups that it fills alike (the whole windows, those
    across its right edge, across its bottom edge, the corner): each group's tokens as a (B,
    rows of windows, rows filled, cols of windows, cols filled, C) view, with (rows, cols) filled.

    Each view is made when it is asked for, after the caller has written the one before: autograd
    tracks writes into a view only of views made after the base's last write."""
    batch, channels = x.shape[0], x.shape[-1]
    for rows, row_len in _pieces(x.shape[1], window):
        for cols, col_len in _pieces(x.shape[2], window):
            shape = (
                batch,
                (rows.stop - rows.start) // row_len,
                row_len,
                (cols.stop - cols.start) // col_len,
                col_len,
                channels,
            )
            yield x[:, rows, cols].view(shape), (row_len, col_len)


def window_partition(
    x: torch.Tensor, window: int, fill: torch.Tensor | None = None, spare: int = 0
) -> list[tuple[torch.Tensor, tuple[int, int]]]:
    """Split (B, H, W, C) into windows of tokens, one group per way the grid fills them
    (`_grid_pieces`): each group (B * n_windows, window * window + spare, C), each window's tokens
    in row-major order, then `spare` zero rows (see `spare_keys`), with the (rows, cols) of it
    that the grid fills. The rest is padding, zeros or the per-channel `fill`; the padded tokens
    are attended to, exactly as in the released model.

    Each token is written once, straight into its window (padding the grid and then permuting it
    would take three passes).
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
    would make the next linear layer broadcast its weight and run as a batched product)."""
    first = groups[0]
    windows = sum(group.shape[0] for group in groups)
    batch = windows // (-(-size[0] // window) * -(-size[1] // window))
    x = first.new_empty((batch, *size, first.shape[-1]))
    for (tokens, (rows, cols)), group in zip(_grid_pieces(x, window), groups):
        tokens.copy_(group.view(batch, tokens.shape[1], tokens.shape[3], rows, cols, -1).permute(0, 1, 3, 2, 4, 5))
    return x


class PatchEmbed(nn.Module):
    """16x16 patches to tokens, as (B, H, W, C)."""

    def __init__(self, patch: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The strided convolution as one matrix product over the patches laid out as rows: the
        same sums (fp32 differs by reordering only), several times faster than the convolution.
        The patches are cast to the weights' dtype as they are laid out, in the same pass."""
        batch, channels, height, width = x.shape
        p = self.proj.kernel_size[0]
        rows, cols = height // p, width // p
        laid_out = x.reshape(batch, channels, rows, p, cols, p).permute(0, 2, 4, 1, 3, 5)
        patches = torch.empty(laid_out.shape, dtype=self.proj.weight.dtype, device=x.device).copy_(laid_out).flatten(3)
        return linear(patches, self.proj.weight.flatten(1), self.proj.bias)
