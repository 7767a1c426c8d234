"""The three ways to ask about pixels, as pixel arrays (x right, y down, colour-image pixels).

geometry_msgs/Point is what rqt_image_view publishes on `<image topic>_mouse_left` for a click:
no header, so it means "the latest image". PointStamped and PolygonStamped carry the stamp of the
image they refer to (a zero stamp also means "the latest image").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .messages import stamp_key


@dataclass(frozen=True)
class Query:
    """Pixels to answer and which image they refer to (None: the latest one)."""

    points: np.ndarray  # (N, 2) float64 pixels
    stamp: tuple[int, int] | None  # (sec, nanosec) of the image, or None for the latest


def _checked(points: np.ndarray, kind: str) -> np.ndarray:
    if points.shape[0] == 0:
        raise ValueError(f"{kind} has no points")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ValueError(f"{kind} point {int(np.argmax(bad))} is not finite: {points[bad][0].tolist()}")
    return points


def _stamp_or_latest(header: Any) -> tuple[int, int] | None:
    key = stamp_key(header.stamp)
    return None if key == (0, 0) else key


def from_point(msg: Any) -> Query:
    """geometry_msgs/Point (an rqt_image_view click): x, y pixels of the latest image."""
    return Query(_checked(np.array([[float(msg.x), float(msg.y)]]), "Point"), None)


def from_point_stamped(msg: Any) -> Query:
    """geometry_msgs/PointStamped: one pixel of the image with that stamp."""
    return Query(
        _checked(np.array([[float(msg.point.x), float(msg.point.y)]]), "PointStamped"), _stamp_or_latest(msg.header)
    )


def from_polygon_stamped(msg: Any, max_points: int = 255) -> Query:
    """geometry_msgs/PolygonStamped: several pixels (its vertices, in order) of one image; more
    than `max_points` vertices are refused before any is read."""
    count = len(msg.polygon.points)
    if count > max_points:
        raise ValueError(f"PolygonStamped has {count} points, more than the {max_points} queries allowed per message")
    points = np.array([[float(p.x), float(p.y)] for p in msg.polygon.points], dtype=np.float64).reshape(-1, 2)
    return Query(_checked(points, "PolygonStamped"), _stamp_or_latest(msg.header))
