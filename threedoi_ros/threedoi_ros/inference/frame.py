"""Everything the node says about one frame: the 2D answers, metric depth, and each query in 3D.

Pure numpy/torch, shared by the ROS node and the offline tools; the message conversions live in
`msg_adapters`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..geometry import Interaction3D, Intrinsics, LiftSettings, MetricDepth, lift_result, metric_depth
from ..render.overlay import affordance_at_input, label_image
from .predictor import Predictor
from .results import QueryResult


@dataclass(frozen=True)
class Lifted:
    """A query's 3D interaction, or why there is none (`error`, e.g. no valid depth on the part)."""

    interaction: Interaction3D | None
    error: str | None


@dataclass(frozen=True)
class FrameAnswer:
    """One frame's answer. The image-sized maps (`labels`, `affordance`) are computed on first use
    only, so a caller that publishes neither does not pay for them."""

    results: list[QueryResult]
    lifted: list[Lifted]
    depth: MetricDepth  # metres at the image's resolution
    intrinsics: Intrinsics  # of the image; `calibrated` False for the default
    depth_note: str | None  # why a given depth image was not used (the prior was), else None

    @cached_property
    def labels(self) -> np.ndarray:
        """(H, W) uint8: 0 background, k = query k (1-based), overlaps by mask logit."""
        return label_image(self.results)

    @cached_property
    def affordance(self) -> np.ndarray:
        """(H, W) float32, per-pixel maximum over the queries."""
        return affordance_at_input(self.results, self.depth.metres.shape)


def answer_frame(
    predictor: Predictor,
    rgb: np.ndarray,
    points: np.ndarray,
    intrinsics: Intrinsics | None = None,
    sensor_depth: np.ndarray | None = None,
    settings: LiftSettings = LiftSettings(),
    encode: bool = True,
) -> FrameAnswer:
    """Answer `points` on `rgb`; `encode=False` reuses the predictor's current image (a new click
    on an image it already encoded). `sensor_depth` is a registered depth image (uint16 mm or
    float32 m); without it, or when the fit is refused, the authors' depth prior is used and the
    answer says so (`depth.metric` False, `depth_note` the reason)."""
    if encode:
        predictor.set_image(rgb)
    results = predictor.predict(points)
    height, width = predictor.image_size
    camera = camera_for_image(intrinsics, width, height)
    relative = predictor.depth_at_input_resolution()
    depth_note = None
    try:
        depth = metric_depth(relative, sensor_depth)
    except ValueError as exc:
        depth, depth_note = metric_depth(relative), str(exc)
    lifted = []
    for r in results:
        try:
            lifted.append(Lifted(lift_result(r, depth.metres, camera, settings), None))
        except ValueError as exc:
            lifted.append(Lifted(None, str(exc)))
    return FrameAnswer(results, lifted, depth, camera, depth_note)


def intrinsics_fit(intrinsics: Intrinsics, width: int, height: int) -> bool:
    """The calibration is for this image size, or for one of the same aspect ratio (the image
    is then a resized copy)."""
    return (
        intrinsics.size == (height, width)
        or abs(intrinsics.width / intrinsics.height - width / height) <= 0.01 * width / height
    )


def camera_for_image(intrinsics: Intrinsics | None, width: int, height: int) -> Intrinsics:
    """The intrinsics to use for a `width` x `height` image: the given ones (rescaled if the image is
    a resized copy of the calibrated one, same aspect ratio), else the authors' default."""
    if intrinsics is None:
        return Intrinsics.default(width, height)
    if intrinsics.size == (height, width):
        return intrinsics
    if not intrinsics_fit(intrinsics, width, height):
        raise ValueError(
            f"camera info is for {intrinsics.width}x{intrinsics.height} images but the image is {width}x{height}"
        )
    return intrinsics.scaled(width, height)
