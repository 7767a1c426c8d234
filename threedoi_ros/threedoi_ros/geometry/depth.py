"""Metric depth: the network's relative depth in metres, fitted to a depth sensor or by the prior.

Depth is the z coordinate in the camera optical frame (what depth images store), in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..inference.postprocess import resize_maps

# The authors' demo without metric depth: metres = raw * 0.945 + 0.658, on the raw (unclamped) output.
PRIOR_SCALE = 0.945
PRIOR_SHIFT_M = 0.658
MIN_FIT_PIXELS = 1000
FIT_SAMPLE = 100_000  # pixels used by the fit (evenly spaced); more add time, not accuracy
HYPOTHESES = 200
MIN_INLIER_BAND_M = 0.001


@dataclass(frozen=True)
class MetricDepth:
    """Depth in metres for every pixel of the colour image: scale * raw + shift.

    `metric` is True when scale and shift were fitted to a registered depth image; False for the
    authors' prior, whose metres are only plausible. Pixels may be <= 0 where the model's raw depth
    is far below its usual range; 3D lifting treats those as invalid.
    """

    metres: np.ndarray  # (H, W) float32
    metric: bool
    scale: float  # metres per unit of raw relative depth
    shift_m: float
    residual_m: float  # RMS of fit - sensor over the inlier pixels; 0.0 for the prior
    valid_pixels: int  # sensor pixels with a reading (0 for the prior)
    inlier_fraction: float  # of the valid pixels, the share the fit kept (0.0 for the prior)

    @property
    def source(self) -> str:
        return "sensor fit" if self.metric else "prior"


def sensor_depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """A ROS depth image as float32 metres, 0.0 where there is no reading.

    uint16 is millimetres (16UC1), float32/float64 metres (32FC1); zero, negative, NaN and inf are
    invalid (no reading).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(f"depth image: expected a non-empty (H, W) array, got shape {depth.shape}")
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) / np.float32(1000.0)
    if depth.dtype not in (np.float32, np.float64):
        raise ValueError(f"depth image: expected uint16 millimetres or float32 metres, got {depth.dtype}")
    metres = depth.astype(np.float32)
    metres[~(np.isfinite(metres) & (metres > 0))] = 0.0
    return metres


def check_registered_size(depth_size: tuple[int, int], image_size: tuple[int, int]) -> None:
    """ValueError unless a depth image of (h, w) covers the colour image (H, W) at an exact integer scale."""
    (h, w), (height, width) = depth_size, image_size
    for small, large in (((h, w), (height, width)), ((height, width), (h, w))):
        if large[0] % small[0] == 0 and large[1] % small[1] == 0 and large[0] // small[0] == large[1] // small[1]:
            return
    raise ValueError(
        f"depth image is {w}x{h} but the colour image is {width}x{height}: not the same size or an exact "
        "integer scale of it (register the depth to the colour camera)"
    )


def prior_depth(relative: np.ndarray) -> MetricDepth:
    """The authors' fallback when no depth sensor is available."""
    relative = _check_relative(relative)
    metres = (relative * np.float32(PRIOR_SCALE) + np.float32(PRIOR_SHIFT_M)).astype(np.float32)
    return MetricDepth(metres, False, PRIOR_SCALE, PRIOR_SHIFT_M, 0.0, 0, 0.0)


