"""`~/evaluation`: per-query model-frame outputs, exact, for offline scoring of recorded runs.

The human- and robot-facing outputs are at the image's resolution (label image, max affordance,
metric depth); the paper's metrics need each query's 768x1024 mask, its 192x256 affordance, the
head logits and the raw model-frame depth. This JSON carries them losslessly (arrays as
zlib-compressed base64), so a recording scores exactly like the predictor it came from.
"""

from __future__ import annotations

import base64
import json
import zlib
from typing import Any

import numpy as np

from threedoi_ros.evaluation.scoring import ImagePrediction, InstancePrediction
from threedoi_ros.inference.frame import FrameAnswer
from threedoi_ros.network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, MODEL_HEIGHT, MODEL_WIDTH

SCHEMA = "threedoi_ros/evaluation"
VERSION = 1


def _pack(array: np.ndarray) -> str:
    return base64.b64encode(zlib.compress(np.ascontiguousarray(array).tobytes(), 1)).decode("ascii")


def _unpack(text: str, dtype: type, shape: tuple[int, ...]) -> np.ndarray:
    raw = zlib.decompress(base64.b64decode(text))
    expected = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if len(raw) != expected:
        raise ValueError(
            f"evaluation array has {len(raw)} bytes, expected {expected} for {shape} {np.dtype(dtype).name}"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def evaluation_json(answer: FrameAnswer, raw_depth: np.ndarray, header: Any) -> str:
    queries = []
    for r in answer.results:
        queries.append(
            {
                "point": [float(r.point[0]), float(r.point[1])],
                "mask": _pack(np.packbits(r.model_mask)),
                "box": [float(v) for v in r.box_normalized],
                "logits": {
                    h: [float(v) for v in getattr(r, h).logits] for h in ("movable", "rigid", "articulation", "action")
                },
                "axis_params": [float(v) for v in r.axis.params],
                "affordance": _pack(r.affordance.astype(np.float32)),
            }
        )
    return json.dumps(
        {
            "schema": SCHEMA,
            "version": VERSION,
            "stamp": {"sec": int(header.stamp.sec), "nanosec": int(header.stamp.nanosec)},
            "frame_id": str(header.frame_id),
            "depth": _pack(raw_depth.astype(np.float32)),
            "queries": queries,
        }
    )


def parse_evaluation(text: str) -> tuple[tuple[int, int], list[tuple[float, float]], ImagePrediction]:
    """(stamp, query points, prediction) from an `~/evaluation` message; ValueError if malformed."""
    try:
        doc = json.loads(text)
        if doc.get("schema") != SCHEMA or doc.get("version") != VERSION:
            raise ValueError(f"not a {SCHEMA} v{VERSION} document")
        instances = []
        for q in doc["queries"]:
            mask = np.unpackbits(_unpack(q["mask"], np.uint8, ((MODEL_HEIGHT * MODEL_WIDTH + 7) // 8,)))[
                : MODEL_HEIGHT * MODEL_WIDTH
            ]
            instances.append(
                InstancePrediction.from_outputs(
                    mask.reshape(MODEL_HEIGHT, MODEL_WIDTH).astype(bool),
                    q["box"],
                    q["axis_params"],
                    _unpack(q["affordance"], np.float32, (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH)),
                    **{h: np.asarray(v, dtype=np.float32) for h, v in q["logits"].items()},
                )
            )
        depth = _unpack(doc["depth"], np.float32, (MODEL_HEIGHT, MODEL_WIDTH))
        stamp = (int(doc["stamp"]["sec"]), int(doc["stamp"]["nanosec"]))
        points = [(float(q["point"][0]), float(q["point"][1])) for q in doc["queries"]]
    except (KeyError, TypeError, json.JSONDecodeError, zlib.error, ValueError, base64.binascii.Error) as exc:
        raise ValueError(f"evaluation message: {exc}") from None
    return stamp, points, ImagePrediction(tuple(instances), depth)
