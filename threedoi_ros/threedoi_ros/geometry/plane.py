"""The part's surface as a plane: RANSAC on the back-projected points, then least squares on the inliers.

Articulated parts the model is trained on (doors, lids, drawer fronts) are close to planar; the
plane gives the surface normal, where the axis lies, and where a pixel's ray meets the part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RANSAC_ITERATIONS = 200
RANSAC_SCORED_POINTS = 1000  # hypotheses are counted on at most this many points (evenly spaced)
RELATIVE_THRESHOLD = 0.02  # default inlier band: 2 % of the points' median depth ...
MIN_THRESHOLD_M = 0.005  # ... but at least 5 mm
COLLINEAR_RATIO = 1e-3  # second / first singular value of the centred points below this: a line


@dataclass(frozen=True)
class Plane:
    """Points x on the plane satisfy normal . x + distance_m = 0 (camera optical frame, metres).

    `normal` is a unit vector pointing to the camera's side of the plane, so `distance_m` >= 0 is
    the distance from the camera centre to the plane.
    """

    normal: np.ndarray  # (3,) float64, unit
    distance_m: float
    inliers: int  # points within the inlier band of the final plane
    points: int  # points fitted
    rms_m: float  # RMS distance of the inliers to the plane

    def signed_distance_m(self, points_m: np.ndarray) -> np.ndarray:
        """(N,) metres, positive on the camera's side."""
        return np.asarray(points_m, dtype=np.float64).reshape(-1, 3) @ self.normal + self.distance_m

    def intersect_ray(self, ray: np.ndarray, min_angle_rad: float) -> np.ndarray | None:
        """Where the viewing ray (from the camera centre) meets the plane in front of the camera.

        None when the ray is within `min_angle_rad` of grazing the plane (the intersection is
        ill-conditioned) or the plane lies behind the camera along it.
        """
        ray = np.asarray(ray, dtype=np.float64)
        unit = ray / np.linalg.norm(ray)
        cos = float(unit @ self.normal)
        if abs(cos) < np.sin(min_angle_rad):
            return None
        t = -self.distance_m / cos
        return unit * t if t > 0 else None


def fit_plane(
    points_m: np.ndarray, threshold_m: float | None = None, iterations: int = RANSAC_ITERATIONS, seed: int = 0
) -> Plane:
    """Robust plane through (N, 3) points; deterministic for a given `seed`.

    `threshold_m` is the RANSAC inlier band (default: 2 % of the median depth, at least 5 mm).
    ValueError if fewer than 3 points or the points are (nearly) collinear.
    """
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) < 3:
        raise ValueError(f"plane fit: {len(points)} points, need at least 3")
    if not np.isfinite(points).all():
        raise ValueError("plane fit: points contain NaN or inf")
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if spread[1] <= COLLINEAR_RATIO * spread[0]:
        raise ValueError("plane fit: the points are (nearly) collinear, so no plane is determined")
    if threshold_m is None:
        threshold_m = max(MIN_THRESHOLD_M, RELATIVE_THRESHOLD * float(np.median(np.abs(points[:, 2]))))

    normal, offset = _ransac(points, threshold_m, iterations, np.random.default_rng(seed))
    for _ in range(2):
        inliers = np.abs(points @ normal + offset) <= threshold_m
        if inliers.sum() < 3:
            break
        normal, offset = _least_squares_plane(points[inliers])
    distance = np.abs(points @ normal + offset)
    inliers = distance <= threshold_m
    if inliers.sum() < 3:
        raise ValueError(f"plane fit: fewer than 3 of {len(points)} points lie within {threshold_m:.3g} m of any plane")
    if normal @ points[inliers].mean(axis=0) > 0:
        normal, offset = -normal, -offset
    rms = float(np.sqrt(np.mean(distance[inliers] ** 2)))
    return Plane(normal, float(offset), int(inliers.sum()), len(points), rms)


def _ransac(
    points: np.ndarray, threshold_m: float, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """The three-point plane with the most points within `threshold_m`, all hypotheses at once."""
    triples = points[rng.integers(0, len(points), size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    usable = lengths > 1e-12 * max(1.0, float(np.abs(points).max())) ** 2
    if not usable.any():
        return _least_squares_plane(points)
    normals = normals[usable] / lengths[usable, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[usable, 0])
    scored = points[np.linspace(0, len(points) - 1, min(len(points), RANSAC_SCORED_POINTS)).astype(np.int64)]
    # Three broadcast multiply-adds, not `scored @ normals.T`: an inner dimension of 3 through a
    # multithreaded BLAS was several times slower on a busy 2-core machine.
    distances = scored[:, :1] * normals[:, 0] + scored[:, 1:2] * normals[:, 1] + scored[:, 2:] * normals[:, 2] + offsets
    counts = (np.abs(distances) <= threshold_m).sum(axis=0)
    best = int(np.argmax(counts))
    return normals[best], float(offsets[best])


def _least_squares_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Total least squares: the normal is the direction of least spread of the centred points."""
    centroid = points.mean(axis=0)
    normal = np.linalg.svd(points - centroid, full_matrices=False)[2][2]
    return normal, float(-normal @ centroid)
