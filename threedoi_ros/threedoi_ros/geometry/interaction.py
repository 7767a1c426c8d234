"""From one query's 2D answer to a 3D interaction a robot can use.

Inputs are at the colour image's resolution: the part mask, metric depth (metres along z), the
intrinsics, the articulation label, the affordance map and the 2D rotation axis. Outputs are in the
camera optical frame (x right, y down, z forward), metres and radians: the part's points, its
plane, the grasp point, the rotation axis or the translation direction, and an opening motion.

A case the geometry cannot answer (empty mask, too little valid depth, a mask that is a line, a
surface seen edge-on, an axis the image does not determine) gives a result whose `reason` says why
and whose missing parts are None; nothing is ever NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..heads import ARTICULATION, MOVABLE, cell_to_pixel, peak_cell
from ..inference.results import QueryResult
from .camera import Intrinsics
from .motion import (
    DEFAULT_STEPS,
    MAX_ROTATION_RAD,
    MAX_TRANSLATION_M,
    MotionProposal,
    RotationAxis,
    rotation_motion,
    translation_motion,
)
from .plane import Plane, fit_plane

FREEFORM, ROTATION, TRANSLATION = ARTICULATION
FIXTURE = MOVABLE[2]
GRASP_FROM_AFFORDANCE = "affordance"
GRASP_FROM_MASK_CENTROID = "mask_centroid"
DEPTH_WINDOW_PX = 3  # without a usable plane, the grasp takes the median depth within this radius


@dataclass(frozen=True)
class LiftSettings:
    """Knobs of the lifting; the defaults suit parts from a few centimetres to a few metres away."""

    max_points: int = 4000  # part points kept (evenly spaced over the mask); bounds the cost
    min_points: int = 30  # fewer mask pixels with valid depth: no 3D part
    plane_threshold_m: float | None = None  # RANSAC inlier band; None: 2 % of the median depth, >= 5 mm
    flat_affordance: float = 0.05  # affordance max - min below this: no peak, grasp the mask centroid
    min_mask_width_px: float = 1.0  # mask's spread across its main direction (std) below this: a line
    min_view_angle_rad: float = math.radians(10.0)  # closer to grazing than this: undetermined in depth
    steps: int = DEFAULT_STEPS
    max_rotation_rad: float = MAX_ROTATION_RAD
    max_translation_m: float = MAX_TRANSLATION_M

    def __post_init__(self) -> None:
        problems = []
        if self.max_points < 3 or self.min_points < 3:
            problems.append(f"max_points and min_points must be >= 3 (got {self.max_points}, {self.min_points})")
        if self.plane_threshold_m is not None and not self.plane_threshold_m > 0:
            problems.append(f"plane_threshold_m must be positive or None (got {self.plane_threshold_m})")
        if not 0 < self.min_view_angle_rad < math.pi / 2:
            problems.append(f"min_view_angle_rad must be in (0, pi/2) (got {self.min_view_angle_rad})")
        if int(self.steps) != self.steps or self.steps < 2:
            problems.append(f"steps must be an integer >= 2 (got {self.steps})")
        if not (self.max_rotation_rad > 0 and self.max_translation_m > 0):
            problems.append(
                "max_rotation_rad and max_translation_m must be positive "
                f"(got {self.max_rotation_rad}, {self.max_translation_m})"
            )
        if not (self.flat_affordance >= 0 and self.min_mask_width_px >= 0):
            problems.append("flat_affordance and min_mask_width_px must be >= 0")
        if problems:
            raise ValueError("lift settings: " + "; ".join(problems))


@dataclass(frozen=True)
class Grasp:
    """Where to take the part: `pixel` in the image, `point_m` in the camera frame (None if unknown).

    `source` is "affordance" (the heatmap's peak) or "mask_centroid" (the map was flat or absent).
    """

    pixel: tuple[float, float]
    point_m: np.ndarray | None  # (3,) float64
    source: str


@dataclass(frozen=True)
class Interaction3D:
    """One query lifted into 3D.

    `axis` is set for rotation, `direction` (unit, the plane normal: out of the surface towards the
    camera) for translation, `motion` for either when the part is not a fixture. `reason` is None
    when everything the articulation calls for was computed, else why not.
    """

    articulation: str
    movable: str | None
    pixels: np.ndarray  # (P, 2) float32, the image pixels of `points_m`
    points_m: np.ndarray  # (P, 3) float32, back-projected part pixels (a deterministic subsample)
    plane: Plane | None
    grasp: Grasp | None
    axis: RotationAxis | None
    direction: np.ndarray | None  # (3,) float64
    motion: MotionProposal | None
    reason: str | None

    @property
    def complete(self) -> bool:
        return self.reason is None


def lift_result(
    result: QueryResult, depth_m: np.ndarray, intrinsics: Intrinsics, settings: LiftSettings = LiftSettings()
) -> Interaction3D:
    """`lift_interaction` with the primitives of a predictor's QueryResult."""
    return lift_interaction(
        result.mask,
        depth_m,
        intrinsics,
        result.articulation.label,
        affordance=result.affordance,
        axis_segment_px=result.axis.segment,
        movable=result.movable.label,
        settings=settings,
    )


def lift_interaction(
    mask: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    articulation: str,
    affordance: np.ndarray | None = None,
    axis_segment_px: np.ndarray | None = None,
    movable: str | None = None,
    settings: LiftSettings = LiftSettings(),
) -> Interaction3D:
    """Lift a part: `mask` (H, W) bool and `depth_m` (H, W) metres (<= 0, NaN, inf: no depth).

    `affordance` is a probability map over the whole image at any resolution (the predictor's
    192 x 256); `axis_segment_px` (x1, y1, x2, y2) pixels, required for rotation. ValueError for
    inputs of the wrong shape or kind; geometric failures are reported in the result's `reason`.
    """
    mask, depth_m = _check_inputs(mask, depth_m, intrinsics, articulation)
    if articulation == ROTATION and axis_segment_px is None:
        raise ValueError("lift: a rotation needs axis_segment_px")
    pixels, points, reason = _part_points(mask, depth_m, intrinsics, settings)
    plane = None
    if reason is None:
        try:
            plane = fit_plane(points, settings.plane_threshold_m)
        except ValueError as exc:
            reason = str(exc)
    if plane is not None:
        reason = _edge_on(plane, points.mean(axis=0), settings.min_view_angle_rad)
    grasp_pixel, grasp_source = _grasp_pixel(affordance, mask, settings.flat_affordance)
    grasp = None
    if grasp_pixel is not None:
        surface = plane if reason is None else None
        grasp_m = _grasp_point(grasp_pixel, surface, depth_m, intrinsics, pixels, points, settings.min_view_angle_rad)
        grasp = Grasp(grasp_pixel, grasp_m, grasp_source)

    part = (articulation, movable, pixels.astype(np.float32), points.astype(np.float32), plane, grasp)
    if (
        reason is not None
        or plane is None
        or grasp is None
        or grasp.point_m is None
        or movable == FIXTURE
        or articulation == FREEFORM
    ):
        return Interaction3D(*part, axis=None, direction=None, motion=None, reason=reason)
    if articulation == TRANSLATION:
        motion = translation_motion(plane.normal, points, grasp.point_m, settings.steps, settings.max_translation_m)
        return Interaction3D(*part, axis=None, direction=plane.normal, motion=motion, reason=None)
    try:
        axis = lift_axis(
            axis_segment_px, plane, intrinsics, _on_plane(points.mean(axis=0), plane), settings.min_view_angle_rad
        )
    except ValueError as exc:
        return Interaction3D(*part, axis=None, direction=None, motion=None, reason=str(exc))
    motion = rotation_motion(axis, points, grasp.point_m, settings.steps, settings.max_rotation_rad)
    return Interaction3D(*part, axis=axis, direction=None, motion=motion, reason=None)


def _part_points(
    mask: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics, settings: LiftSettings
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """(P, 2) pixels and (P, 3) metres of the mask pixels with valid depth, evenly subsampled; or why none.

    Works on whole-image masks (NaN fails both comparisons), so only the kept pixels are indexed.
    A part of over 8 x `max_points` pixels is first read on a grid of every `stride`-th row and
    column (still at least 2 x `max_points` candidates), a quarter or less of the pixels to scan.
    """
    none = np.zeros((0, 2)), np.zeros((0, 3))
    area = int(np.count_nonzero(mask))
    if area == 0:
        return *none, "empty mask: no part to lift"
    stride = max(1, math.isqrt(area // (2 * settings.max_points)))
    valid, columns = _valid_pixels(mask, depth_m, stride)
    if valid.size < settings.min_points and stride > 1:  # too few on the grid: count every pixel
        stride = 1
        valid, columns = _valid_pixels(mask, depth_m, stride)
    if valid.size < settings.min_points:
        return *none, f"only {valid.size} of the mask's {area} pixels have valid depth (need {settings.min_points})"
    keep = valid[np.linspace(0, valid.size - 1, min(valid.size, settings.max_points)).astype(np.int64)]
    ys, xs = np.divmod(keep, columns)
    ys, xs = ys * stride, xs * stride
    pixels = np.stack([xs, ys], axis=1).astype(np.float64)
    points = intrinsics.back_project(pixels, depth_m[ys, xs])
    if _minor_spread_px(pixels) < settings.min_mask_width_px:
        return pixels, points, "degenerate mask: its pixels are (nearly) collinear, so no surface is determined"
    return pixels, points, None


def _valid_pixels(mask: np.ndarray, depth_m: np.ndarray, stride: int) -> tuple[np.ndarray, int]:
    """Flat indices into the `stride` grid of the mask pixels with valid depth, and the grid's width."""
    grid_mask, grid_depth = mask[::stride, ::stride], depth_m[::stride, ::stride]
    return np.flatnonzero(grid_mask & (grid_depth > 0) & (grid_depth < np.inf)), grid_mask.shape[1]


def lift_axis(
    segment_px: np.ndarray, plane: Plane, intrinsics: Intrinsics, part_m: np.ndarray, min_view_angle_rad: float
) -> RotationAxis:
    """The 2D axis as a 3D line on `plane`, signed to open the part whose centre is `part_m`.

    The 3D line is where the plane through the camera centre and the image line meets the part's
    plane. ValueError when that is ill-conditioned: the image line's plane is (nearly) the part's
    plane, the line runs (nearly) along the viewing ray, it lies behind the camera, or the part
    lies on it (no side to open to).
    """
    x1, y1, x2, y2 = (float(v) for v in np.asarray(segment_px, dtype=np.float64).reshape(4))
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        raise ValueError("axis segment is not finite")
    if math.hypot(x2 - x1, y2 - y1) < 1.0:
        raise ValueError("axis segment is shorter than a pixel: no image line")
    image_line = np.cross((x1, y1, 1.0), (x2, y2, 1.0))
    view_plane = intrinsics.matrix.T @ image_line
    view_plane /= np.linalg.norm(view_plane)
    direction = np.cross(plane.normal, view_plane)
    sine = float(np.linalg.norm(direction))
    if sine < math.sin(min_view_angle_rad):
        raise ValueError("the part is seen edge-on along the axis: the 3D axis is not determined")
    direction /= sine
    constraints = np.stack([plane.normal, view_plane])
    targets = np.array([-plane.distance_m, 0.0])
    point = part_m - constraints.T @ np.linalg.solve(constraints @ constraints.T, constraints @ part_m - targets)
    if point[2] <= 0:
        raise ValueError("the lifted axis lies behind the camera")
    view_cos = abs(float(direction @ point)) / float(np.linalg.norm(point))
    if view_cos > math.cos(min_view_angle_rad):
        angle = math.degrees(math.acos(min(1.0, view_cos)))
        raise ValueError(
            f"the axis is nearly parallel to the view direction ({angle:.1f} deg): its 3D direction is not determined"
        )
    swing = np.cross(direction, part_m - point)
    if np.linalg.norm(swing) < 1e-6:
        raise ValueError("the part lies on its rotation axis: no side to open to")
    if swing @ plane.normal < 0:
        direction = -direction
    return RotationAxis(point, direction)


def _check_inputs(
    mask: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics, articulation: str
) -> tuple[np.ndarray, np.ndarray]:
    mask, depth_m = np.asarray(mask), np.asarray(depth_m)
    if articulation not in ARTICULATION:
        raise ValueError(f"lift: articulation must be one of {', '.join(ARTICULATION)}, got {articulation!r}")
    if mask.dtype != bool or mask.ndim != 2:
        raise ValueError(f"lift: mask must be a (H, W) bool array, got {mask.dtype} {mask.shape}")
    if depth_m.shape != mask.shape:
        raise ValueError(f"lift: depth {depth_m.shape} and mask {mask.shape} differ in size")
    if intrinsics.size != mask.shape:
        raise ValueError(
            f"lift: intrinsics are for {intrinsics.width}x{intrinsics.height} but the image is "
            f"{mask.shape[1]}x{mask.shape[0]} (use Intrinsics.scaled)"
        )
    return mask, depth_m


def _grasp_pixel(
    affordance: np.ndarray | None, mask: np.ndarray, flat: float
) -> tuple[tuple[float, float] | None, str]:
    """The affordance peak, or the mask centroid (snapped into the mask) when the map is flat or absent."""
    if affordance is not None:
        affordance = np.asarray(affordance, dtype=np.float32)
        if affordance.ndim != 2 or not np.isfinite(affordance).all():
            raise ValueError(f"lift: affordance must be a finite (h, w) map, got shape {affordance.shape}")
        if float(affordance.max() - affordance.min()) >= flat:
            return cell_to_pixel(peak_cell(affordance), affordance.shape, mask.shape), GRASP_FROM_AFFORDANCE
    area = int(np.count_nonzero(mask))
    if area == 0:
        return None, GRASP_FROM_MASK_CENTROID
    cx = float(np.count_nonzero(mask, axis=0) @ np.arange(mask.shape[1])) / area
    cy = float(np.count_nonzero(mask, axis=1) @ np.arange(mask.shape[0])) / area
    if not mask[round(cy), round(cx)]:
        ys, xs = np.nonzero(mask)
        nearest = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
        cx, cy = float(xs[nearest]), float(ys[nearest])
    return (cx, cy), GRASP_FROM_MASK_CENTROID


def _grasp_point(
    pixel: tuple[float, float],
    plane: Plane | None,
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    pixels: np.ndarray,
    points: np.ndarray,
    min_view_angle_rad: float,
) -> np.ndarray | None:
    """The grasp pixel's ray on the part's plane; else its local median depth; else the nearest part point."""
    ray = intrinsics.rays(np.array([pixel]))[0]
    if plane is not None:
        hit = plane.intersect_ray(ray, min_view_angle_rad)
        if hit is not None:
            return hit
    depth = _local_depth(depth_m, pixel)
    if depth is not None:
        return ray * depth
    if len(points):
        return np.asarray(points[int(np.argmin(((pixels - np.asarray(pixel)) ** 2).sum(axis=1)))], dtype=np.float64)
    return None


def _local_depth(depth_m: np.ndarray, pixel: tuple[float, float]) -> float | None:
    """Median valid depth within DEPTH_WINDOW_PX of the pixel, or None."""
    height, width = depth_m.shape
    x, y = round(pixel[0]), round(pixel[1])
    window = depth_m[
        max(0, y - DEPTH_WINDOW_PX) : min(height, y + DEPTH_WINDOW_PX + 1),
        max(0, x - DEPTH_WINDOW_PX) : min(width, x + DEPTH_WINDOW_PX + 1),
    ]
    values = window[np.isfinite(window) & (window > 0)]
    return float(np.median(values)) if values.size else None


def _minor_spread_px(pixels: np.ndarray) -> float:
    """Standard deviation of the pixels across their main direction."""
    if len(pixels) < 3:
        return 0.0
    return float(np.sqrt(max(0.0, np.linalg.eigvalsh(np.cov(pixels.T))[0])))


def _edge_on(plane: Plane, centre_m: np.ndarray, min_view_angle_rad: float) -> str | None:
    """Why the plane cannot be trusted when the view ray to the part grazes it, else None."""
    sine = plane.distance_m / max(float(np.linalg.norm(centre_m)), 1e-9)
    if sine >= math.sin(min_view_angle_rad):
        return None
    angle = math.degrees(math.asin(min(1.0, sine)))
    return f"the part's surface is seen edge-on ({angle:.1f} deg): its plane is not reliable"


def _on_plane(point_m: np.ndarray, plane: Plane) -> np.ndarray:
    return point_m - plane.normal * float(plane.signed_distance_m(point_m)[0])
