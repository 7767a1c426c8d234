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


MAX_PIXELS = 4096 * 4096  # larger than any robot camera's frame: what one image may hold by default
_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
_PNG_START, _PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND"
_END_SLACK = 64  # bytes some encoders append after the end marker


def truncation(data: bytes) -> str | None:
    """Why encoded JPEG or PNG bytes are cut short (no end marker), else None. OpenCV decodes a
    truncated JPEG into an image grey below the cut, with only a warning on stderr."""
    tail = data[-_END_SLACK:]
    if data.startswith(_JPEG_START) and _JPEG_END not in tail:
        return "truncated JPEG (no end-of-image marker)"
    if data.startswith(_PNG_START) and _PNG_END not in tail:
        return "truncated PNG (no IEND chunk)"
    return None


_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame, not DHT/JPG/DAC
_JPEG_BARE_MARKERS = frozenset(range(0xD0, 0xDA)) | {0x01}  # RSTn, SOI, EOI, TEM: no length field


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) a PNG's IHDR or a JPEG's frame header declares, read without decoding;
    None if neither is found. What decoding would allocate is known before it does."""
    if data.startswith(_PNG_START) and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if not data.startswith(_JPEG_START):
        return None
    i = 2
    while i + 9 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker in _JPEG_BARE_MARKERS:
            i += 2
        elif marker in _JPEG_FRAME_MARKERS:
            return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
        else:
            i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def decode_image(data: bytes, flags: int, max_pixels: int | None = None) -> tuple[np.ndarray | None, str | None]:
    """cv2.imdecode of encoded bytes, refusing truncated JPEG/PNG and, given `max_pixels`, an image
    that declares more pixels (checked before decoding): (pixels, None), or (None, why)."""
    cut = truncation(data)
    if cut is not None:
        return None, cut
    if max_pixels is not None:
        size = declared_size(data)
        if size is not None and size[0] * size[1] > max_pixels:
            return None, f"{size[0]}x{size[1]} image is more than the {max_pixels} pixels allowed"
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if pixels is None:
        return None, "cannot decode image (unknown format or corrupt)"
    if max_pixels is not None and pixels.shape[0] * pixels.shape[1] > max_pixels:  # a header not found above
        return None, f"{pixels.shape[1]}x{pixels.shape[0]} image is more than the {max_pixels} pixels allowed"
    return pixels, None


def read_rgb(path: str | os.PathLike, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """An image file of at most `max_pixels` (its header's size, checked before decoding) as HxWx3
    uint8 RGB (EXIF orientation applied)."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such image file")
    bgr, why = decode_image(path.read_bytes(), cv2.IMREAD_COLOR, max_pixels)
    if bgr is None:
        raise ImageFileError(path, why)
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
        except (ValueError, OSError, EOFError) as exc:  # numpy's errors for foreign or cut-short files
            raise ImageFileError(path, f"not a plain numpy array ({' '.join(str(exc).split())})") from None
        if not isinstance(depth, np.ndarray):  # an .npz archive under another name
            raise ImageFileError(path, "not a plain numpy array (an .npz archive)")
    else:
        depth, why = decode_image(path.read_bytes(), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise ImageFileError(path, f"not a readable depth image: {why}")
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
