"""sensor_msgs/CameraInfo <-> the core's pinhole Intrinsics."""

from __future__ import annotations

from typing import Any

import numpy as np

from threedoi_ros.geometry import Intrinsics

from .messages import make_message


def camera_info_to_intrinsics(msg: Any) -> Intrinsics:
    """fx, fy, cx, cy from K of a calibrated CameraInfo (an all-zero K means uncalibrated: ValueError).

    Images are assumed rectified or nearly distortion-free; D is not applied.
    """
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise ValueError(f"camera info has no image size ({width}x{height})")
    k = [float(v) for v in msg.k]
    if len(k) != 9:
        raise ValueError(f"camera info K has {len(k)} values, expected 9")
    if k[0] == 0.0 and k[4] == 0.0:
        raise ValueError("camera info K is all zero: the camera is not calibrated")
    return Intrinsics.from_matrix(k, width, height)


def intrinsics_to_camera_info(intrinsics: Intrinsics, header: Any, camera_info_cls: type) -> Any:
    """The pinhole camera of an image as a CameraInfo (K, P, identity R, no distortion), e.g. for
    a depth image registered to it, so that depth_image_proc can turn the pair into a point cloud."""
    fx, fy, cx, cy = float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy)
    return make_message(
        camera_info_cls,
        header=header,
        height=int(intrinsics.height),
        width=int(intrinsics.width),
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]),
        r=np.eye(3).ravel(),
        p=np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
    )
