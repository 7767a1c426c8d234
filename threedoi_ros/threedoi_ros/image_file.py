"""Photos from disk, in one place: OpenCV reads BGR and answers a bad file with None, not an error."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class ImageFileError(ValueError):
    """An image file that is missing or cannot be decoded; the message names the file."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file as HxWx3 uint8 RGB (EXIF orientation applied)."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such image file")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageFileError(path, "cannot decode image (unknown format or corrupt)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
