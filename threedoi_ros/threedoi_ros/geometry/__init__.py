"""3D interaction from a 2D prediction: camera, metric depth, the part's plane, axis and motion.

Pure numpy/OpenCV. Frames and units: pixels x right, y down (pixel centres at integers); the
camera optical frame x right, y down, z forward, in metres; angles in radians.
"""

from .camera import DEFAULT_HFOV_RAD, Intrinsics
from .depth import MetricDepth, check_registered_size, fit_depth, metric_depth, prior_depth, sensor_depth_to_metres
from .interaction import Grasp, Interaction3D, LiftSettings, lift_axis, lift_interaction, lift_result
from .motion import MotionProposal, RotationAxis, rotation_motion, translation_motion
from .plane import Plane, fit_plane

__all__ = [
    "DEFAULT_HFOV_RAD",
    "Grasp",
    "Interaction3D",
    "Intrinsics",
    "LiftSettings",
    "MetricDepth",
    "MotionProposal",
    "Plane",
    "RotationAxis",
    "check_registered_size",
    "fit_depth",
    "fit_plane",
    "lift_axis",
    "lift_interaction",
    "lift_result",
    "metric_depth",
    "prior_depth",
    "rotation_motion",
    "sensor_depth_to_metres",
    "translation_motion",
]
