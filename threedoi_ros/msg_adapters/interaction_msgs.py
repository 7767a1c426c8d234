"""threedoi_msgs <-> the core: a frame's answer as an InteractionArray, and a QueryInteractions
request as the inputs of one answer.

The typed twin of `interactions.py` (the JSON on `~/interactions/json`): both are made from the
same FrameAnswer, field for field (the JSON rounds; these keep float32). Pixels are the colour
image's (x right, y down, z = 0); 3D values are metres in the optical frame of the header.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import Point, Vector3

from threedoi_msgs.msg import Classification, Interaction, InteractionArray
from threedoi_ros.geometry import Intrinsics
from threedoi_ros.heads import Classification as HeadAnswer
from threedoi_ros.inference.frame import FrameAnswer, Lifted
from threedoi_ros.inference.preprocess import DEFAULT_LIMITS, InputLimits, validate_points
from threedoi_ros.inference.results import QueryResult

from . import camera_info, image


def _point(values: Any) -> Point:
    v = np.asarray(values, dtype=np.float64).ravel()
    return Point(x=float(v[0]), y=float(v[1]), z=float(v[2]) if v.size > 2 else 0.0)


def _vector(values: Any) -> Vector3:
    v = np.asarray(values, dtype=np.float64).ravel()
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _classification(head: HeadAnswer) -> Classification:
    probs = head.probs
    return Classification(
        label=head.label, classes=list(head.classes), probabilities=[float(probs[c]) for c in head.classes]
    )


def interaction(index: int, result: QueryResult, lifted: Lifted) -> Interaction:
    """One query's answer; `index` is its 0-based position in the request."""
    msg = Interaction(
        index=index,
        point=_point(result.point),
        model_point=[int(v) for v in result.model_point],
        movable=_classification(result.movable),
        rigid=_classification(result.rigid),
        articulation=_classification(result.articulation),
        action=_classification(result.action),
        box=np.asarray(result.box, dtype=np.float32),
        box_normalized=np.asarray(result.box_normalized, dtype=np.float32),
        has_axis=result.articulation.label == "rotation",
        axis_params=np.asarray(result.axis.params, dtype=np.float32),
        affordance_peak=_point(result.affordance_peak),
        affordance_max=float(result.affordance.max()),
        mask_area=result.mask_area,
    )
    if msg.has_axis:
        msg.axis_2d = np.asarray(result.axis.segment, dtype=np.float32)
    it = lifted.interaction
    if it is None:
        msg.note = lifted.error or ""
        return msg
    if it.grasp is not None:
        msg.grasp_source = it.grasp.source
        msg.grasp_pixel = _point(it.grasp.pixel)
        if it.grasp.point_m is not None:
            msg.has_grasp, msg.grasp_point = True, _point(it.grasp.point_m)
    if it.plane is not None:
        msg.has_surface_normal, msg.surface_normal = True, _vector(it.plane.normal)
    if it.axis is not None:
        msg.has_rotation_axis, msg.axis_point, msg.axis_direction = (
            True,
            _point(it.axis.point_m),
            _vector(it.axis.direction),
        )
    if it.direction is not None:
        msg.has_sliding_direction, msg.sliding_direction = True, _vector(it.direction)
    if it.motion is not None:
        msg.motion_type = it.motion.kind
        msg.grasp_path = [_point(p) for p in it.motion.grasp_path_m]
        msg.path_amounts = np.asarray(it.motion.amounts, dtype=np.float32)
        msg.path_unit = it.motion.unit
    msg.note = it.reason or ""
    return msg


def interaction_array(answer: FrameAnswer, header: Any, model: dict[str, str], latency_s: float) -> InteractionArray:
    """The frame's answers with the image's header; `model` holds "device" and "precision"."""
    camera, depth = answer.intrinsics, answer.depth
    return InteractionArray(
        header=header,
        width=camera.width,
        height=camera.height,
        camera_source=InteractionArray.CAMERA_SOURCE_CAMERA_INFO
        if camera.calibrated
        else InteractionArray.CAMERA_SOURCE_DEFAULT,
        fx=float(camera.fx),
        fy=float(camera.fy),
        cx=float(camera.cx),
        cy=float(camera.cy),
        depth_metric=bool(depth.metric),
        depth_source=InteractionArray.DEPTH_SOURCE_DEPTH_IMAGE if depth.metric else InteractionArray.DEPTH_SOURCE_PRIOR,
        depth_scale=float(depth.scale),
        depth_shift_m=float(depth.shift_m),
        depth_residual_m=float(depth.residual_m),
        depth_valid_pixels=int(depth.valid_pixels),
        depth_note=answer.depth_note or "",
        device=str(model["device"]),
        precision=str(model["precision"]),
        latency_s=float(latency_s),
        interactions=[interaction(i, r, lift) for i, (r, lift) in enumerate(zip(answer.results, answer.lifted))],
    )


@dataclass(frozen=True)
class ServiceQuery:
    """What a QueryInteractions request asks, decoded and checked."""

    header: Any
    rgb: np.ndarray  # (H, W, 3) uint8
    intrinsics: Intrinsics | None  # None: the request's K is all zero
    depth: np.ndarray | None  # uint16 mm or float32 m, None: no depth image
    points: np.ndarray  # (N, 2) float64 pixels


def service_query(request: Any, limits: InputLimits = DEFAULT_LIMITS) -> ServiceQuery:
    """A QueryInteractions request's inputs; ValueError with a one-line reason if unusable.

    The image (and depth) at most `limits.max_pixels`, the points finite and inside the image (at
    most `limits.max_queries`, counted before they are read), the camera info valid
    unless its K is all zero, the depth image (unless it has no data) of the image's size. Whether
    the camera info fits the image's size is the answer's to check (answer.camera_for_image).
    """
    try:
        rgb = image.image_to_rgb(request.image, limits.max_pixels)
    except ValueError as exc:
        raise ValueError(f"image: {exc}") from None
    height, width = rgb.shape[:2]
    intrinsics = None
    if any(float(v) != 0.0 for v in request.camera_info.k):
        try:
            intrinsics = camera_info.camera_info_to_intrinsics(request.camera_info)
        except ValueError as exc:
            raise ValueError(f"camera_info: {exc}") from None
    depth = None
    if len(request.depth.data) > 0:
        try:
            depth = image.depth_to_array(request.depth, limits.max_pixels)
        except ValueError as exc:
            raise ValueError(f"depth: {exc}") from None
        if depth.shape != (height, width):
            raise ValueError(f"depth: {depth.shape[1]}x{depth.shape[0]} is not the image's size {width}x{height}")
    if len(request.points) > limits.max_queries:
        raise ValueError(f"points: at most {limits.max_queries} per request, got {len(request.points)}")
    points = validate_points(
        [[float(p.x), float(p.y)] for p in request.points] or np.zeros((0, 2)), (height, width), limits=limits
    )
    return ServiceQuery(request.image.header, rgb, intrinsics, depth, points)
