"""sensor_msgs/CameraInfo -> the core's pinhole Intrinsics."""

from __future__ import annotations

from typing import Any

from threedoi_ros.geometry import Intrinsics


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
