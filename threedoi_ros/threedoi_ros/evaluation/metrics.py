"""The paper's metrics (docs/metrics.md), formula for formula as the authors' evaluation computes them.

The authors evaluate in float32 (PyTorch tensors); the functions here do the same arithmetic in
numpy float32, so per-instance values agree with theirs to float32 rounding, edge cases
included: a NaN box IoU or EA-score counts as 0, a KL divergence may be infinite. Inputs are
batches of N instances in the 768x1024 model frame, coordinates normalised by (1024, 768).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..heads import box_centers, decode_axis, decode_axis_head, encode_axis
from ..inference.postprocess import resize_maps

NORMALISE_EPS = 1e-12  # affordance maps are divided by (sum + this)
ANGLE_EPS = 1e-5  # added to dx before the EA-score's atan
DEPTH_RANGE = (1e-5, 1.0)  # predicted relative depth is clamped to this before the fit
DEPTH_FIT_MIN = 1e-8  # pixels taking part in the least-squares fit: gt and prediction above this
DEPTH_THRESHOLDS = (1.25, 1.25**2, 1.25**3)


def _f32(values: object, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float32)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ValueError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


def box_iou(pred_boxes: object, gt_boxes: object) -> np.ndarray:
    """(N,) IoU of normalised xyxy boxes, pair by pair (DETR's box_iou diagonal); NaN -> 0."""
    p, g = _f32(pred_boxes, (4,), "pred_boxes"), _f32(gt_boxes, (4,), "gt_boxes")
    area_p = (p[:, 2] - p[:, 0]) * (p[:, 3] - p[:, 1])
    area_g = (g[:, 2] - g[:, 0]) * (g[:, 3] - g[:, 1])
    wh = np.clip(np.minimum(p[:, 2:], g[:, 2:]) - np.maximum(p[:, :2], g[:, :2]), 0, None)
    inter = wh[:, 0] * wh[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = inter / (area_p + area_g - inter)
    return np.where(np.isnan(iou), np.float32(0), iou)


def mask_iou(pred_masks: np.ndarray, gt_masks: np.ndarray) -> np.ndarray:
    """(N,) intersection over union of boolean masks (N, H, W)."""
    p, g = np.asarray(pred_masks, dtype=bool), np.asarray(gt_masks, dtype=bool)
    if p.shape != g.shape or p.ndim != 3:
        raise ValueError(f"masks: expected two (N, H, W) arrays of one shape, got {p.shape} and {g.shape}")
    inter = np.logical_and(p, g).sum(axis=(1, 2)).astype(np.float32)
    union = np.logical_or(p, g).sum(axis=(1, 2)).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        return inter / union


@dataclass(frozen=True)
class EAScore:
    """Per-instance (N,) float32: EA = (S_E * S_A)^2 with its midpoint and angle terms."""

    ea: np.ndarray
    se: np.ndarray
    sa: np.ndarray


def ea_score(pred_segments: object, gt_segments: object) -> EAScore:
    """EA-score of two lines given as normalised segments x1, y1, x2, y2 (the authors' axis_ops.ea_score)."""
    p, g = _f32(pred_segments, (4,), "pred_segments"), _f32(gt_segments, (4,), "gt_segments")
    dx = (p[:, 0] + p[:, 2]) / 2 - (g[:, 0] + g[:, 2]) / 2
    dy = (p[:, 1] + p[:, 3]) / 2 - (g[:, 1] + g[:, 3]) / 2
    se = np.maximum(1 - np.sqrt(dx**2 + dy**2), np.float32(0))
    with np.errstate(invalid="ignore", divide="ignore"):
        angle_p = np.arctan((p[:, 1] - p[:, 3]) / (p[:, 0] - p[:, 2] + ANGLE_EPS))
        angle_g = np.arctan((g[:, 1] - g[:, 3]) / (g[:, 0] - g[:, 2] + ANGLE_EPS))
    d = np.abs(angle_p - angle_g)
    d = np.minimum(d, np.float32(np.pi) - d)
    sa = 1 - d / np.float32(np.pi / 2)
    ea = (se * sa) ** 2
    return EAScore(np.where(np.isnan(ea), np.float32(0), ea), se, sa)


@dataclass(frozen=True)
class AxisScore:
    """The full axis pipeline's result: the score and the two border-to-border segments it compared."""

    score: EAScore
    pred_segments: np.ndarray  # (N, 4) float64
    gt_segments: np.ndarray  # (N, 4) float64


def border_segments(segments: object, centers: np.ndarray) -> np.ndarray:
    """Annotated segments encoded about `centers` and decoded back, so that they run border to border."""
    return decode_axis(encode_axis(np.asarray(segments, dtype=np.float64).reshape(-1, 4), centers), centers)


def axis_ea_score(pred_params: object, pred_boxes: object, gt_segments: object) -> AxisScore:
    """EA-score of the axis head against annotated axis segments, as the authors' evaluation does it:
    both lines are taken about the centre of the *predicted* box.
    """
    params = np.asarray(pred_params, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_segments, dtype=np.float64).reshape(-1, 4)
    centers = box_centers(np.asarray(pred_boxes, dtype=np.float64))
    if not (len(params) == len(centers) == len(gt)):
        raise ValueError(f"axis: {len(params)} predictions, {len(centers)} boxes, {len(gt)} ground-truth segments")
    pred_seg = decode_axis_head(params, centers)
    gt_seg = border_segments(gt, centers)
    return AxisScore(ea_score(pred_seg, gt_seg), pred_seg, gt_seg)


def _normalised_maps(maps: np.ndarray) -> np.ndarray:
    return maps / (maps.sum(axis=(1, 2), keepdims=True) + np.float32(NORMALISE_EPS))


def _affordance_pair(pred: object, gt: object) -> tuple[np.ndarray, np.ndarray]:
    p, g = np.asarray(pred, dtype=np.float32), np.asarray(gt, dtype=np.float32)
    if p.shape != g.shape or p.ndim != 3:
        raise ValueError(f"affordance: expected two (N, h, w) arrays of one shape, got {p.shape} and {g.shape}")
    return _normalised_maps(p), _normalised_maps(g)


def affordance_sim(pred_probs: object, gt_maps: object) -> np.ndarray:
    """(N,) histogram intersection: each map divided by (its sum + 1e-12), sum of the pixelwise min."""
    p, g = _affordance_pair(pred_probs, gt_maps)
    return np.minimum(p, g).sum(axis=(1, 2))


def affordance_kl(pred_probs: object, gt_maps: object) -> np.ndarray:
    """(N,) KL(gt || pred) with the same normalisation (F.kl_div semantics: 0 log 0 = 0); may be inf."""
    p, g = _affordance_pair(pred_probs, gt_maps)
    with np.errstate(divide="ignore", invalid="ignore"):
        g_log_g = np.where(g > 0, g * np.log(np.where(g > 0, g, 1)), np.float32(0))
        return (g_log_g - g * np.log(p)).sum(axis=(1, 2))


@dataclass(frozen=True)
class DepthScore:
    """One image's depth result after the least-squares fit gt ~ scale * pred + shift."""

    scale: float
    shift: float
    within: tuple[float, float, float]  # fraction of valid pixels with max(p/g, g/p) < 1.25, 1.25^2, 1.25^3
    pixels: int  # valid ground-truth pixels (g > 0)


def depth_alignment(pred_depth: np.ndarray, gt_depth: np.ndarray) -> DepthScore | None:
    """Score a raw relative depth map against metric ground truth (metres; <= 0 or NaN = invalid).

    As the authors: clamp the prediction to [1e-5, 1], resize it (bilinear) to the ground truth's
    size, fit scale and shift over pixels with g > 1e-8 and p > 1e-8 (np.polyfit, float32), then
    count threshold hits over pixels with g > 0. None when the image has no usable ground truth
    (every pixel invalid, or fewer than two pixels to fit).
    """
    gt = np.nan_to_num(np.asarray(gt_depth, dtype=np.float32), nan=-1.0)
    pred = np.clip(np.asarray(pred_depth, dtype=np.float32), *DEPTH_RANGE)
    if pred.ndim != 2 or gt.ndim != 2:
        raise ValueError(f"depth: expected two 2-D maps, got {pred.shape} and {gt.shape}")
    pred = resize_maps(pred[None], gt.shape)[0]
    fit = (gt > DEPTH_FIT_MIN) & (pred > DEPTH_FIT_MIN)
    valid = gt > 0
    if fit.sum() < 2 or not valid.any():
        return None
    with warnings.catch_warnings():  # a constant prediction (an untrained model): the least-squares fit, silently
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        scale, shift = np.polyfit(pred[fit], gt[fit], deg=1)
    metric = (scale * pred + shift)[valid]
    g = gt[valid]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(metric / g, g / metric)
    n = np.float32(valid.sum())
    within = tuple(float(np.float32((ratio < t).sum()) / n) for t in DEPTH_THRESHOLDS)
    return DepthScore(float(scale), float(shift), within, int(valid.sum()))  # type: ignore[arg-type]
