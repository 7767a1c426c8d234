"""One annotated image in the authors' format (docs/dataset.md), parsed into checked, immutable values.

The authors' files hold plain dicts; a typo in one of them would otherwise surface as a wrong
score far from its cause, so every field is checked here and a bad one is reported with the
image name and the instance index.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from ..heads import ACTION, HEADS
from ..network.config import MODEL_HEIGHT, MODEL_WIDTH

NOT_ANNOTATED = "n/a"

# Label strings of the annotation files -> class index of each head (`heads.HEADS` order). The
# files spell the free action both "free" and "free movement".
LABELS: dict[str, dict[str, int]] = {
    head: {name: i for i, name in enumerate(classes)} for head, classes in HEADS.items()
}
LABELS["action"]["free movement"] = ACTION.index("free")
# The file's key for each head (the authors call the articulation "kinematic").
LABEL_KEYS = {"movable": "movable", "rigid": "rigid", "articulation": "kinematic", "action": "pull_or_push"}

# Normalised coordinates may overshoot [0, 1] by this much (annotation tools round at borders).
COORD_TOLERANCE = 1e-3
# The authors' images carry at most 15 instances (their 15 query slots) and polygons of tens to
# hundreds of points; far larger entries are refused, so one entry cannot make a tool work for minutes.
MAX_INSTANCES = 15
MAX_POLYGON_POINTS = 10_000


class DatasetError(ValueError):
    """Bad data, naming the image (and the instance) it was found in."""

    def __init__(self, image: str, reason: str, index: int | None = None) -> None:
        self.image = image
        self.index = index
        self.reason = reason
        where = image if index is None else f"{image} instance {index}"
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True)
class Instance:
    """One query of an image: normalised coordinates (x / width, y / height); None = not annotated."""

    keypoint: tuple[float, float]
    movable: int
    rigid: int | None
    articulation: int | None
    action: int | None
    affordance: tuple[float, float] | None
    axis: tuple[float, float, float, float] | None
    box: tuple[float, float, float, float] | None
    polygon: tuple[tuple[float, float], ...]  # empty when the mask is not annotated

    def label(self, head: str) -> int | None:
        """Class index of a head ("movable", "rigid", "articulation", "action"), None if not annotated."""
        return getattr(self, head)

    @property
    def model_point(self) -> tuple[int, int]:
        """The model-frame pixel the authors prompt with: (int(x * 1024), int(y * 768)), kept inside the frame."""
        x, y = self.keypoint
        return min(int(x * MODEL_WIDTH), MODEL_WIDTH - 1), min(int(y * MODEL_HEIGHT), MODEL_HEIGHT - 1)

    def query_pixel(self, image_size: tuple[int, int]) -> tuple[float, float]:
        """A pixel (x, y) of an image of (height, width) that the Predictor maps to `model_point`.

        The centre of the model pixel scaled back, so truncation in the Predictor cannot land one
        pixel off the authors' integer point.
        """
        height, width = image_size
        mx, my = self.model_point
        return (mx + 0.5) * width / MODEL_WIDTH, (my + 0.5) * height / MODEL_HEIGHT

    def to_dict(self) -> dict:
        """The instance in the authors' format, every key present ("n/a" / -1 / [] when missing)."""

        def name(head: str) -> str:
            index = self.label(head)
            return NOT_ANNOTATED if index is None else HEADS[head][index]

        return {
            "keypoint": list(self.keypoint),
            "movable": name("movable"),
            "rigid": name("rigid"),
            "kinematic": name("articulation"),
            "pull_or_push": name("action"),
            "affordance": list(self.affordance) if self.affordance else [-1, -1],
            "axis": list(self.axis) if self.axis else [-1, -1, -1, -1],
            "bbox": list(self.box) if self.box else [-1, -1, -1, -1],
            "mask": [list(p) for p in self.polygon],
        }


@dataclass(frozen=True)
class ImageAnnotation:
    """One entry of a data_<split>.pt file."""

    name: str
    instances: tuple[Instance, ...]

    def to_dict(self) -> dict:
        return {"img_name": self.name, "instances": [inst.to_dict() for inst in self.instances]}


def image_source(image_name: str, dataset: str) -> str:
    """Where an image comes from (the per-source breakdown): whirl by dataset, else by name prefix."""
    if dataset.startswith("whirl"):
        return "whirl"
    prefix = image_name.split("_", 1)[0]
    return prefix if prefix in ("AR", "EK", "taskonomy") else "other"


