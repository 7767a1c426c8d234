"""The `~/interactions` JSON: the machine interface for manipulation stacks.

Schema `threedoi_ros/interactions`, version 1 (documented in docs/node.md). Pixels are the colour
image's (x right, y down); 3D values are metres in the image's optical frame (x right, y down,
z forward), the frame of the image header.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from threedoi_ros.inference.frame import FrameAnswer, Lifted
from threedoi_ros.io.serialize import query_json

SCHEMA = "threedoi_ros/interactions"
VERSION = 1


def _vec(values: np.ndarray | None, digits: int = 4) -> list[float] | None:
    return None if values is None else [round(float(v), digits) for v in np.asarray(values).ravel()]


def _lifted_json(lifted: Lifted) -> dict[str, Any]:
    it = lifted.interaction
    if it is None:
        return {
            "grasp": None,
            "surface_normal": None,
            "axis_3d": None,
            "translation_direction": None,
            "motion": None,
            "note": lifted.error,
        }
    grasp = (
        None
        if it.grasp is None
        else {"pixel": _vec(it.grasp.pixel, 2), "point_m": _vec(it.grasp.point_m), "source": it.grasp.source}
    )
    motion = None
    if it.motion is not None:
        motion = {
            "type": it.motion.kind,
            "unit": it.motion.unit,
            "amounts": _vec(it.motion.amounts),
            "grasp_path_m": [_vec(p) for p in it.motion.grasp_path_m],
        }
    return {
        "grasp": grasp,
        "surface_normal": _vec(None if it.plane is None else it.plane.normal),
        "axis_3d": None
        if it.axis is None
        else {"point_m": _vec(it.axis.point_m), "direction": _vec(it.axis.direction)},
        "translation_direction": _vec(it.direction),
        "motion": motion,
        "note": it.reason,
    }


def interactions_document(
    answer: FrameAnswer, header: Any, model: dict[str, Any], latency_s: float | None = None
) -> dict[str, Any]:
    """The JSON document for one answered frame (as a dict)."""
    camera = answer.intrinsics
    depth = answer.depth
    return {
        "schema": SCHEMA,
        "version": VERSION,
        "stamp": {"sec": int(header.stamp.sec), "nanosec": int(header.stamp.nanosec)},
        "frame_id": str(header.frame_id),
        "image": {"width": camera.width, "height": camera.height},
        "camera": {
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "source": "camera_info" if camera.calibrated else "default",
        },
        "depth": {
            "metric": depth.metric,
            "source": "depth_image" if depth.metric else "prior",
            "scale": depth.scale,
            "shift_m": depth.shift_m,
            "residual_m": depth.residual_m,
            "valid_pixels": depth.valid_pixels,
            "note": answer.depth_note,
        },
        "model": model,
        "latency_s": None if latency_s is None else round(latency_s, 4),
        "queries": [
            {"index": i + 1, **query_json(r), **_lifted_json(lift)}
            for i, (r, lift) in enumerate(zip(answer.results, answer.lifted))
        ],
    }


def interactions_json(answer: FrameAnswer, header: Any, model: dict[str, Any], latency_s: float | None = None) -> str:
    return json.dumps(interactions_document(answer, header, model, latency_s), separators=(",", ":"))
