"""What the predictor returns for one query point.

Resolutions: "input" means the user's image (H x W, pixel coordinates x right, y down); "model"
means the 768 x 1024 model frame; the affordance map is 192 x 256 over the model frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..heads import Classification


@dataclass(frozen=True)
class AxisPrediction:
    """The rotation-axis head. Meaningful when the articulation is rotation."""

    params: np.ndarray  # (3,) float32, raw head output (sin 2t, cos 2t, r) before normalisation
    segment_normalized: np.ndarray  # (4,) x1, y1, x2, y2 in [0, 1] of the model frame, x1 <= x2
    segment: np.ndarray  # (4,) the same segment in input pixels


@dataclass(frozen=True)
class QueryResult:
    point: tuple[float, float]  # the query as given, input pixels
    model_point: tuple[int, int]  # the model-frame pixel the network was prompted with
    movable: Classification  # one_hand / two_hands / fixture
    rigid: Classification  # no / yes
    articulation: Classification  # freeform / rotation / translation
    action: Classification  # free / pull / push
    mask: np.ndarray  # (H, W) bool, input resolution
    mask_logits: np.ndarray  # (H, W) float32, input resolution
    model_mask: np.ndarray  # (768, 1024) bool, model frame (what the paper scores)
    box: np.ndarray  # (4,) float32 x_min, y_min, x_max, y_max in input pixels
    box_normalized: np.ndarray  # (4,) float32, the model-frame mask's box / (1024, 768)
    axis: AxisPrediction
    affordance: np.ndarray  # (192, 256) float32 probabilities, model frame
    affordance_peak: tuple[float, float]  # most likely cell centre, input pixels

    @property
    def mask_area(self) -> int:
        """Pixels of the mask at input resolution."""
        return int(self.mask.sum())
