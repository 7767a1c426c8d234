"""Every loss term the authors optimise (docs/training.md, "Losses"), as functions of tensors, and
`loss_terms`, which runs the network on a batch and returns them with their weighted sum.

Each term is normalised over the batch it is given, as the authors normalise over one process's
batch (quirk Q8): a mean over the annotated slots for the classifications, a sum over the
selected slots divided by their count for masks, affordance and axis, and MiDaS's reductions for
depth. A term with nothing to select is a constant 0. Box, EA-score and VNL terms are not
computed: their weight is 0 or there is no box head (quirks Q4, Q9).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch.nn import functional as F

from ..dataset.groundtruth import MIN_MASK_PIXELS
from ..heads import HEADS, box_centers, encode_axis
from ..network.model import ThreeDOINet
from .forward import ImageOutputs, forward
from .sample import IGNORE

FOCAL_GAMMA = 2.0
MASK_FOCAL_ALPHA = 0.25
AFFORDANCE_FOCAL_ALPHA = 0.95  # positives 0.95, negatives 0.05 (the authors' affordance_focal_alpha)
DICE_SMOOTHING = 1.0
DEPTH_VALID = 1e-8  # ground-truth depth above this takes part in the depth loss
DEPTH_EPS = 1e-6  # in the scale of the shift-and-scale alignment, and in 1 / (depth + eps)
DEPTH_LSQ_EPS = 1e-6  # added to the determinant of the least-squares fit
DEPTH_SCALES = 4  # the gradient term at strides 1, 2, 4, 8
DEPTH_GRADIENT_WEIGHT = 0.1  # MiDaS loss: shift-and-scale MAE + 0.1 x gradient matching


@dataclass(frozen=True)
class LossWeights:
    """The weight of each term in `total`. The defaults are the authors' training config
    (configs/sam.yaml); `paper()` gives the paper's (affordance 100, axis angle 1)."""

    movable: float = 0.5
    rigid: float = 0.5
    articulation: float = 0.5
    action: float = 0.5
    mask_focal: float = 2.0
    mask_dice: float = 2.0  # the authors' loop weights the dice term by lbd_mask, as the focal term
    affordance: float = 400.0
    axis_angle: float = 2.0
    axis_offset: float = 10.0
    depth: float = 1.0

    @classmethod
    def paper(cls) -> LossWeights:
        return cls(affordance=100.0, axis_angle=1.0)

    @classmethod
    def preset(cls, name: str) -> LossWeights:
        """The weights named `name`: "sam" (the authors' config, the default) or "paper"."""
        if name not in PRESETS:
            raise ValueError(f"loss weights: expected one of {', '.join(PRESETS)}, got {name!r}")
        return cls.paper() if name == "paper" else cls()

    def total(self, terms: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The weighted sum of the terms given (every field that is a key of `terms`)."""
        parts = [getattr(self, f.name) * terms[f.name] for f in fields(self) if f.name in terms]
        return torch.stack(parts).sum()


PRESETS = ("sam", "paper")
TERMS = tuple(f.name for f in fields(LossWeights))
HEAD_TERMS = ("movable", "rigid", "articulation", "action", "axis_angle", "axis_offset")  # the heads mode's


def sigmoid_focal(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float = FOCAL_GAMMA
) -> torch.Tensor:
    """(M, ...) logits and targets in [0, 1] (soft targets allowed) -> (M,) the focal loss
    alpha_t (1 - p_t)^gamma BCE averaged over each map's pixels (the DETR/RetinaNet formula the
    authors use: p_t = p t + (1 - p)(1 - t), alpha_t = alpha t + (1 - alpha)(1 - t))."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * ce * (1 - p_t) ** gamma).flatten(1).mean(1)