def _numbers(value: object, count: int, what: str) -> tuple[float, ...]:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence) or len(value) != count:
        raise ValueError(f"{what}: expected a list of {count} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{what}: expected finite numbers, got {value!r}")
        out.append(float(v))
    return tuple(out)


def _in_unit_square(values: tuple[float, ...], what: str) -> None:
    if any(v < -COORD_TOLERANCE or v > 1 + COORD_TOLERANCE for v in values):
        raise ValueError(f"{what}: normalised coordinates must lie in [0, 1], got {list(values)}")


def _optional_numbers(raw: Mapping, key: str, count: int) -> tuple[float, ...] | None:
    """Coordinates, or None for the missing marker (first value <= -0.5, the authors' validity test)."""
    if key not in raw:
        return None
    values = _numbers(raw[key], count, key)
    if values[0] <= -0.5:
        return None
    _in_unit_square(values, key)
    return values


def _label(raw: Mapping, head: str, required: bool) -> int | None:
    key = LABEL_KEYS[head]
    if key not in raw:
        if required:
            raise ValueError(f"{key}: missing")
        return None
    value = raw[key]
    if not required and value == NOT_ANNOTATED:
        return None
    if not isinstance(value, str) or value not in LABELS[head]:
        allowed = list(LABELS[head]) + ([] if required else [NOT_ANNOTATED])
        raise ValueError(f"{key}: unknown label {value!r} (expected one of {', '.join(allowed)})")
    return LABELS[head][value]


def _polygon(raw: Mapping) -> tuple[tuple[float, float], ...]:
    value = raw.get("mask", [])
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
        raise ValueError(f"mask: expected a list of [x, y] points, got {value!r}")
    if len(value) == 0:
        return ()
    if len(value) < 3:
        raise ValueError(f"mask: a polygon needs at least 3 points, got {len(value)}")
    if len(value) > MAX_POLYGON_POINTS:
        raise ValueError(f"mask: a polygon of {len(value)} points, more than {MAX_POLYGON_POINTS}")
    points = tuple(_numbers(p, 2, "mask point") for p in value)
    for p in points:
        _in_unit_square(p, "mask point")
    return points  # type: ignore[return-value]


def parse_instance(raw: object, image: str, index: int) -> Instance:
    """An instance dict in the authors' format -> Instance, or DatasetError naming image and index.

    Absent keys other than `keypoint` and `movable` count as not annotated; unknown keys are ignored.
    """
    try:
        if not isinstance(raw, Mapping):
            raise ValueError(f"expected a dict, got {type(raw).__name__}")
        if "keypoint" not in raw:
            raise ValueError("keypoint: missing")
        keypoint = _numbers(raw["keypoint"], 2, "keypoint")
        _in_unit_square(keypoint, "keypoint")
        box = _optional_numbers(raw, "bbox", 4)
        if box is not None and (box[2] < box[0] or box[3] < box[1]):
            raise ValueError(f"bbox: expected x1 <= x2 and y1 <= y2, got {list(box)}")
        return Instance(
            keypoint=keypoint,  # type: ignore[arg-type]
            movable=_label(raw, "movable", required=True),  # type: ignore[arg-type]
            rigid=_label(raw, "rigid", required=False),
            articulation=_label(raw, "articulation", required=False),
            action=_label(raw, "action", required=False),
            affordance=_optional_numbers(raw, "affordance", 2),  # type: ignore[arg-type]
            axis=_optional_numbers(raw, "axis", 4),  # type: ignore[arg-type]
            box=box,  # type: ignore[arg-type]
            polygon=_polygon(raw),
        )
    except ValueError as exc:
        raise DatasetError(image, str(exc), index) from None


def parse_entry(raw: object, position: int) -> ImageAnnotation:
    """One image entry {"img_name", "instances"} -> ImageAnnotation; `position` names a nameless entry."""
    if not isinstance(raw, Mapping):
        raise DatasetError(f"entry {position}", f"expected a dict, got {type(raw).__name__}")
    name = raw.get("img_name")
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name in (".", ".."):
        raise DatasetError(f"entry {position}", f"img_name: expected a file name, got {name!r}")
    instances = raw.get("instances")
    if not isinstance(instances, Sequence) or isinstance(instances, (str, bytes)):
        raise DatasetError(name, f"instances: expected a list, got {type(instances).__name__}")
    if len(instances) == 0:
        raise DatasetError(name, "instances: no instance annotated")
    if len(instances) > MAX_INSTANCES:
        raise DatasetError(name, f"instances: {len(instances)}, more than the model's {MAX_INSTANCES} query slots")
    return ImageAnnotation(name, tuple(parse_instance(inst, name, i) for i, inst in enumerate(instances)))
