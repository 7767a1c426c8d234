"""SAM's mask decoder, optionally with 3DOI's five property heads on the first mask token.

The same class serves the mask, affordance and depth decoders; only the first of the four mask
outputs is used (single-mask mode).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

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
        """image_embedding (1, C, h, w), image_pe (1, C, h, w), sparse (N, T, C), dense (1 or N, C, h, w)."""
        n = sparse_prompt.shape[0]
        output_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
        tokens = torch.cat([output_tokens.unsqueeze(0).expand(n, -1, -1), sparse_prompt], dim=1)
        src = image_embedding.expand(n, -1, -1, -1) + dense_prompt
        pos = image_pe.expand(n, -1, -1, -1)
        b, c, h, w = src.shape

        hs, keys = self.transformer(src, pos, tokens)
        mask_token_out = hs[:, 1, :]  # mask token 0: the single-mask output

        upscaled = self.output_upscaling(keys.transpose(1, 2).reshape(b, c, h, w))
        hyper = self.output_hypernetworks_mlps[0](mask_token_out)
        _, c_up, h_up, w_up = upscaled.shape
        logits = (hyper.unsqueeze(1) @ upscaled.reshape(b, c_up, h_up * w_up)).reshape(b, h_up, w_up)
        properties = {name: getattr(self, name)(mask_token_out) for name in self.property_names}
        return DecoderOutput(low_res_logits=logits, properties=properties)