def dice(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(M, ...) logits and targets -> (M,) 1 - (2 sum p t + 1) / (sum p + sum t + 1), p = sigmoid."""
    p = torch.sigmoid(logits).flatten(1)
    t = targets.flatten(1)
    return 1 - (2 * (p * t).sum(1) + DICE_SMOOTHING) / (p.sum(1) + t.sum(1) + DICE_SMOOTHING)


def classification(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """(M, k) logits, (M,) int64 labels -> softmax cross-entropy averaged over the labels that are
    not IGNORE; a constant 0 when every label is (torch would return NaN)."""
    if not bool((labels != IGNORE).any()):
        return logits.new_zeros(())
    return F.cross_entropy(logits, labels, ignore_index=IGNORE)


def axis_targets(axis: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """(M, 4) annotated segments and (M, 4) ground-truth boxes -> (M, 3) float32 targets
    (sin 2t, cos 2t, r) of the line (x - cx) cos t + (y - cy) sin t = r about the box centre,
    t folded into [0, pi) (`heads.encode_axis`, the authors' conversion)."""
    segments = axis.detach().double().cpu().numpy()
    centers = box_centers(box.detach().double().cpu().numpy())
    return torch.from_numpy(encode_axis(segments, centers).astype(np.float32)).to(axis.device)


def axis_errors(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(M, 3) raw axis-head outputs and targets -> summed L1 errors (angle, offset): the angle
    part on (sin 2t, cos 2t) after scaling the prediction's to unit length, the offset on r as
    predicted (unclamped)."""
    unit = F.normalize(pred[:, :2], dim=1)
    return (unit - target[:, :2]).abs().sum(), (pred[:, 2] - target[:, 2]).abs().sum()


def robust_alignment(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(H, W) values aligned over the pixels of `mask`: (v - t) / (s + 1e-6) with t their median
    (the lower middle value for an even count, as torch's) and s = sum |v - t| / (count + 1)."""
    selected = values[mask]
    shift = selected.median()
    scale = (selected - shift).abs().sum() / (selected.numel() + 1)
    return (values - shift) / (scale + DEPTH_EPS)


def inverse_depth_fit(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Least-squares scale and shift of `pred` onto `gt` over `mask` (2x2 normal equations, the
    determinant + 1e-6; scale = shift = 0 where it is 0), applied: scale * pred + shift."""
    m = mask.to(pred.dtype)
    a00, a01, a11 = (m * pred * pred).sum(), (m * pred).sum(), m.sum()
    b0, b1 = (m * pred * gt).sum(), (m * gt).sum()
    det = a00 * a11 - a01 * a01
    solvable = det != 0
    scale = torch.where(solvable, (a11 * b0 - a01 * b1) / (det + DEPTH_LSQ_EPS), torch.zeros_like(det))
    shift = torch.where(solvable, (-a01 * b0 + a00 * b1) / (det + DEPTH_LSQ_EPS), torch.zeros_like(det))
    return scale * pred + shift


def gradient_matching(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """MiDaS's gradient term of one image at one scale: the L1 of the horizontal and vertical
    differences of mask * (pred - gt) between neighbouring valid pixels, divided by the valid
    pixel count (0 for none)."""
    m = mask.to(pred.dtype)
    diff = m * (pred - gt)
    along_x = ((diff[:, 1:] - diff[:, :-1]).abs() * m[:, 1:] * m[:, :-1]).sum()
    along_y = ((diff[1:] - diff[:-1]).abs() * m[1:] * m[:-1]).sum()
    count = m.sum()
    return torch.where(count > 0, (along_x + along_y) / count.clamp(min=1), torch.zeros_like(count))


@dataclass
class DepthParts:
    """One image's share of the depth loss (MidasLoss, alpha 0.1, 4 scales, image-based)."""

    abs_error: torch.Tensor  # sum over valid pixels of |aligned pred - aligned gt| (batch-based term)
    pixels: int  # valid pixels
    gradient: torch.Tensor  # the gradient term summed over the scales (image-based)


def depth_parts(pred: torch.Tensor, gt: torch.Tensor) -> DepthParts:
    """(768, 1024) raw predicted depth and metric ground truth (<= 1e-8 invalid) -> its share.

    The prediction is clamped to [0, 1] first (no gradient outside, quirk Q10). The first term
    aligns prediction and ground truth in depth by median and mean deviation; the second fits the
    prediction's inverse depth to the ground truth's by least squares and compares neighbouring
    differences at strides 1, 2, 4 and 8."""
    pred = pred.clamp(0, 1)
    mask = gt > DEPTH_VALID
    abs_error = (robust_alignment(pred, mask) - robust_alignment(gt, mask)).abs()[mask].sum()
    inv_gt = 1 / (gt + DEPTH_EPS)
    fitted = inverse_depth_fit(1 / (pred + DEPTH_EPS), inv_gt, mask)
    gradient = sum(
        gradient_matching(fitted[::step, ::step], inv_gt[::step, ::step], mask[::step, ::step])
        for step in (2**k for k in range(DEPTH_SCALES))
    )
    return DepthParts(abs_error, int(mask.sum()), gradient)


def depth_loss(parts: list[DepthParts], like: torch.Tensor) -> torch.Tensor:
    """The batch's depth term: sum of absolute errors / all valid pixels + 0.1 x the mean gradient
    term over the images; a constant 0 without depth images (`like` gives dtype and device)."""
    if not parts:
        return like.new_zeros(())
    pixels = sum(part.pixels for part in parts)
    ssi = sum(part.abs_error for part in parts) / pixels if pixels else like.new_zeros(())
    return ssi + DEPTH_GRADIENT_WEIGHT * sum(part.gradient for part in parts) / len(parts)


def _mean_over(sums: list[torch.Tensor], count: int, like: torch.Tensor) -> torch.Tensor:
    return torch.stack(sums).sum() / count if count else like.new_zeros(())


def image_losses(outputs: list[ImageOutputs], batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The unweighted terms of a batch from its outputs (`forward.forward`) and targets."""
    valid = batch["valid"]
    heads = {name: torch.cat([out.heads[name] for out in outputs]) for name in outputs[0].heads}
    like = heads["movable"]
    terms = {head: classification(heads[head], batch[head][valid]) for head in HEADS}
    axis, box = batch["axis"][valid], batch["bbox"][valid]
    has_axis = axis[:, 0] > 0  # x1 strictly positive (quirk Q6)
    count = int(has_axis.sum())
    terms["axis_angle"] = terms["axis_offset"] = like.new_zeros(())
    if count:
        angle, offset = axis_errors(heads["axis"][has_axis], axis_targets(axis[has_axis], box[has_axis]))
        terms["axis_angle"], terms["axis_offset"] = angle / count, offset / count
    if outputs[0].mask_logits is None:
        return terms
    focal, dices, masks, affordance, affordances, depths = [], [], 0, [], 0, []
    for b, out in enumerate(outputs):
        gt = batch["masks"][b][valid[b]]
        kept = gt.flatten(1).sum(1) > MIN_MASK_PIXELS
        if kept.any():
            logits, target = out.mask_logits[kept], gt[kept].to(like.dtype)
            focal.append(sigmoid_focal(logits, target, MASK_FOCAL_ALPHA).sum())
            dices.append(dice(logits, target).sum())
            masks += int(kept.sum())
        has_affordance = batch["affordance"][b][valid[b]][:, 0] > -0.5
        if has_affordance.any():
            maps = batch["affordance_map"][b][valid[b]][has_affordance]
            affordance.append(sigmoid_focal(out.affordance_logits[has_affordance], maps, AFFORDANCE_FOCAL_ALPHA).sum())
            affordances += int(has_affordance.sum())
        if out.depth is not None:
            depths.append(depth_parts(out.depth, batch["depth"][b]))
    terms["mask_focal"] = _mean_over(focal, masks, like)
    terms["mask_dice"] = _mean_over(dices, masks, like)
    terms["affordance"] = _mean_over(affordance, affordances, like)
    terms["depth"] = depth_loss(depths, like)
    return terms


def loss_terms(
    net: ThreeDOINet, batch: Mapping[str, torch.Tensor], weights: LossWeights = LossWeights()
) -> dict[str, torch.Tensor]:
    """Run the network on a collated batch and return its loss terms, 0-dim tensors: movable,
    rigid, articulation, action, mask_focal, mask_dice, affordance, axis_angle, axis_offset,
    depth (each unweighted, normalised over this batch) and total (their weighted sum).

    A batch with `mask_token` (the heads mode) gives only the HEAD_TERMS and their total: the
    other terms do not depend on the property heads."""
    terms = image_losses(forward(net, batch), batch)
    order = [name for name in TERMS if name in terms]
    out = {name: terms[name] for name in order}
    out["total"] = weights.total(out)
    return out
