"""From the decoders' 256x256 maps to the model frame, and from the model frame to the user's image."""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch.nn import functional as F

from ..network.config import LOW_RES, LOW_RES_ROWS_USED, MODEL_HEIGHT, MODEL_WIDTH


@functools.lru_cache(maxsize=8)
def _frame_operators(size: tuple[int, int], device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Row (size[0], 193) and column (size[1], 256) matrices of the authors' resampling chain.

    Bilinear resampling is separable and linear, so "up to 1024x1024, keep the top 768 rows,
    resize to `size`" is rows @ map @ cols.T. The matrices are that chain applied to the identity,
    built in float64 once per size; the row matrix keeps only the low-res rows the frame reads
    (its other columns are zero). Made outside inference mode, so that training can use them.
    """
    with torch.inference_mode(False):
        eye = torch.eye(LOW_RES, dtype=torch.float64)[None, None]
        rows = F.interpolate(eye, size=(MODEL_WIDTH, LOW_RES), mode="bilinear", align_corners=False)
        rows = F.interpolate(rows[..., :MODEL_HEIGHT, :], size=(size[0], LOW_RES), mode="bilinear", align_corners=False)
        cols = F.interpolate(eye, size=(LOW_RES, MODEL_WIDTH), mode="bilinear", align_corners=False)
        cols = F.interpolate(cols, size=(LOW_RES, size[1]), mode="bilinear", align_corners=False)[0, 0].T
        return rows[0, 0, :, :LOW_RES_ROWS_USED].float().to(device), cols.float().to(device)


def low_res_to_model_frame(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, R, 256) maps over the padded square -> (N, *size) over the 768x1024 model frame, for
    the top R >= 193 of the 256 rows (the frame reads no others).

    What the authors do (bilinear up to 1024x1024, keep the top 768 rows, i.e. the unpadded image,
    bilinear to `size`) in one step, without the 1024x1024 intermediate. At the model frame's own
    size the last resize is the identity, and the chain is a 4x upsampling of just the low-res rows
    that the kept rows read (a tenth of the arithmetic of the two matrices).
    """
    if maps.shape[-2] < LOW_RES_ROWS_USED:
        raise ValueError(f"maps: the model frame reads the top {LOW_RES_ROWS_USED} rows, got {maps.shape[-2]}")
    maps = maps[:, :LOW_RES_ROWS_USED].float()
    if tuple(size) == (MODEL_HEIGHT, MODEL_WIDTH):
        scale = MODEL_WIDTH // LOW_RES
        up = F.interpolate(
            maps[None], size=(LOW_RES_ROWS_USED * scale, MODEL_WIDTH), mode="bilinear", align_corners=False
        )
        return up[0, :, :MODEL_HEIGHT]
    rows, cols = _frame_operators(tuple(size), str(maps.device))
    return rows @ maps @ cols.T


def resize_maps(maps: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N, h, w) float maps -> (N, *size) with the same bilinear (half-pixel) rule; identity if equal.

    A strided float32 array (the model frame is a crop) is read in place rather than copied first."""
    if maps.shape[-2:] == tuple(size):
        return maps
    maps = np.asarray(maps, dtype=np.float32)
    if min(maps.strides) < 0:  # torch cannot view reversed axes
        maps = np.ascontiguousarray(maps)
    return resize_tensor_maps(torch.from_numpy(maps), size).numpy()


def resize_tensor_maps(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """`resize_maps` for (N, h, w) float32 maps on any device, on that device.

    The maps are resized as the channels of one image: the same arithmetic per pixel, and faster
    than N one-channel images."""
    if maps.shape[-2:] == tuple(size):
        return maps
    return F.interpolate(maps[None], size=tuple(size), mode="bilinear", align_corners=False)[0]


def box_from_mask(mask: np.ndarray) -> np.ndarray:
    """`boxes_from_masks` of one (H, W) bool mask, as a (4,) float32 array."""
    return boxes_from_masks(torch.from_numpy(np.asarray(mask, dtype=bool))[None])[0].numpy()


def boxes_from_masks(masks: torch.Tensor) -> torch.Tensor:
    """(N, H, W) bool model-frame masks -> (N, 4) float32 tight boxes (x_min, y_min, x_max, y_max)
    normalised by (W, H), on the masks' device (no synchronisation with the host).

    Max is inclusive (pixel indices). An empty mask gives the full-image box, as the authors'
    evaluation does.
    """
    height, width = masks.shape[-2:]
    cols, rows = masks.any(dim=-2), masks.any(dim=-1)  # (N, W), (N, H)

    def first_last(occupied: torch.Tensor, full: int) -> tuple[torch.Tensor, torch.Tensor]:
        index = torch.arange(occupied.shape[-1], device=occupied.device)
        first = torch.where(occupied, index, full).amin(dim=-1)
        last = torch.where(occupied, index, -1).amax(dim=-1)
        empty = ~occupied.any(dim=-1)
        return torch.where(empty, 0, first), torch.where(empty, full - 1, last)

    x0, x1 = first_last(cols, width)
    y0, y1 = first_last(rows, height)
    scale = torch.tensor([width, height, width, height], dtype=torch.float64, device=masks.device)
    return (torch.stack([x0, y0, x1, y1], dim=-1).double() / scale).float()
