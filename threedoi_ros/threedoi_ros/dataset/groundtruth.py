"""Ground truth rasterised in the 768x1024 model frame, exactly as the authors' data loader does it.

Scores are only comparable with the paper's when the ground truth is drawn the same way: the
polygon is scaled and truncated to integer pixels before COCO's rasteriser sees it, and the
affordance point becomes CornerNet's Gaussian bump on the 192x256 map.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import pycocotools.mask as coco_mask
import torch
from torch.nn import functional as F

from ..network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, MODEL_HEIGHT, MODEL_WIDTH
from .annotation import Instance

AFFORDANCE_RADIUS = 5  # pixels of the 192x256 map (the authors' affordance_radius)
MIN_MASK_PIXELS = 10  # a mask takes part in the Mask column only when larger than this


@dataclass(frozen=True)
class InstanceGroundTruth:
    """One instance's targets in the model frame; None where the column has no ground truth."""

    mask: np.ndarray  # (768, 1024) bool, all False when no polygon
    box: np.ndarray | None  # (4,) normalised x1, y1, x2, y2
    axis: np.ndarray | None  # (4,) normalised segment, only when x1 > 0 (the authors' test)
    affordance: np.ndarray | None  # (192, 256) float32 Gaussian bump, peak 1

    @property
    def mask_valid(self) -> bool:
        return int(self.mask.sum()) > MIN_MASK_PIXELS


def polygon_mask(
    polygon: tuple[tuple[float, float], ...], size: tuple[int, int] = (MODEL_HEIGHT, MODEL_WIDTH)
) -> np.ndarray:
    """(height, width) bool mask of a normalised polygon: scale, truncate to int, COCO fill."""
    height, width = size
    if not polygon:
        return np.zeros(size, dtype=bool)
    points = np.array(polygon, dtype=np.float64) * np.array([width, height])
    flat = points.astype(int).reshape(-1)
    rle = coco_mask.merge(coco_mask.frPyObjects([flat], height, width))
    with warnings.catch_warnings():
        # pycocotools 2.0.11 passes copy=False to its own __array__ under numpy 2; harmless here.
        warnings.simplefilter("ignore", DeprecationWarning)
        return coco_mask.decode(rle).astype(bool)


def gaussian_kernel(radius: int) -> np.ndarray:
    """(2r+1, 2r+1) float64 Gaussian, sigma = diameter / 6, peak 1, values below eps * peak zeroed."""
    diameter = 2 * radius + 1
    sigma = diameter / 6
    offsets = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-(offsets[None, :] ** 2 + offsets[:, None] ** 2) / (2 * sigma * sigma))
    kernel[kernel < np.finfo(kernel.dtype).eps * kernel.max()] = 0
    return kernel


def draw_gaussian(heatmap: np.ndarray, center: tuple[int, int], radius: int = AFFORDANCE_RADIUS) -> None:
    """Raise `heatmap` in place to a Gaussian bump at integer (x, y), clipped at the borders (CornerNet)."""
    kernel = gaussian_kernel(radius)
    x, y = center
    height, width = heatmap.shape[:2]
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)
    region = heatmap[y - top : y + bottom, x - left : x + right]
    patch = kernel[radius - top : radius + bottom, radius - left : radius + right]
    np.maximum(region, patch, out=region)


def affordance_map(
    point: tuple[float, float], size: tuple[int, int] = (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH)
) -> np.ndarray:
    """(192, 256) float32 map with the bump at (int(x * 256), int(y * 192))."""
    height, width = size
    heatmap = np.zeros(size, dtype=np.float32)
    draw_gaussian(heatmap, (int(point[0] * width), int(point[1] * height)))
    return heatmap


def rasterize(instance: Instance) -> InstanceGroundTruth:
    axis = instance.axis if instance.axis is not None and instance.axis[0] > 0 else None
    return InstanceGroundTruth(
        mask=polygon_mask(instance.polygon),
        box=None if instance.box is None else np.array(instance.box, dtype=np.float32),
        axis=None if axis is None else np.array(axis, dtype=np.float32),
        affordance=None if instance.affordance is None else affordance_map(instance.affordance),
    )


def depth_to_model_frame(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metric depth (negative = invalid) -> (768, 1024) float32 by nearest neighbour.

    PyTorch's legacy "nearest" (source index floor(i * in / out)), as the authors resize it.
    """
    t = torch.from_numpy(np.ascontiguousarray(depth_m, dtype=np.float32))[None, None]
    return F.interpolate(t, size=(MODEL_HEIGHT, MODEL_WIDTH), mode="nearest")[0, 0].numpy()
