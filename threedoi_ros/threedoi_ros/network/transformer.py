"""SAM's two-way transformer: prompt tokens and image tokens attend to each other."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import nn

from .layers import MLPBlock


@contextmanager
def reduced_precision_products(device: torch.device) -> Iterator[None]:
    """float32 matrix products that read their inputs rounded to bf16 (CPU: oneDNN on AMX) or tf32
    (CUDA) and accumulate and return float32. Torch's switch is process-wide, so it is set only
    for the duration of the block and restored even if the block raises. A torch without the
    switch (an older one, e.g. a user's own CUDA wheel) keeps the products exact."""
    backend = torch.backends.cuda.matmul if device.type == "cuda" else getattr(torch.backends.mkldnn, "matmul", None)
    if not hasattr(backend, "fp32_precision"):
        yield
        return
    previous = backend.fp32_precision
    backend.fp32_precision = "tf32" if device.type == "cuda" else "bf16"
    try:
        yield
    finally:
        backend.fp32_precision = previous


def _times_transposed(a: torch.Tensor, b: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """a @ b^T (+ `add`, broadcastable to the result) for batches (N, M, C) and (N or 1, L, C).

    Where b is one batch (image tokens shared by every prompt, or a single prompt), all of a's
    rows go through one plain matrix product: the batched product would copy the broadcast b once
    per prompt, and for a batch of one in bf16-input mode it first copies the transposed operand."""
    if b.shape[0] == 1:
        rows = a.reshape(-1, a.shape[-1])
        product = rows @ b[0].T if add is None else torch.addmm(add.reshape(-1, add.shape[-1]), rows, b[0].T)
        return product.view(a.shape[0], a.shape[1], -1)
    return a @ b.transpose(1, 2) if add is None else torch.baddbmm(add, a, b.transpose(1, 2))


def _in_chosen_precision(method: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """Run an `Attention` method under `reduced_precision_products` when the module asks for it."""

    @functools.wraps(method)
    def run(self: Attention, *args: object, **kwargs: object) -> torch.Tensor:
        if not self.reduced_precision:
            return method(self, *args, **kwargs)
        with reduced_precision_products(self.q_proj.weight.device):
            return method(self, *args, **kwargs)

    return run


class Attention(nn.Module):
    """Multi-head attention whose projections may shrink the width by `downsample_rate`."""

    def __init__(self, embedding_dim: int, num_heads: int, downsample_rate: int = 1) -> None:
        super().__init__()
        self.num_heads = num_heads
        # Set by the fast path on cross-attentions whose weights stay float32 (`TwoWayTransformer.
        # reduce_cross_attention_precision`); every call then runs under `reduced_precision_products`.
        self.reduced_precision = False
        internal_dim = embedding_dim // downsample_rate
        self.q_proj = nn.Linear(embedding_dim, internal_dim)
        self.k_proj = nn.Linear(embedding_dim, internal_dim)
        self.v_proj = nn.Linear(embedding_dim, internal_dim)
        self.out_proj = nn.Linear(internal_dim, embedding_dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return x.reshape(b, n, self.num_heads, c // self.num_heads).transpose(1, 2)

    def _head_weights(self, linear: nn.Linear) -> torch.Tensor:
        """(heads, head_dim, embedding_dim) view of a projection's weight."""
        return linear.weight.view(self.num_heads, -1, linear.weight.shape[1])

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Plain attention."""
        return self.attend(q, *self.project(k, v))

    @_in_chosen_precision
    def project(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, L, C) -> their projections split in heads, (B, heads, L, d) each."""
        return self._heads(self.k_proj(k)), self._heads(self.v_proj(v))

    @_in_chosen_precision
    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Attention of queries (N, T, C) over projected keys and values (`project`). Image tokens
        shared by every prompt (batch 1) are projected once, and the prompts' queries are stacked
        as rows against them: broadcasting the batch instead would copy the shared keys and values
        once per prompt."""
        batch, n, _ = q.shape
        q = self._heads(self.q_proj(q))
        q = q / math.sqrt(q.shape[-1])
        heads, dim = q.shape[1], q.shape[3]
        shared = k.shape[0] == 1 < batch
        if shared:
            q = q.transpose(0, 1).reshape(1, heads, batch * n, dim)
        out = (q @ k.transpose(-2, -1)).softmax(dim=-1) @ v
        if shared:
            out = out.view(heads, batch, n, dim).transpose(0, 1)
        return self.out_proj(out.transpose(1, 2).reshape(batch, n, heads * dim))

    @_in_chosen_precision
    def tokens_to_image(
        self, tokens: torch.Tensor, image_k: torch.Tensor, image_v: torch.Tensor, positions: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`forward(tokens, image_k + positions, image_v)` for a few tokens (N, T, C) over many
        image tokens (N, L, C) and their positions (1, L, C), without projecting the L image tokens.

        Same result by associativity: (W_k x + b_k) . q = x . (W_k^T q) + b_k . q, and the last
        term is constant over x so the softmax drops it; the weighted sum of W_v x + b_v is
        W_v (weighted sum of x) + b_v since the weights sum to one. Costs T * heads dot products
        per image token instead of two projections of every image token. The positions' share,
        the same image for every prompt, is one product for all N prompts' rows, which for a few
        rows costs less than adding the positions to every prompt's image tokens.
        """
        n, t, _ = tokens.shape
        q = self._heads(self.q_proj(tokens))  # (N, heads, T, d)
        q_in = torch.einsum("nhtd,hdc->nhtc", q / math.sqrt(q.shape[-1]), self._head_weights(self.k_proj)).flatten(1, 2)
        at_positions = (
            None
            if positions is None
            else (q_in.reshape(-1, q_in.shape[-1]) @ positions[0].T).view(n, -1, positions.shape[1])
        )
        attn = _times_transposed(q_in, image_k, at_positions).softmax(dim=-1)  # (N, heads*T, L)
        mixed = (attn @ image_v).view(n, self.num_heads, t, -1)  # (N, heads, T, C)
        out = torch.einsum("nhtc,hdc->nhtd", mixed, self._head_weights(self.v_proj))
        out = out + self.v_proj.bias.view(self.num_heads, 1, -1)
        return self.out_proj(out.transpose(1, 2).reshape(n, t, -1))

    @_in_chosen_precision
    def image_to_tokens(
        self,
        image_q: torch.Tensor,
        tokens_k: torch.Tensor,
        tokens_v: torch.Tensor,
        residual: torch.Tensor,
        overwrite_residual: bool = False,
    ) -> torch.Tensor:
        """`residual + forward(image_q, tokens_k, tokens_v)` for many image tokens (N or 1, L, C)
        over a few tokens (N, T, C), without projecting the L image tokens in or out (every prompt
        gets its own output, so projecting it would cost L per prompt even for shared image tokens).

        q . k = x . (W_q^T k) + b_q . k per head, and out_proj(concat_h sum_t a v) equals
        sum_h sum_t a (W_o^h v) + b_o, so both projections fold into the T * heads token side.
        Each head's weights sum to one over the tokens, so b_o / heads added to every token's
        W_o^h v gives b_o; with the scale and b_q . k on the token side too, the L x C output is
        written once, by one product that also adds the residual. With `overwrite_residual` (the
        caller no longer needs it, and it has the output's shape) the product adds into it in place
        instead of first copying it, except under autograd, where an op of the graph may have saved
        the residual for its backward.
        """
        n, length = tokens_k.shape[0], image_q.shape[1]
        k = self._heads(self.k_proj(tokens_k))  # (N, heads, T, d)
        k = k / math.sqrt(k.shape[-1])
        v = self._heads(self.v_proj(tokens_v))
        t = k.shape[2]
        k_in = torch.einsum("nhtd,hdc->nhtc", k, self._head_weights(self.q_proj)).flatten(1, 2)  # (N, heads*T, C)
        offset = torch.einsum("nhtd,hd->nht", k, self.q_proj.bias.view(self.num_heads, -1)).reshape(n, -1, 1)
        logits = _times_transposed(k_in, image_q, offset)  # (N, heads*T, L)
        # softmax over the T tokens along dim -2: a last axis of length T would be far slower
        attn = logits.view(n, self.num_heads, t, length).softmax(dim=-2).view(n, -1, length)  # (N, heads*T, L)
        w_out = self.out_proj.weight.view(self.out_proj.weight.shape[0], self.num_heads, -1)  # (C, heads, d)
        v_out = (
            torch.einsum("nhtd,chd->nhtc", v, w_out).flatten(1, 2) + self.out_proj.bias / self.num_heads
        )  # (N, heads*T, C)
        if overwrite_residual and not torch.is_grad_enabled():
            return residual.baddbmm_(attn.transpose(1, 2), v_out)
        return torch.baddbmm(residual, attn.transpose(1, 2), v_out)


@dataclass(frozen=True)
class ImageTokens:
    """What a transformer's first layer computes from one image alone, the same for every prompt
    on it (and every click): computed once per image by `TwoWayTransformer.image_tokens`."""

    keys: torch.Tensor  # (1, h*w, C) image embedding + dense prompt, token-major
    positions: torch.Tensor  # (1, h*w, C) the grid's positional encoding, token-major
    keys_with_positions: torch.Tensor  # (1, h*w, C) their sum, what the first layer attends by
    first_projected: tuple[torch.Tensor, torch.Tensor]  # the first token->image attention's keys and values
    grid: tuple[int, int]  # (h, w)


class TwoWayAttentionBlock(nn.Module):
    """Token self-attention, token->image, MLP on tokens, image->token; post-norm after each."""

    def __init__(
        self, embedding_dim: int, num_heads: int, mlp_dim: int, downsample_rate: int, skip_first_layer_pe: bool
    ) -> None:
        super().__init__()
        self.self_attn = Attention(embedding_dim, num_heads)
        self.norm1 = nn.LayerNorm(embedding_dim)
        self.cross_attn_token_to_image = Attention(embedding_dim, num_heads, downsample_rate)
        self.norm2 = nn.LayerNorm(embedding_dim)
        self.mlp = MLPBlock(embedding_dim, mlp_dim, nn.ReLU)
        self.norm3 = nn.LayerNorm(embedding_dim)
        self.norm4 = nn.LayerNorm(embedding_dim)
        self.cross_attn_image_to_token = Attention(embedding_dim, num_heads, downsample_rate)
        self.skip_first_layer_pe = skip_first_layer_pe

    def forward(
        self,
        queries: torch.Tensor,
        keys: torch.Tensor,
        keys_with_pe: torch.Tensor,
        query_pe: torch.Tensor,
        keys_owned: bool = False,
        projected: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`keys_owned`: the caller made `keys` (per prompt) for this layer alone, so the layer may
        overwrite it. `projected`: the token->image attention's keys and values, when the caller
        already has them (the first layer's, from `ImageTokens`)."""
        if self.skip_first_layer_pe:
            # The first layer replaces the tokens by their self-attention (no residual), as SAM does.
            queries = self.self_attn(queries, queries, queries)
        else:
            q = queries + query_pe
            queries = queries + self.self_attn(q, q, queries)
        queries = self.norm1(queries)

        to_image, tokens = self.cross_attn_token_to_image, queries + query_pe
        mixed = (
            to_image.attend(tokens, *projected)
            if projected is not None
            else to_image.tokens_to_image(tokens, keys_with_pe, keys)
        )
        queries = self.norm2(queries + mixed)
        queries = self.norm3(queries + self.mlp(queries))

        q = queries + query_pe
        keys = self.norm4(
            self.cross_attn_image_to_token.image_to_tokens(
                keys_with_pe, q, queries, residual=keys, overwrite_residual=keys_owned
            )
        )
        return queries, keys


class TwoWayTransformer(nn.Module):
    """Depth-2 two-way transformer with a final token->image attention."""

    def __init__(
        self,
        depth: int = 2,
        embedding_dim: int = 256,
        num_heads: int = 8,
        mlp_dim: int = 2048,
        downsample_rate: int = 2,
    ) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            TwoWayAttentionBlock(embedding_dim, num_heads, mlp_dim, downsample_rate, skip_first_layer_pe=(i == 0))
            for i in range(depth)
        )
        self.final_attn_token_to_image = Attention(embedding_dim, num_heads, downsample_rate)
        self.norm_final_attn = nn.LayerNorm(embedding_dim)

    def reduce_cross_attention_precision(self) -> None:
        """The fast path for a float32 transformer: the cross-attentions, whose products over the
        4096 image tokens are most of its work, read bf16 (tf32 on CUDA) rounded inputs; the
        tokens' self-attention and MLP stay exact."""
        for layer in self.layers:
            layer.cross_attn_token_to_image.reduced_precision = True
            layer.cross_attn_image_to_token.reduced_precision = True
        self.final_attn_token_to_image.reduced_precision = True

    def image_tokens(self, image_embedding: torch.Tensor, image_pe: torch.Tensor) -> ImageTokens:
        """One image (1, C, h, w) and its positions (1, C, h, w) -> the first layer's image side.

        Per image, not per prompt, so that `predict` does not redo it for every click."""
        if image_embedding.shape[0] != 1:
            raise ValueError(f"image_embedding: one image (batch 1), got batch {image_embedding.shape[0]}")
        # token-major and contiguous: every later op on the 4096 image tokens streams through memory
        keys = image_embedding.flatten(2).transpose(1, 2).contiguous()
        positions = image_pe.flatten(2).transpose(1, 2).contiguous()
        keys_with_positions = keys + positions
        projected_k, projected_v = self.layers[0].cross_attn_token_to_image.project(keys_with_positions, keys)
        # k as the transpose of a contiguous (heads, d, h*w) and v contiguous: the products q k^T
        # and attn v read them in place, where each would otherwise copy its operand on every
        # `predict`
        projected_k = projected_k.transpose(-2, -1).contiguous().transpose(-2, -1)
        return ImageTokens(
            keys,
            positions,
            keys_with_positions,
            (projected_k, projected_v.contiguous()),
            (image_embedding.shape[2], image_embedding.shape[3]),
        )

    def forward(
        self, image: ImageTokens, point_embedding: torch.Tensor, read: slice = slice(None)
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One image's tokens and the prompts' tokens (B, T, C) -> tokens (B, T', C), image tokens
        (B, h*w, C). The image is shared by all B prompts until the first layer makes its tokens
        prompt-specific.

        `read`: the tokens the caller reads (T' of them). Only the final attention depends on the
        choice: each token's row of it is independent of the others', so it runs for those alone
        (the decoders read one of 7 tokens)."""
        queries, keys, keys_with_pe, projected = (
            point_embedding,
            image.keys,
            image.keys_with_positions,
            image.first_projected,
        )
        for i, layer in enumerate(
            self.layers
        ):  # after the first layer the image tokens are the previous layer's output
            if i > 0:
                keys_with_pe, projected = keys + image.positions, None
            queries, keys = layer(queries, keys, keys_with_pe, point_embedding, keys_owned=i > 0, projected=projected)
        queries = queries[:, read]
        attn_out = self.final_attn_token_to_image.tokens_to_image(
            queries + point_embedding[:, read], keys, keys, image.positions
        )
        return self.norm_final_attn(queries + attn_out), keys
