"""The 3DOI network: SAM ViT encoder, point prompts, and three SAM-style decoders.

`ThreeDOINet` holds exactly the modules of the released checkpoint (585 keys for ViT-B). It works
in the padded 1024x1024 input frame; resizing, cropping and decoding live in `preprocess`,
`postprocess` and the predictor.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import DECODER_DIM, LOW_RES_ROWS_USED, VIT_B, EncoderConfig
from .image_encoder import ImageEncoderViT
from .mask_decoder import MaskDecoder
from .prompt_encoder import PromptEncoder
from .transformer import ImageTokens


@dataclass(frozen=True)
class ImageContext:
    """What every query on one image shares, computed once per image."""

    embedding: torch.Tensor  # (1, 256, 64, 64) image encoder output
    positions: torch.Tensor  # (1, 256, 64, 64) dense positional encoding of the embedding grid
    mask_image: ImageTokens  # the mask decoder's image side, shared by every query
    affordance_image: ImageTokens  # the affordance decoder's


@dataclass
class QueryOutputs:
    """Raw network outputs for N queries on one image (low-resolution maps, head logits)."""

    mask_logits: torch.Tensor  # (N, 196, 256): the rows of the 256x256 map that the model frame reads
    affordance_logits: torch.Tensor  # (N, 196, 256)
    movable: torch.Tensor  # (N, 3)
    rigid: torch.Tensor  # (N, 2)
    articulation: torch.Tensor  # (N, 3), the checkpoint's `kinematic_embed`
    action: torch.Tensor  # (N, 3)
    axis: torch.Tensor  # (N, 3): (sin 2t, cos 2t, r) before normalisation


class ThreeDOINet(nn.Module):
    def __init__(self, encoder: EncoderConfig = VIT_B) -> None:
        super().__init__()
        grid = encoder.grid_size
        self.encoder_config = encoder
        self.image_encoder = ImageEncoderViT(encoder)
        self.prompt_encoder = PromptEncoder(DECODER_DIM, (grid, grid), (encoder.img_size, encoder.img_size))
        self.mask_decoder = MaskDecoder(DECODER_DIM, properties=True)
        self.affordance_decoder = MaskDecoder(DECODER_DIM)
        self.depth_decoder = MaskDecoder(DECODER_DIM)
        self.depth_query = nn.Embedding(2, DECODER_DIM)

    def use_fast_path(self, dtype: torch.dtype) -> None:
        """Switch the network to the fast path in `dtype` (bf16 or fp16), once, before inference.

        The encoder's matrix products (and in bf16 its residual stream), the whole affordance
        decoder and the mask decoder's upscaling to the mask run in `dtype`. The mask decoder's
        transformer stays float32 (the class and axis heads read its tokens), its cross-attentions
        reading rounded inputs; the depth decoder stays exact. docs/design/fast-path.md.
        """
        if dtype not in (torch.bfloat16, torch.float16):
            raise ValueError(f"the fast path runs in bf16 or fp16, not {dtype}")
        self.image_encoder.use_compute_dtype(dtype)
        self.affordance_decoder.to(dtype)
        self.mask_decoder.use_low_precision_masks(dtype)

    def encode(self, image: torch.Tensor, content_rows: int | None = None) -> ImageContext:
        """(1, 3, 1024, 1024) normalised, padded image -> its embedding, grid positions and the
        query decoders' image side. `content_rows`: see `ImageEncoderViT.forward`."""
        return self.context(self.image_encoder(image, content_rows))

    def context(self, embedding: torch.Tensor) -> ImageContext:
        """(1, 256, 64, 64) image embedding (the encoder's output, or a cached copy of it) -> what
        every query on the image shares."""
        positions, dense = self.prompt_encoder.dense_pe(), self.prompt_encoder.dense_embedding()
        return ImageContext(
            embedding=embedding,
            positions=positions,
            mask_image=self.mask_decoder.image_tokens(embedding, positions, dense),
            affordance_image=self.affordance_decoder.image_tokens(embedding, positions, dense),
        )

    def decode_depth(self, context: ImageContext) -> torch.Tensor:
        """(1, 196, 256) low-resolution relative depth (the rows the model frame reads), prompted by
        the learned depth query."""
        sparse = self.depth_query.weight.unsqueeze(0)
        image = self.depth_decoder.image_tokens(context.embedding, context.positions)
        return self.depth_decoder(image, sparse, rows=LOW_RES_ROWS_USED).low_res_logits

    def decode_queries(self, context: ImageContext, points: torch.Tensor) -> QueryOutputs:
        """Query points (N, 2), pixels (x, y) of the padded input -> per-query outputs.

        The queries form a batch; no query sees another, so results do not depend on N.
        """
        sparse = self.prompt_encoder.embed_points(points)
        # The padding under the image is cropped from the model frame: upscale only what it reads.
        masks = self.mask_decoder(context.mask_image, sparse, rows=LOW_RES_ROWS_USED)
        affordance = self.affordance_decoder(context.affordance_image, sparse, rows=LOW_RES_ROWS_USED)
        heads = masks.properties
        return QueryOutputs(
            mask_logits=masks.low_res_logits,
            affordance_logits=affordance.low_res_logits,
            movable=heads["movable_embed"],
            rigid=heads["rigid_embed"],
            articulation=heads["kinematic_embed"],
            action=heads["action_embed"],
            axis=heads["axis_embed"],
        )
