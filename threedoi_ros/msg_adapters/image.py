"""sensor_msgs/Image and CompressedImage <-> numpy.

Readers accept any object with the standard field names (rclpy messages, rosbags messages);
writers fill a message class given by the caller, so the same code serves the node and the bags.
Every reader checks the message against its own header fields and raises ValueError naming what
is wrong (the node logs it and skips the message).
"""

from __future__ import annotations

from typing import Any, TypeVar

import cv2
import numpy as np

from threedoi_ros.inference.preprocess import DEFAULT_LIMITS
from threedoi_ros.io.images import decode_image

from .messages import make_message, uint8_sequence

M = TypeVar("M")

# encoding -> (channels, numpy dtype, conversion to RGB or None for single-channel data)
COLOR_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}
DEPTH_ENCODINGS: dict[str, np.dtype] = {"16UC1": np.dtype(np.uint16), "32FC1": np.dtype(np.float32)}


MAX_PIXELS = DEFAULT_LIMITS.max_pixels


def _pixels(msg: Any, channels: int, dtype: np.dtype, max_pixels: int) -> np.ndarray:
    """The (H, W, C) view of an Image's data after checking width, height, step and size."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ValueError(f"image is empty ({width}x{height})")
    if height * width > max_pixels:
        raise ValueError(f"image is {width}x{height}, more than the {max_pixels} pixels allowed")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise ValueError(f"step {step} is less than width x pixel size = {row_bytes} bytes")
    data = msg.data
    size = len(data)
    if size != step * height:
        raise ValueError(
            f"data has {size} bytes, expected step x height = {step * height} (truncated or padded message)"
        )
    try:
        buffer = np.frombuffer(data, dtype=np.uint8)  # bytes, array.array, numpy: no copy
    except TypeError:
        buffer = np.frombuffer(bytes(data), dtype=np.uint8)
    rows = buffer.reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(dtype)
    if int(getattr(msg, "is_bigendian", 0)) and dtype.itemsize > 1:
        pixels = pixels.byteswap()
    return pixels.reshape(height, width, channels)


def image_to_rgb(msg: Any, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """A colour or mono8 Image of at most `max_pixels` -> HxWx3 uint8 RGB."""
    encoding = str(msg.encoding)
    if encoding not in COLOR_ENCODINGS:
        raise ValueError(f"unsupported image encoding {encoding!r} (supported: {', '.join(COLOR_ENCODINGS)})")
    channels, conversion = COLOR_ENCODINGS[encoding]
    pixels = _pixels(msg, channels, np.dtype(np.uint8), max_pixels)
    if conversion is None:
        return pixels
    return cv2.cvtColor(pixels, conversion)


def compressed_to_rgb(msg: Any, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """A CompressedImage (jpeg or png) of at most `max_pixels` -> HxWx3 uint8 RGB; the size its
    header declares is checked before anything is decoded."""
    fmt = str(msg.format).lower()
    if "jpeg" not in fmt and "jpg" not in fmt and "png" not in fmt:
        raise ValueError(f"unsupported compressed format {msg.format!r} (supported: jpeg, png)")
    data = bytes(msg.data)
    if not data:
        raise ValueError("compressed image has no data")
    bgr, why = decode_image(data, cv2.IMREAD_COLOR, max_pixels)
    if bgr is None:
        raise ValueError(f"compressed image ({msg.format}, {len(data)} bytes): {why}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def depth_to_array(msg: Any, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """A registered depth Image -> (H, W) uint16 millimetres (16UC1) or float32 metres (32FC1).

    The unit follows the encoding, as in ROS; `threedoi_ros.geometry.sensor_depth_to_metres`
    turns either into metres.
    """
    encoding = str(msg.encoding)
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"unsupported depth encoding {encoding!r} (supported: 16UC1 in mm, 32FC1 in m)")
    return _pixels(msg, 1, DEPTH_ENCODINGS[encoding], max_pixels)[..., 0]


def array_to_image(array: np.ndarray, encoding: str, header: Any, image_cls: type[M]) -> M:
    """A numpy image -> an Image message of `image_cls` (mono8, bgr8, rgb8, 32FC1, 16UC1)."""
    arr = np.ascontiguousarray(array)
    expected = {
        "mono8": (np.uint8, 1),
        "bgr8": (np.uint8, 3),
        "rgb8": (np.uint8, 3),
        "32FC1": (np.float32, 1),
        "16UC1": (np.uint16, 1),
    }
    if encoding not in expected:
        raise ValueError(f"cannot write encoding {encoding!r}")
    dtype, channels = expected[encoding]
    if arr.dtype != dtype or (arr.shape[2] if arr.ndim == 3 else 1) != channels or arr.ndim not in (2, 3):
        raise ValueError(
            f"{encoding} needs a {dtype.__name__} array with {channels} channel(s), got {arr.dtype} {arr.shape}"
        )
    return make_message(
        image_cls,
        header=header,
        height=int(arr.shape[0]),
        width=int(arr.shape[1]),
        encoding=encoding,
        is_bigendian=0,
        step=int(arr.shape[1] * channels * arr.dtype.itemsize),
        data=uint8_sequence(image_cls, arr),
    )


def rgb_to_compressed(rgb: np.ndarray, fmt: str, header: Any, compressed_cls: type[M], quality: int = 90) -> M:
    """HxWx3 RGB -> CompressedImage (format "jpeg" or "png"), as image_transport names them."""
    return bgr_to_compressed(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), fmt, header, compressed_cls, quality)


def bgr_to_compressed(bgr: np.ndarray, fmt: str, header: Any, compressed_cls: type[M], quality: int = 90) -> M:
    """HxWx3 BGR (what OpenCV draws) -> CompressedImage; `quality` is JPEG's (1..100, ignored for png)."""
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(quality)]) if fmt == "jpeg" else (".png", [])
    ok, encoded = cv2.imencode(ext, bgr, params)
    if not ok:
        raise ValueError(f"could not encode the image as {fmt}")
    return make_message(compressed_cls, header=header, format=fmt, data=uint8_sequence(compressed_cls, encoded))
