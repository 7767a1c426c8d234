"""Synthetic scenes with known geometry for the 3D-interaction tests: a planar rectangle (a door or a
drawer front) at a known pose, rendered exactly into a mask and a depth image by ray casting."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from threedoi_ros.geometry import Intrinsics

BACKGROUND_DEPTH_M = 4.0


@dataclass(frozen=True)
class PlanarPart:
    intrinsics: Intrinsics
    mask: np.ndarray  # (H, W) bool
    depth_m: np.ndarray  # (H, W) float32: the part where the mask is, a far wall elsewhere
    centre_m: np.ndarray
    across: np.ndarray  # unit, along the part's width (towards its free edge for a door)
    down: np.ndarray  # unit, along its height
    width_m: float
    height_m: float

    @property
    def normal(self) -> np.ndarray:
        """Unit normal towards the camera."""
        n = np.cross(self.across, self.down)
        return n if n @ self.centre_m < 0 else -n

    def point(self, a: float, b: float) -> np.ndarray:
        """The part's point at fractions a (across, -0.5..0.5) and b (down)."""
        return self.centre_m + a * self.width_m * self.across + b * self.height_m * self.down

    def pixel(self, point_m: np.ndarray) -> np.ndarray:
        return self.intrinsics.project(point_m[None])[0]

    def hinge_segment_px(self) -> np.ndarray:
        """The left edge (a = -0.5) as an image segment reaching well past the part, like the model's."""
        top, bottom = self.pixel(self.point(-0.5, -0.5)), self.pixel(self.point(-0.5, 0.5))
        return np.concatenate([top + 3 * (top - bottom), bottom + 3 * (bottom - top)])

    def affordance_at(self, pixel: np.ndarray, shape: tuple[int, int] = (192, 256)) -> np.ndarray:
        """A heatmap over the image (model layout) peaking at `pixel`, like the affordance head's."""
        h, w = shape
        height, width = self.mask.shape
        rows, cols = np.mgrid[0:h, 0:w]
        cx, cy = (pixel[0] + 0.5) * w / width - 0.5, (pixel[1] + 0.5) * h / height - 0.5
        return (0.9 * np.exp(-((cols - cx) ** 2 + (rows - cy) ** 2) / (2 * 3.0**2))).astype(np.float32)


def planar_part(intrinsics: Intrinsics, centre_m, across, down, width_m: float, height_m: float) -> PlanarPart:
    centre, across, down = (np.asarray(v, dtype=np.float64) for v in (centre_m, across, down))
    across, down = across / np.linalg.norm(across), down / np.linalg.norm(down)
    normal = np.cross(across, down)
    ys, xs = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    rays = intrinsics.rays(np.stack([xs.ravel(), ys.ravel()], axis=1))
    t = (normal @ centre) / (rays @ normal)
    hits = rays * t[:, None]
    a, b = (hits - centre) @ across, (hits - centre) @ down
    inside = (np.abs(a) <= width_m / 2) & (np.abs(b) <= height_m / 2) & (t > 0)
    depth = np.where(inside, hits[:, 2], BACKGROUND_DEPTH_M).astype(np.float32)
    return PlanarPart(
        intrinsics,
        inside.reshape(intrinsics.size),
        depth.reshape(intrinsics.size),
        centre,
        across,
        down,
        width_m,
        height_m,
    )


def door(intrinsics: Intrinsics | None = None, yaw_rad: float = 0.35) -> PlanarPart:
    """An 0.8 x 1.6 m door 2.2 m away, turned by `yaw_rad` about the vertical; hinge on its left edge."""
    intrinsics = intrinsics or Intrinsics.default(640, 480)
    return planar_part(intrinsics, (0.1, 0.05, 2.2), (np.cos(yaw_rad), 0.0, np.sin(yaw_rad)), (0.0, 1.0, 0.0), 0.8, 1.6)


def drawer_front(intrinsics: Intrinsics | None = None) -> PlanarPart:
    """A 0.5 x 0.2 m drawer front 1.5 m away below the camera, facing up towards it at 0.3 rad."""
    intrinsics = intrinsics or Intrinsics.default(640, 480)
    return planar_part(intrinsics, (-0.1, 0.35, 1.5), (1.0, 0.0, 0.0), (0.0, np.cos(0.3), np.sin(0.3)), 0.5, 0.2)


def with_depth(part: PlanarPart, depth_m: np.ndarray) -> PlanarPart:
    return dataclasses.replace(part, depth_m=depth_m.astype(np.float32))


def noisy(part: PlanarPart, sigma_m: float, outlier_fraction: float, seed: int = 0) -> PlanarPart:
    """Gaussian depth noise plus a fraction of pixels replaced by depths anywhere in 0.5..5 m."""
    rng = np.random.default_rng(seed)
    depth = part.depth_m + rng.normal(0.0, sigma_m, part.depth_m.shape)
    outliers = rng.random(depth.shape) < outlier_fraction
    depth[outliers] = rng.uniform(0.5, 5.0, int(outliers.sum()))
    return with_depth(part, depth)


def rotate_about(
    point_m: np.ndarray, axis_point: np.ndarray, axis_direction: np.ndarray, angle_rad: float
) -> np.ndarray:
    """Rodrigues' formula, written out independently of the code under test."""
    k = axis_direction / np.linalg.norm(axis_direction)
    v = point_m - axis_point
    rotated = v * np.cos(angle_rad) + np.cross(k, v) * np.sin(angle_rad) + k * (k @ v) * (1 - np.cos(angle_rad))
    return axis_point + rotated


def assert_finite(value: object, path: str = "result") -> None:
    """No NaN or inf anywhere in a (nested) result: dataclass fields, arrays, floats, tuples."""
    if dataclasses.is_dataclass(value):
        for field in dataclasses.fields(value):
            assert_finite(getattr(value, field.name), f"{path}.{field.name}")
    elif isinstance(value, np.ndarray):
        if value.dtype.kind == "f":
            assert np.isfinite(value).all(), f"{path} has non-finite values"
    elif isinstance(value, float):
        assert np.isfinite(value), f"{path} = {value}"
    elif isinstance(value, (tuple, list)):
        for i, item in enumerate(value):
            assert_finite(item, f"{path}[{i}]")
