"""Results as plain data: the JSON entries and the array bundle written by `threedoi predict`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..inference.results import QueryResult


def _floats(values: Sequence[float] | np.ndarray, digits: int = 3) -> list[float]:
    return [round(float(v), digits) for v in values]


def query_json(result: QueryResult) -> dict:
    """One query's 2D answer. `axis_segment` is null unless the articulation is rotation."""
    rotation = result.articulation.label == "rotation"
    return {
        "point": _floats(result.point, 2),
        "model_point": list(result.model_point),
        "movable": result.movable.to_json(),
        "rigid": result.rigid.to_json(),
        "articulation": result.articulation.to_json(),
        "action": result.action.to_json(),
        "box": _floats(result.box, 2),
        "box_normalized": _floats(result.box_normalized, 6),
        "axis_segment": _floats(result.axis.segment, 2) if rotation else None,
        "axis_params": _floats(result.axis.params, 6),
        "affordance_peak": _floats(result.affordance_peak, 2),
        "affordance_max": round(float(result.affordance.max()), 6),
        "mask_area": result.mask_area,
    }


def result_arrays(results: Sequence[QueryResult], depth: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays.npz bundle: N queries, H x W the input image, the rest in the model frame."""
    return {
        "masks": np.stack([r.mask for r in results]),
        "mask_logits": np.stack([r.mask_logits for r in results]).astype(np.float32),
        "affordance": np.stack([r.affordance for r in results]).astype(np.float32),
        "depth": depth.astype(np.float32),
        "movable_logits": np.stack([r.movable.logits for r in results]).astype(np.float32),
        "rigid_logits": np.stack([r.rigid.logits for r in results]).astype(np.float32),
        "articulation_logits": np.stack([r.articulation.logits for r in results]).astype(np.float32),
        "action_logits": np.stack([r.action.logits for r in results]).astype(np.float32),
        "axis_params": np.stack([r.axis.params for r in results]).astype(np.float32),
        "boxes": np.stack([r.box for r in results]).astype(np.float32),
        "axis_segments": np.stack([r.axis.segment for r in results]).astype(np.float32),
    }
