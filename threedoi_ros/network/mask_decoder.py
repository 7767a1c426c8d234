"""SAM's mask decoder, optionally with 3DOI's five property heads on the first mask token.

The same class serves the mask, affordance and depth decoders; only the first of the four mask
outputs is used (single-mask mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .layers import MLP, LayerNorm2d
from .transformer import TwoWayTransformer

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

    low_res_logits: torch.Tensor  # (N, 256, 256), mask output 0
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

    def forward(
        self,
        image_embedding: torch.Tensor,
        image_pe: torch.Tensor,
        sparse_prompt: torch.Tensor,
        dense_prompt: torch.Tensor,
    ) -> DecoderOutput:
        """image_embedding (1, C, h, w), image_pe (1, C, h, w), sparse (N, T, C), dense (1, C, h, w).

        The image side is shared by the N prompts (not copied N times).
        """
        n = sparse_prompt.shape[0]
        output_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
        tokens = torch.cat([output_tokens.unsqueeze(0).expand(n, -1, -1), sparse_prompt], dim=1)
        src = image_embedding + dense_prompt
        _, c, h, w = src.shape

        hs, keys = self.transformer(src, image_pe, tokens)
        mask_token_out = hs[:, 1, :]  # mask token 0: the single-mask output

        upscaled = self.upscale(keys.reshape(n, h, w, c))  # (N, 4h, 4w, C/8)
        hyper = self.output_hypernetworks_mlps[0](mask_token_out)
        logits = (upscaled.flatten(1, 2) @ hyper.unsqueeze(-1)).reshape(n, 4 * h, 4 * w)
        properties = {name: getattr(self, name)(mask_token_out) for name in self.property_names}
        return DecoderOutput(low_res_logits=logits, properties=properties)

    def upscale(self, x: torch.Tensor) -> torch.Tensor:
        """`output_upscaling` on channels-last image tokens (N, h, w, C) -> (N, 4h, 4w, C/8).

        The transposed convolutions have kernel = stride = 2, so each output pixel comes from one
        input pixel: each is one matrix product and a pixel shuffle, and the channel LayerNorm is a
        plain LayerNorm over the last axis. Same arithmetic as the Sequential, without its slow
        transposed-convolution kernel.
        """
        up1, norm, act1, up2, act2 = self.output_upscaling
        x = act1(F.layer_norm(_deconv2x2(x, up1), norm.weight.shape, norm.weight, norm.bias, norm.eps))
        return act2(_deconv2x2(x, up2))


def _deconv2x2(x: torch.Tensor, conv: nn.ConvTranspose2d) -> torch.Tensor:
    """ConvTranspose2d(kernel 2, stride 2) on (N, h, w, C_in) -> (N, 2h, 2w, C_out)."""
    n, h, w, _ = x.shape
    c_out = conv.weight.shape[1]
    y = x @ conv.weight.flatten(1)  # weight (C_in, C_out, 2, 2) -> (C_in, C_out*4)
    y = y.view(n, h, w, c_out, 2, 2).permute(0, 1, 4, 2, 5, 3).reshape(n, 2 * h, 2 * w, c_out)
    return y + conv.bias
