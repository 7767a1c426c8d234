"""Rigid opening motions of a part: rotation about a 3D axis, or translation along a direction.

Camera optical frame (x right, y down, z forward), metres and radians throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DEFAULT_STEPS = 10
MAX_ROTATION_RAD = 1.8  # the authors' animation opens rotating parts to 1.8 rad
MAX_TRANSLATION_M = 0.40  # ... and slides translating parts out 0.40 m


@dataclass(frozen=True)
class RotationAxis:
    """A 3D line: `point_m` on it (the point nearest the part) and the unit `direction`.

    The direction is signed so that a positive (right-handed) rotation opens the part, i.e. moves
    it off its surface towards the side the surface normal points to.
    """

    point_m: np.ndarray  # (3,) float64
    direction: np.ndarray  # (3,) float64, unit


@dataclass(frozen=True)
class MotionProposal:
    """An opening motion sampled at N poses, from the closed pose (step 0) to the fully open one.

    `kind` "rotation": `amounts` are radians about the axis; "translation": metres along the
    direction. `transforms[k]` maps a point of the closed part to step k: x_k = R x + t.
    """

    kind: str
    amounts: np.ndarray  # (N,) float64, radians or metres, amounts[0] == 0
    transforms: np.ndarray  # (N, 4, 4) float64 homogeneous rigid transforms
    grasp_path_m: np.ndarray  # (N, 3) float64, the grasp point at each step
    part_points_m: np.ndarray  # (N, P, 3) float32, the part's points at each step

    @property
    def unit(self) -> str:
        return "rad" if self.kind == "rotation" else "m"


def rotation_motion(
    axis: RotationAxis,
    part_points_m: np.ndarray,
    grasp_m: np.ndarray,
    steps: int = DEFAULT_STEPS,
    max_angle_rad: float = MAX_ROTATION_RAD,
) -> MotionProposal:
    """Open by rotating about `axis` from 0 to `max_angle_rad` in `steps` poses."""
    angles = _amounts(steps, max_angle_rad)
    transforms = np.stack([_rotation_about(axis, angle) for angle in angles])
    return _proposal("rotation", angles, transforms, part_points_m, grasp_m)


def translation_motion(
    direction: np.ndarray,
    part_points_m: np.ndarray,
    grasp_m: np.ndarray,
    steps: int = DEFAULT_STEPS,
    max_distance_m: float = MAX_TRANSLATION_M,
) -> MotionProposal:
    """Open by sliding along the unit `direction` from 0 to `max_distance_m` in `steps` poses."""
    distances = _amounts(steps, max_distance_m)
    transforms = np.tile(np.eye(4), (len(distances), 1, 1))
    transforms[:, :3, 3] = distances[:, None] * np.asarray(direction, dtype=np.float64)
    return _proposal("translation", distances, transforms, part_points_m, grasp_m)


def _amounts(steps: int, maximum: float) -> np.ndarray:
    if int(steps) != steps or steps < 2:
        raise ValueError(f"motion: steps must be an integer >= 2, got {steps}")
    if not np.isfinite(maximum) or maximum <= 0:
        raise ValueError(f"motion: the maximum opening must be positive, got {maximum}")
    return np.linspace(0.0, float(maximum), int(steps))


def _rotation_about(axis: RotationAxis, angle_rad: float) -> np.ndarray:
    """4x4 transform rotating by `angle_rad` about the line (point, direction): x -> R (x - p) + p."""
    rotation, _ = cv2.Rodrigues(axis.direction * angle_rad)
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = axis.point_m - rotation @ axis.point_m
    return transform


def _proposal(
    kind: str, amounts: np.ndarray, transforms: np.ndarray, part_points_m: np.ndarray, grasp_m: np.ndarray
) -> MotionProposal:
    points = np.asarray(part_points_m, dtype=np.float64).reshape(-1, 3)
    moved = points @ transforms[:, :3, :3].transpose(0, 2, 1) + transforms[:, None, :3, 3]
    grasp_path = transforms[:, :3, :3] @ np.asarray(grasp_m, dtype=np.float64) + transforms[:, :3, 3]
    return MotionProposal(kind, amounts, transforms, grasp_path, moved.astype(np.float32))
