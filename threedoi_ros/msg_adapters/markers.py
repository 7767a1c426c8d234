"""One frame's 3D interactions as a visualization_msgs/MarkerArray for RViz.

The array starts with DELETEALL, so markers of queries that are gone vanish. Each query k owns
the namespaces `query_k/<kind>` (points, grasp, axis, path, label), all with id k, so RViz can
show or hide a query or a kind. Markers live in the image's optical frame and expire after the
configured lifetime.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from threedoi_ros.inference.frame import FrameAnswer
from threedoi_ros.render.overlay import query_color

POINT_SIZE_M = 0.01
GRASP_DIAMETER_M = 0.04
ARROW_LENGTH_M = 0.25
TEXT_HEIGHT_M = 0.05
MARKER_POINTS = 400  # part points drawn per query: enough to see the part, cheap to build and send


def _duration(seconds: float) -> Duration:
    return Duration(sec=int(seconds), nanosec=int(round((seconds - int(seconds)) * 1e9)))


def _rgba(index: int, alpha: float = 1.0) -> ColorRGBA:
    b, g, r = query_color(index)
    return ColorRGBA(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=alpha)


def _point(p: np.ndarray) -> Point:
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _points(array: np.ndarray) -> list[Point]:
    """(N, 3) metres -> N Points (through tolist, a third faster than one numpy float at a time)."""
    return [Point(x=x, y=y, z=z) for x, y, z in np.asarray(array, dtype=np.float64).tolist()]


def _marker(header: Any, query: int, kind: str, marker_type: int, lifetime_s: float) -> Marker:
    m = Marker()
    m.header = header
    m.ns = f"query_{query}/{kind}"
    m.id = query
    m.type = marker_type
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    m.lifetime = _duration(lifetime_s)
    m.color = _rgba(query - 1)
    return m


def answer_to_markers(answer: FrameAnswer, header: Any, lifetime_s: float) -> MarkerArray:
    clear = Marker()
    clear.header = header
    clear.action = Marker.DELETEALL
    markers = [clear]
    for k, (result, lifted) in enumerate(zip(answer.results, answer.lifted), start=1):
        it = lifted.interaction
        if it is None or len(it.points_m) == 0:
            continue
        points = _marker(header, k, "points", Marker.POINTS, lifetime_s)
        points.scale.x = points.scale.y = POINT_SIZE_M
        step = max(1, len(it.points_m) // MARKER_POINTS)
        points.points = _points(it.points_m[::step])
        markers.append(points)
        anchor = it.points_m.mean(axis=0)
        if it.grasp is not None and it.grasp.point_m is not None:
            grasp = _marker(header, k, "grasp", Marker.SPHERE, lifetime_s)
            grasp.pose.position = _point(it.grasp.point_m)
            grasp.scale.x = grasp.scale.y = grasp.scale.z = GRASP_DIAMETER_M
            markers.append(grasp)
            anchor = it.grasp.point_m
        start, direction = None, None
        if it.axis is not None:
            start, direction = it.axis.point_m - 0.5 * ARROW_LENGTH_M * it.axis.direction, it.axis.direction
        elif it.direction is not None:
            start, direction = anchor, it.direction
        if start is not None:
            arrow = _marker(header, k, "axis", Marker.ARROW, lifetime_s)
            arrow.points = [_point(start), _point(start + ARROW_LENGTH_M * direction)]
            arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.015, 0.03, 0.04  # shaft, head diameter, head length
            markers.append(arrow)
        if it.motion is not None:
            path = _marker(header, k, "path", Marker.LINE_STRIP, lifetime_s)
            path.scale.x = 0.01
            path.points = _points(it.motion.grasp_path_m)
            markers.append(path)
        label = _marker(header, k, "label", Marker.TEXT_VIEW_FACING, lifetime_s)
        label.pose.position = _point(np.asarray(anchor) + np.array([0.0, -0.08, 0.0]))
        label.scale.z = TEXT_HEIGHT_M
        label.text = f"{k}: {result.movable.label}, {result.articulation.label}, {result.action.label}"
        markers.append(label)
    return MarkerArray(markers=markers)