def fit_depth(relative: np.ndarray, sensor: np.ndarray, min_valid_pixels: int = MIN_FIT_PIXELS) -> MetricDepth:
    """Fit sensor ~ scale * relative + shift by robust least squares; metres at the colour resolution.

    `relative` is the raw depth at the colour image's resolution; `sensor` a registered depth image
    (see `sensor_depth_to_metres`) of the same size or an exact integer scale of it. The relative
    depth is resampled to the sensor's grid for the fit, never the sensor depth. Outliers (edges,
    reflections, misregistration) are rejected by a least-median-of-squares start and trimmed
    refits. ValueError if fewer than `min_valid_pixels` readings or the fit is not a positive scale.
    """
    relative = _check_relative(relative)
    sensor_m = sensor_depth_to_metres(sensor)
    check_registered_size(sensor_m.shape, relative.shape)
    rel = resize_maps(relative[None], sensor_m.shape)[0]
    valid = sensor_m > 0
    count = int(valid.sum())
    if count < min_valid_pixels:
        raise ValueError(f"depth fit: only {count} valid depth pixels (need at least {min_valid_pixels})")
    p, g = _even_sample(rel[valid], sensor_m[valid], FIT_SAMPLE)
    if np.ptp(p) <= 1e-6 * max(1.0, float(np.abs(p).max())):
        raise ValueError("depth fit: the predicted depth is constant over the valid pixels; scale is undetermined")
    scale, shift, inliers = _robust_line_fit(p, g)
    if not scale > 0:
        raise ValueError(
            f"depth fit: fitted scale {scale:.4g} is not positive (is the depth image registered to the colour image?)"
        )
    residual = float(np.sqrt(np.mean((scale * p[inliers] + shift - g[inliers]) ** 2)))
    metres = (relative * np.float32(scale) + np.float32(shift)).astype(np.float32)
    return MetricDepth(metres, True, float(scale), float(shift), residual, count, float(inliers.mean()))


def metric_depth(
    relative: np.ndarray, sensor: np.ndarray | None = None, min_valid_pixels: int = MIN_FIT_PIXELS
) -> MetricDepth:
    """`fit_depth` when a sensor depth image is given, else `prior_depth`."""
    if sensor is None:
        return prior_depth(relative)
    return fit_depth(relative, sensor, min_valid_pixels)


def _check_relative(relative: np.ndarray) -> np.ndarray:
    relative = np.asarray(relative, dtype=np.float32)
    if relative.ndim != 2 or relative.size == 0:
        raise ValueError(f"relative depth: expected a non-empty (H, W) array, got shape {relative.shape}")
    if not np.isfinite(relative).all():
        raise ValueError("relative depth: contains NaN or inf")
    return relative


def _even_sample(p: np.ndarray, g: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """At most `limit` pairs, evenly spaced over the image (deterministic, spatially spread)."""
    if len(p) > limit:
        index = np.linspace(0, len(p) - 1, limit).astype(np.int64)
        p, g = p[index], g[index]
    return p.astype(np.float64), g.astype(np.float64)


def _robust_line_fit(p: np.ndarray, g: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(scale, shift, inlier mask) of g ~ scale * p + shift.

    Start: the two-point hypothesis (and the plain least-squares fit) with the least median absolute
    residual, which tolerates up to half the pixels being outliers. Then three rounds of least
    squares on the pixels within 3 robust sigmas (1.4826 MAD) of the current line.
    """
    rng = np.random.default_rng(0)
    pairs = rng.integers(0, len(p), size=(HYPOTHESES, 2))
    dp = p[pairs[:, 1]] - p[pairs[:, 0]]
    usable = np.abs(dp) > 1e-9
    scales = (g[pairs[usable, 1]] - g[pairs[usable, 0]]) / dp[usable]
    shifts = g[pairs[usable, 0]] - scales * p[pairs[usable, 0]]
    ls_scale, ls_shift = np.polyfit(p, g, 1)
    scales, shifts = np.append(scales, ls_scale), np.append(shifts, ls_shift)
    probe = np.linspace(0, len(p) - 1, min(len(p), 2000)).astype(np.int64)
    spread = np.median(np.abs(g[probe, None] - (scales[None] * p[probe, None] + shifts[None])), axis=0)
    best = int(np.argmin(spread))
    scale, shift = float(scales[best]), float(shifts[best])
    inliers = np.ones(len(p), dtype=bool)
    for _ in range(3):
        residual = np.abs(g - (scale * p + shift))
        band = max(3.0 * 1.4826 * float(np.median(residual)), MIN_INLIER_BAND_M)
        inliers = residual <= band
        if inliers.sum() < 2 or np.ptp(p[inliers]) <= 0:
            break
        scale, shift = (float(v) for v in np.polyfit(p[inliers], g[inliers], 1))
    return scale, shift, inliers
