"""SAM's mask decoder, optionally with 3DOI's five property heads on the first mask token.

The same class serves the mask, affordance and depth decoders; only the first of the four mask
outputs is used (single-mask mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .layers import MLP, LayerNorm2d, linear
from .transformer import ImageTokens, TwoWayTransformer

NUM_MASK_TOKENS = 4  # three multimask outputs + the single-mask output, as in SAM

PROPERTY_HEADS: dict[str, int] = {
    "movable_embed": 3,
    "rigid_embed": 2,
    "kinematic_embed": 3,
    "action_embed": 3,
    "axis_embed": 3,
}


@dataclass
class DecoderOutput:
    """Raw outputs for a batch of N prompts; `properties` is empty without property heads."""

    low_res_logits: torch.Tensor  # (N, 256, 256), mask output 0; the top rows only if asked
    properties: dict[str, torch.Tensor]  # head name -> (N, k)


class MaskDecoder(nn.Module):
    def __init__(self, transformer_dim: int = 256, properties: bool = False) -> None:
        super().__init__()
        self.transformer = TwoWayTransformer(embedding_dim=transformer_dim)
        self.iou_token = nn.Embedding(1, transformer_dim)
        self.mask_tokens = nn.Embedding(NUM_MASK_TOKENS, transformer_dim)
        self.output_upscaling = nn.Sequential(
            nn.ConvTranspose2d(transformer_dim, transformer_dim // 4, kernel_size=2, stride=2),
            LayerNorm2d(transformer_dim // 4),
            nn.GELU(),
            nn.ConvTranspose2d(transformer_dim // 4, transformer_dim // 8, kernel_size=2, stride=2),
            nn.GELU(),
        )
        self.output_hypernetworks_mlps = nn.ModuleList(
            MLP(transformer_dim, transformer_dim, transformer_dim // 8, 3) for _ in range(NUM_MASK_TOKENS)
        )
        # The IoU head is in the checkpoint but 3DOI never reads its output.
        self.iou_prediction_head = MLP(transformer_dim, 256, NUM_MASK_TOKENS, 3)
        self.property_names: tuple[str, ...] = tuple(PROPERTY_HEADS) if properties else ()
        for name, classes in PROPERTY_HEADS.items() if properties else ():
            self.add_module(name, MLP(transformer_dim, transformer_dim, classes, 3))

    def use_low_precision_masks(self, dtype: torch.dtype) -> None:
        """The fast path for the mask decoder: the upscaling to the mask and the mask's hypernetwork
        in `dtype`, the cross-attentions reading rounded inputs; the transformer's tokens, which
        the class and axis heads read, stay float32."""
        self.output_upscaling.to(dtype)
        self.output_hypernetworks_mlps[0].to(dtype)
        self.transformer.reduce_cross_attention_precision()

    def image_tokens(
        self, image_embedding: torch.Tensor, image_pe: torch.Tensor, dense_prompt: torch.Tensor | None = None
    ) -> ImageTokens:
        """image_embedding (1, C, h, w), image_pe (1, C, h, w), dense (1, C, h, w), none for the
        depth decoder, which has no dense prompt -> what every prompt on this image shares, in the
        dtype of the decoder's weights (float32, or bf16/fp16 on the fast path). Computed once
        per image (`ThreeDOINet.encode`)."""
        dtype = self.iou_token.weight.dtype  # the transformer's
        image = image_embedding if dense_prompt is None else image_embedding + dense_prompt
        return self.transformer.image_tokens(image.to(dtype), image_pe.to(dtype))

    def forward(self, image: ImageTokens, sparse_prompt: torch.Tensor, rows: int | None = None) -> DecoderOutput:
        """One image's tokens (`image_tokens`) and N prompts' sparse embeddings (N, T, C).

        The image side is shared by the N prompts (not copied N times). `rows` limits the upscaling
        to the top rows of the low-res map that are used (all 4h by default).
        """
        n = sparse_prompt.shape[0]
        (h, w), c = image.grid, image.keys.shape[-1]
        mask_token_out, keys = self.mask_token(image, sparse_prompt)
        hyper = self.output_hypernetworks_mlps[0](
            mask_token_out.to(self.output_hypernetworks_mlps[0].layers[0].weight.dtype)
        )
        token_rows = h if rows is None else min(h, -(-rows // 4))  # each token row upscales to 4 rows
        logits = self.mask_logits(keys.reshape(n, h, w, c)[:, :token_rows], hyper).float()
        return DecoderOutput(low_res_logits=logits, properties=self.properties(mask_token_out))

    def mask_token(self, image: ImageTokens, sparse_prompt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The transformer's output for N prompts (N, T, C): mask token 0's (the single-mask output,
        which the mask and the property heads read) (N, C), and the image tokens (N, h*w, C)."""
        dtype = self.iou_token.weight.dtype
        n = sparse_prompt.shape[0]
        output_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
        tokens = torch.cat([output_tokens.unsqueeze(0).expand(n, -1, -1), sparse_prompt.to(dtype)], dim=1)
        hs, keys = self.transformer(image, tokens, read=slice(1, 2))  # mask token 0
        return hs[:, 0, :], keys

    def properties(self, mask_token_out: torch.Tensor) -> dict[str, torch.Tensor]:
        """Mask token 0's outputs (N, C) -> head name -> logits (N, k); empty without property heads."""
        return {name: getattr(self, name)(mask_token_out) for name in self.property_names}

    def mask_logits(self, keys: torch.Tensor, hyper: torch.Tensor) -> torch.Tensor:
        """(N, h, w, C) image tokens and (N, C/8) hypernetwork vectors -> (N, 4h, 4w) logits:
        `output_upscaling`, then the dot product with the hypernetwork vector at every pixel.

        The transposed convolutions have kernel = stride = 2, so each output pixel comes from one
        input pixel: each is one matrix product and the channel LayerNorm is a LayerNorm over the
        last axis. One prompt at a time: its intermediates stay in cache, and only the one-channel
        logits are shuffled into place. Same arithmetic as the Sequential, without its slow
        transposed-convolution kernel; the biases and the second GELU run in the products'
        epilogue (`linear`; in float32 with `fuse_float32`, the same bits as torch's linear).
        """
        up1, norm, act1, up2, act2 = self.output_upscaling
        w1, b1 = _deconv_matrix(up1)
        w2, b2 = _deconv_matrix(up2)
        n, h, w, c = keys.shape
        tokens = keys.reshape(n, h * w, c).to(w1.dtype)  # the upscaling runs in its weights' dtype
        hyper = hyper.to(w1.dtype)
        out = keys.new_empty((n, h * w, 16))  # per token: (a, b, c, d) offsets of its 4x4 pixels
        for i in range(n):
            y = linear(tokens[i], w1.T, b1, fuse_float32=True).view(-1, up1.weight.shape[1])  # rows: (token, a, b)
            y = act1(norm.channels_last(y))
            z = linear(y, w2.T, b2, act2, fuse_float32=True).view(-1, up2.weight.shape[1])  # rows: (token, a, b, c, d)
            out[i] = (z @ hyper[i]).view(h * w, 16)
        logits = out.view(n, h, w, 2, 2, 2, 2)  # pixel (4y + 2a + c, 4x + 2b + d) is [y, x, a, b, c, d]
        return logits.permute(0, 1, 3, 5, 2, 4, 6).reshape(n, 4 * h, 4 * w)


def _deconv_matrix(conv: nn.ConvTranspose2d) -> tuple[torch.Tensor, torch.Tensor]:
    """ConvTranspose2d(kernel 2, stride 2) as a (C_in, 4 C_out) matrix and bias: output column
    (dy, dx, c) is channel c of the output pixel at offset (dy, dx) in its 2x2 block."""
    weight = conv.weight.permute(0, 2, 3, 1)  # (C_in, C_out, 2, 2) -> (C_in, dy, dx, C_out)
    return weight.reshape(weight.shape[0], -1), conv.bias.repeat(4)
