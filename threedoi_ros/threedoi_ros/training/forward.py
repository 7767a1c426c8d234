"""The forward pass at training time: the inference path of `ThreeDOINet`, image by image, for the
real query slots only.

No loss reads a padded slot and no query sees another, so decoding only the real slots gives the
authors' losses exactly (docs/training.md, quirk Q14). Where the forward starts depends on the
batch: from the images (`image`), from cached encoder outputs (`embedding`, the decoders mode),
or from cached mask tokens (`mask_token`, the heads mode).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch.nn import functional as F

from ..inference.postprocess import low_res_to_model_frame
from ..network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, MODEL_HEIGHT, MODEL_WIDTH
from ..network.model import ThreeDOINet

# The checkpoint's head modules (`PROPERTY_HEADS`) -> the names the sample and the losses use.
HEAD_NAMES = {
    "movable_embed": "movable",
    "rigid_embed": "rigid",
    "kinematic_embed": "articulation",
    "action_embed": "action",
    "axis_embed": "axis",
}


@dataclass
class ImageOutputs:
    """One image's raw outputs for its N real slots, in the model frame, float32 logits."""

    heads: dict[str, torch.Tensor]  # movable (N, 3), rigid (N, 2), articulation (N, 3), action (N, 3), axis (N, 3)
    mask_logits: torch.Tensor | None = None  # (N, 768, 1024)
    affordance_logits: torch.Tensor | None = None  # (N, 192, 256)
    depth: torch.Tensor | None = None  # (768, 1024) raw relative depth; None where no loss reads it


def depth_supervised(depth: torch.Tensor) -> torch.Tensor:
    """(B, 768, 1024) ground-truth depth -> (B,) bool: the images whose depth is trained, those
    whose top-left pixel is valid (the authors' rule, docs/training.md quirk Q5)."""
    return depth[:, 0, 0] > 0


def pad_image(image: torch.Tensor) -> torch.Tensor:
    """(B, 3, 768, 1024) model-frame images -> (B, 3, 1024, 1024), zeros below (the encoder's input)."""
    return F.pad(image, (0, 0, 0, MODEL_WIDTH - image.shape[-2]))


def embeddings(net: ThreeDOINet, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """(B, 256, 64, 64): the batch's cached encoder outputs, else the encoder run on its images."""
    if "embedding" in batch:
        return batch["embedding"]
    return net.image_encoder(pad_image(batch["image"]))


def decode_image(net: ThreeDOINet, embedding: torch.Tensor, keypoints: torch.Tensor, with_depth: bool) -> ImageOutputs:
    """One image's embedding (1, 256, 64, 64) and its real slots' keypoints (N, 2) int64 (x, y)
    model-frame pixels -> its outputs: the predictor's computation with autograd."""
    context = net.context(embedding)
    out = net.decode_queries(context, keypoints.float())
    depth = None
    if with_depth:
        depth = low_res_to_model_frame(net.decode_depth(context), (MODEL_HEIGHT, MODEL_WIDTH))[0]
    return ImageOutputs(
        heads={name: getattr(out, name) for name in HEAD_NAMES.values()},
        mask_logits=low_res_to_model_frame(out.mask_logits, (MODEL_HEIGHT, MODEL_WIDTH)),
        affordance_logits=low_res_to_model_frame(out.affordance_logits, (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH)),
        depth=depth,
    )


def forward(net: ThreeDOINet, batch: Mapping[str, torch.Tensor]) -> list[ImageOutputs]:
    """The batch's outputs, one ImageOutputs per image, for the slots where `valid` is True.

    With `mask_token` (B, Q, 256) in the batch only the property heads run (the heads mode).
    Otherwise the decoders run on each image (their queries batched, as the authors'), and the
    depth decoder only on the images `depth_supervised` picks, since no loss reads the others.
    """
    valid = batch["valid"]
    if "mask_token" in batch:
        heads = net.mask_decoder.properties
        return [
            ImageOutputs(heads={HEAD_NAMES[k]: v for k, v in heads(batch["mask_token"][b][valid[b]]).items()})
            for b in range(valid.shape[0])
        ]
    images = embeddings(net, batch)
    with_depth = depth_supervised(batch["depth"]).tolist()
    return [
        decode_image(net, images[b : b + 1], batch["keypoints"][b][valid[b]], with_depth[b])
        for b in range(valid.shape[0])
    ]
