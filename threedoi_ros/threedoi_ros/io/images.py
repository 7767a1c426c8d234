"""Image and depth files, in one place: OpenCV reads BGR, answers a bad file with None rather than
an error, and writes non-atomically; here every read names the file in its error and every write
is atomic."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .files import atomic_path


class ImageFileError(ValueError):
    """An image file that is missing or cannot be decoded or written; the message names the file."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An image file as HxWx3 uint8 RGB (EXIF orientation applied)."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such image file")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageFileError(path, "cannot decode image (unknown format or corrupt)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth_file(path: str | os.PathLike) -> np.ndarray:
    """A registered depth file as (H, W) uint16 millimetres (16-bit PNG/TIFF) or float metres
    (32-bit float TIFF, .npy; see geometry.sensor_depth_to_metres). Never unpickles."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such depth file")
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ImageFileError(path, f"not a plain numpy array ({exc})") from None
    else:
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise ImageFileError(path, "not a readable depth image")
    if depth.ndim != 2:
        raise ImageFileError(path, f"a depth image has one channel, this one has shape {depth.shape}")
    if depth.dtype not in (np.uint16, np.float32, np.float64):
        raise ImageFileError(path, f"{depth.dtype} is not a depth encoding (16-bit millimetres or 32-bit float metres)")
    return depth


def write_image_file(dest: str | os.PathLike, pixels: np.ndarray) -> None:
    """Encode pixels (BGR, or one channel of uint8/uint16) in the format of dest's extension
    (PNG without one), atomically."""
    dest = Path(dest)
    ok, encoded = cv2.imencode(dest.suffix.lower() or ".png", pixels)
    if not ok:
        raise ImageFileError(dest, "cannot encode the image in this format")
    with atomic_path(dest) as tmp:
        tmp.write_bytes(encoded.tobytes())
