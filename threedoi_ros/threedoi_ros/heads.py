"""Decoding the network's heads: the class lists, the classification answers, the rotation axis and
the affordance peak.

This module is the one source of truth for the class names: the node, the scoring, the dataset
parser and the messages all read `HEADS` (index order of each head's logits, docs/model.md
"Decoding the heads").

Axis coordinates are normalised (x / 1024, y / 768). The line, relative to a centre (cx, cy) (the
centre of the predicted box), is (x - cx) cos t + (y - cy) sin t = r. Both axis conversions follow
the authors' `axis_ops`, so that decoded axes and EA-scores match theirs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MOVABLE = ("one_hand", "two_hands", "fixture")
RIGID = ("no", "yes")
ARTICULATION = ("freeform", "rotation", "translation")
ACTION = ("free", "pull", "push")

HEADS: dict[str, tuple[str, ...]] = {
    "movable": MOVABLE,
    "rigid": RIGID,
    "articulation": ARTICULATION,
    "action": ACTION,
}

AXIS_EPS = 1e-5  # the authors' shift of (sin 2t, cos 2t) and their border tolerance
UNIT_EPS = 1e-12  # F.normalize's floor on the norm
MAX_OFFSET = np.sqrt(2) / 2


def softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return shifted / shifted.sum(axis=-1, keepdims=True)


@dataclass(frozen=True)
class Classification:
    """One head's answer for one query: the argmax class and the softmax over all classes."""

    classes: tuple[str, ...]
    logits: np.ndarray  # (k,) float32

    @property
    def index(self) -> int:
        return int(np.argmax(self.logits))

    @property
    def label(self) -> str:
        return self.classes[self.index]

    @property
    def probs(self) -> dict[str, float]:
        return dict(zip(self.classes, softmax(self.logits.astype(np.float64)).tolist()))

    def to_json(self) -> dict:
        return {"label": self.label, "probs": self.probs}


def box_centers(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) boxes x_min, y_min, x_max, y_max -> (N, 2) centres, in the boxes' own float dtype
    (the axis is decoded about the centre of the predicted box)."""
    b = np.asarray(boxes).reshape(-1, 4)
    return np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2], axis=1)


def _normalise(sin: np.ndarray, cos: np.ndarray, r: np.ndarray, fold: bool) -> tuple[np.ndarray, np.ndarray]:
    """Angle of the vector (sin, cos) after the authors' +1e-5 shift and unit normalisation, and
    r divided by the same norm.

    `fold` maps the angle into [0, pi) (negating r when it moves by pi); otherwise into [0, 2 pi).
    """
    sin = sin + AXIS_EPS
    cos = cos + AXIS_EPS
    norm = np.sqrt(sin**2 + cos**2)
    angle = np.arctan2(sin / norm, cos / norm)
    r = r / norm
    negative = angle < 0
    if fold:
        r = np.where(negative, -r, r)
        angle = np.where(negative, angle + np.pi, angle)
    else:
        angle = np.where(negative, angle + 2 * np.pi, angle)
    return angle, r


def decode_axis(params: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(N, 3) head outputs and (N, 2) centres -> (N, 4) segments x1, y1, x2, y2 with x1 <= x2.

    The segment joins the two points where the line leaves the unit square, found by testing
    x = 0, x = 1, then y = 0, y = 1; if fewer than two are found the authors' fallback
    (0, y at x=0), (x at y=0, 0) is used.
    """
    params = np.asarray(params, dtype=np.float64).reshape(-1, 3)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    two_t, r = _normalise(params[:, 0], params[:, 1], params[:, 2], fold=False)
    t = two_t / 2
    sin, cos = np.sin(t), np.cos(t)
    r = np.clip(r, -MAX_OFFSET, MAX_OFFSET)
    cx, cy = centers[:, 0], centers[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        y_at_x0 = (r - cos * (0.0 - cx)) / sin + cy
        y_at_x1 = (r - cos * (1.0 - cx)) / sin + cy
        x_at_y0 = (r - sin * (0.0 - cy)) / cos + cx
        x_at_y1 = (r - sin * (1.0 - cy)) / cos + cx
    segments = np.empty((params.shape[0], 4))
    for i in range(params.shape[0]):
        candidates = ((0.0, y_at_x0[i]), (1.0, y_at_x1[i]), (x_at_y0[i], 0.0), (x_at_y1[i], 1.0))
        found: list[tuple[float, float]] = []
        for k, (x, y) in enumerate(candidates):
            value = y if k < 2 else x
            if (k < 2 or len(found) < 2) and -AXIS_EPS < value < 1.0 + AXIS_EPS:
                found.append((x, y))
        if len(found) != 2:
            found = [(0.0, y_at_x0[i]), (x_at_y0[i], 0.0)]
        found.sort(key=lambda p: p[0])
        segments[i] = (found[0][0], found[0][1], found[1][0], found[1][1])
    return segments


def decode_axis_head(params: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(N, 3) raw axis-head outputs (a, b, r) and (N, 2) centres -> (N, 4) segments.

    (a, b) is first scaled to unit length (F.normalize, r untouched), as the authors' evaluation
    and demo do, then decoded with `decode_axis`.
    """
    params = np.asarray(params, dtype=np.float64).reshape(-1, 3)
    norm = np.maximum(np.linalg.norm(params[:, :2], axis=1, keepdims=True), UNIT_EPS)
    return decode_axis(np.concatenate([params[:, :2] / norm, params[:, 2:]], axis=1), centers)


def encode_axis(segments: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(N, 4) segments and (N, 2) centres -> (N, 3) (sin 2t, cos 2t, r), t folded into [0, pi).

    The inverse of `decode_axis` up to the choice of endpoints; used to turn ground-truth axes into
    the head's parameterisation for scoring.
    """
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    shifted = np.clip(seg - np.concatenate([centers, centers], axis=1), -1.0, 1.0)
    x1, y1, x2, y2 = shifted.T
    t, r = _normalise(x2 - x1, y1 - y2, x2 * y1 - x1 * y2, fold=True)
    return np.stack([np.sin(2 * t), np.cos(2 * t), r], axis=1)


def peak_cell(prob: np.ndarray) -> tuple[int, int]:
    """(column, row) of the most likely cell of a (h, w) affordance map (first one on ties)."""
    row, col = np.unravel_index(int(np.argmax(prob)), prob.shape)
    return int(col), int(row)


def cell_to_pixel(cell: tuple[int, int], map_size: tuple[int, int], image_size: tuple[int, int]) -> tuple[float, float]:
    """Centre of a map cell in pixel coordinates (x, y) of an image of (height, width).

    Pixel coordinates are indices (the centre of pixel 0 is 0.0), like the query points.
    """
    (col, row), (map_h, map_w), (height, width) = cell, map_size, image_size
    return (col + 0.5) * width / map_w - 0.5, (row + 0.5) * height / map_h - 0.5
