"""From a user's image and pixel points to the network's input frame.

The model frame is 1024 wide x 768 high (the authors' evaluation resolution); the encoder sees it
zero-padded at the bottom to 1024 x 1024.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from ..io.images import MAX_PIXELS
from ..network.config import MODEL_HEIGHT, MODEL_WIDTH

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class InputLimits:
    """What one call may ask, so that a single image or request can never make the model work for
    minutes or allocate without bound: each query costs a few maps at the image's resolution."""

    max_pixels: int = MAX_PIXELS
    max_queries: int = 32

    def __post_init__(self) -> None:
        if self.max_pixels < 1 or not 1 <= self.max_queries <= 255:  # 255: the mono8 label image's labels
            raise ValueError(f"input limits: max_pixels >= 1 and max_queries in 1..255, got {self}")


DEFAULT_LIMITS = InputLimits()


def validate_image(rgb: object, name: str = "rgb", limits: InputLimits = DEFAULT_LIMITS) -> np.ndarray:
    """The image as an HxWx3 uint8 array, or ValueError naming what is wrong with it."""
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"{name}: expected dtype uint8, got {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name}: expected shape (H, W, 3), got {rgb.shape}")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"{name}: empty image of shape {rgb.shape}")
    if rgb.shape[0] * rgb.shape[1] > limits.max_pixels:
        raise ValueError(f"{name}: {rgb.shape[1]}x{rgb.shape[0]} is more than the {limits.max_pixels} pixels allowed")
    return rgb


def image_to_input(rgb: np.ndarray, device: torch.device) -> torch.Tensor:
    """HxWx3 uint8 RGB -> (1, 3, 1024, 1024) float32: resize to 768x1024, normalise, pad bottom.

    Plain bilinear (half-pixel centres, no antialiasing), as in the authors' evaluation. They
    normalised before resizing; resizing first gives the same values up to float rounding (the
    bilinear weights sum to one) and normalises 0.8 rather than 2 million pixels of a 1080p
    image. An image already 1024x768 is not resampled.
    """
    x = torch.from_numpy(np.ascontiguousarray(rgb)).to(device).permute(2, 0, 1).unsqueeze(0).float()
    if x.shape[-2:] != (MODEL_HEIGHT, MODEL_WIDTH):
        x = F.interpolate(x, size=(MODEL_HEIGHT, MODEL_WIDTH), mode="bilinear", align_corners=False)
    mean = torch.tensor(IMAGENET_MEAN, device=device)[:, None, None] * 255.0
    std = torch.tensor(IMAGENET_STD, device=device)[:, None, None] * 255.0
    out = x.new_empty((1, 3, MODEL_WIDTH, MODEL_WIDTH))
    out[..., MODEL_HEIGHT:, :] = 0
    torch.sub(x, mean, out=out[..., :MODEL_HEIGHT, :]).div_(std)
    return out


def validate_points(
    points: object, image_size: tuple[int, int], name: str = "points", limits: InputLimits = DEFAULT_LIMITS
) -> np.ndarray:
    """(N, 2) float64 pixel points (x, y) inside an image of (height, width), or ValueError."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name}: not a sequence of (x, y) numbers ({exc})") from None
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: no query points")
    if arr.shape[0] > limits.max_queries:
        raise ValueError(f"{name}: {arr.shape[0]} query points, more than the {limits.max_queries} allowed per call")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"{name}: point {int(np.argmax(bad))} is not finite: {arr[bad][0].tolist()}")
    height, width = image_size
    outside = (arr[:, 0] < 0) | (arr[:, 0] >= width) | (arr[:, 1] < 0) | (arr[:, 1] >= height)
    if outside.any():
        i = int(np.argmax(outside))
        raise ValueError(f"{name}: point {i} {arr[i].tolist()} is outside the {width}x{height} image")
    return arr


def points_to_model(points: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Pixel points of an image of (height, width) -> integer model-frame pixels (N, 2) int64.

    Scaled by (1024 / W, 768 / H) and truncated, as the authors' evaluation turns annotated points
    into model pixels (int(x_norm * 1024), int(y_norm * 768)); the prompt encoder then takes the
    pixel centre.
    """
    height, width = image_size
    scaled = points * np.array([MODEL_WIDTH / width, MODEL_HEIGHT / height])
    model = np.floor(scaled).astype(np.int64)
    return np.minimum(model, np.array([MODEL_WIDTH - 1, MODEL_HEIGHT - 1]))
