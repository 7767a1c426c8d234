"""The pinhole camera: from pixels to rays in the camera optical frame and back.

Pixel coordinates are those of the query points and of a ROS CameraInfo / OpenCV: x right, y down,
the centre of pixel (0, 0) at (0.0, 0.0). The optical frame is x right, y down, z forward, in metres.
Lens distortion is not modelled: give rectified images (or accept the error of a raw one).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import yaml

DEFAULT_HFOV_RAD = 1.0  # the authors' horizontal field of view when none is known


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point in pixels of one image of `width` x `height` pixels.

    `calibrated` is False for the authors' default (no camera information was given), so results
    can say that their metric scale rests on an assumed field of view.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    calibrated: bool = True

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"intrinsics: fx, fy, cx, cy must be finite, got {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics: image size must be positive integers, got {self.width}x{self.height}")

    @classmethod
    def from_matrix(cls, k: object, width: int, height: int) -> Intrinsics:
        """From a 3x3 camera matrix K, or its 9 values row by row (CameraInfo.k)."""
        try:
            matrix = np.asarray(k, dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise ValueError(f"intrinsics: expected a 3x3 camera matrix or 9 numbers, got {np.shape(k)}") from None
        if not np.isfinite(matrix).all():
            raise ValueError("intrinsics: camera matrix has non-finite entries")
        if not np.allclose(matrix[2], (0.0, 0.0, 1.0)):
            raise ValueError(
                f"intrinsics: not a pinhole camera matrix (last row {matrix[2].tolist()}, expected [0, 0, 1])"
            )
        if abs(matrix[0, 1]) > 1e-6 * abs(matrix[0, 0]) or abs(matrix[1, 0]) > 1e-6 * abs(matrix[1, 1]):
            raise ValueError(
                f"intrinsics: skewed camera matrices are not supported (K[0,1]={matrix[0, 1]}, K[1,0]={matrix[1, 0]})"
            )
        return cls(
            float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2]), int(width), int(height)
        )

    @classmethod
    def default(cls, width: int, height: int, hfov_rad: float = DEFAULT_HFOV_RAD) -> Intrinsics:
        """The authors' assumption: square pixels, horizontal FOV `hfov_rad`, principal point at the centre."""
        if not 0.0 < hfov_rad < math.pi:
            raise ValueError(f"intrinsics: horizontal field of view must be in (0, pi) radians, got {hfov_rad}")
        focal = width / 2.0 / math.tan(hfov_rad / 2.0)
        return cls(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height), calibrated=False)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> Intrinsics:
        """Read a ROS camera_calibration file (image_width, image_height, camera_matrix rows/cols/data)."""
        with open(path, encoding="utf-8") as f:
            try:
                doc = yaml.safe_load(f)
            except yaml.YAMLError as exc:
                raise ValueError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{path}: expected a camera_calibration mapping, got {type(doc).__name__}")
        missing = [key for key in ("image_width", "image_height", "camera_matrix") if key not in doc]
        if missing:
            raise ValueError(f"{path}: missing {', '.join(missing)} (expected a ROS camera_calibration YAML)")
        matrix = doc["camera_matrix"]
        if not isinstance(matrix, dict) or matrix.get("rows") != 3 or matrix.get("cols") != 3:
            raise ValueError(f"{path}: camera_matrix must have rows: 3, cols: 3 and data")
        data = matrix.get("data")
        if not isinstance(data, list) or len(data) != 9:
            raise ValueError(f"{path}: camera_matrix.data must be a list of 9 numbers")
        width, height = doc["image_width"], doc["image_height"]
        if not isinstance(width, int) or not isinstance(height, int):
            raise ValueError(f"{path}: image_width and image_height must be integers, got {width!r}, {height!r}")
        try:
            return cls.from_matrix(data, width, height)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(height, width), the shape of the images these intrinsics describe."""
        return self.height, self.width

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera for the image resized (not cropped) to `width` x `height`.

        With pixel centres at integers a resize maps u to (u + 0.5) * s - 0.5, the same half-pixel
        rule the predictor's bilinear resizes use; focal lengths scale by s per axis.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            int(width),
            int(height),
            self.calibrated,
        )

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) float64 viewing directions scaled to z = 1."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        return np.stack(
            [(pixels[:, 0] - self.cx) / self.fx, (pixels[:, 1] - self.cy) / self.fy, np.ones(len(pixels))], axis=1
        )

    def back_project(self, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """(N, 2) pixels with depth along z (as depth images store it) -> (N, 3) points in metres."""
        return self.rays(pixels) * np.asarray(depth_m, dtype=np.float64).reshape(-1, 1)

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) points in front of the camera (z > 0) -> (N, 2) float64 pixels; ValueError otherwise."""
        points_m = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        z = points_m[:, 2]
        if not (z > 0).all():
            raise ValueError(f"project: {int((~(z > 0)).sum())} of {len(z)} points are not in front of the camera")
        return np.stack([self.fx * points_m[:, 0] / z + self.cx, self.fy * points_m[:, 1] / z + self.cy], axis=1)
