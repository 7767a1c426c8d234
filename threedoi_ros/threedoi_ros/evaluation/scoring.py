"""From predictions and ground truth to the paper's table: per-instance records, then column means.

A prediction is plain arrays (InstancePrediction / ImagePrediction), so answers taken straight from
the Predictor and answers decoded from a recorded bag go through the same scorer. Columns are
averaged over instances that have ground truth for them (depth: over images), as in docs/metrics.md.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..dataset.annotation import ImageAnnotation, image_source
from ..dataset.groundtruth import InstanceGroundTruth, depth_to_model_frame, rasterize
from ..heads import HEADS, decode_axis_head, peak_cell
from ..inference.results import QueryResult
from ..network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, MODEL_HEIGHT, MODEL_WIDTH
from . import metrics

INSTANCE_COLUMNS = ("movable", "box", "mask", "rigid", "articulation", "axis", "action", "affordance", "affordance_kl")
DEPTH_COLUMNS = ("depth_1.25", "depth_1.25^2", "depth_1.25^3")
COLUMNS = INSTANCE_COLUMNS + DEPTH_COLUMNS
# "correct": rigidity over instances with a rigid label. "authors": over instances with a movable
# label, an unlabelled one counting as wrong (the authors' evaluation code, docs/metrics.md).
PROTOCOLS = ("correct", "authors")


def head_index(head: str, value: object) -> int:
    """A head's answer as a class index, from an index, a label string or a logits vector."""
    classes = HEADS[head]
    if isinstance(value, str):
        if value not in classes:
            raise ValueError(f"{head}: unknown label {value!r} (expected one of {', '.join(classes)})")
        return classes.index(value)
    arr = np.asarray(value)
    if arr.ndim == 1:
        if arr.shape != (len(classes),):
            raise ValueError(f"{head}: expected {len(classes)} logits, got {arr.shape[0]}")
        return int(np.argmax(arr))
    if arr.ndim != 0 or not np.issubdtype(arr.dtype, np.integer) or not 0 <= int(arr) < len(classes):
        raise ValueError(f"{head}: expected a class index in [0, {len(classes)}), a label or logits, got {value!r}")
    return int(arr)


@dataclass(frozen=True)
class InstancePrediction:
    """The model's answer to one query, in the model frame."""

    mask: np.ndarray  # (768, 1024) bool
    box: np.ndarray  # (4,) normalised x1, y1, x2, y2 (the tight box of the mask)
    movable: int  # class indices (heads.HEADS order)
    rigid: int
    articulation: int
    action: int
    axis_params: np.ndarray  # (3,) raw axis head output (a, b, r)
    affordance: np.ndarray  # (192, 256) probabilities

    def __post_init__(self) -> None:
        checks = (
            ("mask", self.mask, (MODEL_HEIGHT, MODEL_WIDTH)),
            ("box", self.box, (4,)),
            ("axis_params", self.axis_params, (3,)),
            ("affordance", self.affordance, (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH)),
        )
        for name, value, shape in checks:
            if np.shape(value) != shape:
                raise ValueError(f"prediction {name}: expected shape {shape}, got {np.shape(value)}")
        for head in HEADS:
            head_index(head, getattr(self, head))

    @classmethod
    def from_outputs(
        cls, mask: np.ndarray, box: object, axis_params: object, affordance: np.ndarray, **heads: object
    ) -> InstancePrediction:
        """Build from arrays with each head given as an index, a label or logits (movable=..., ...)."""
        missing = [h for h in HEADS if h not in heads]
        if missing or len(heads) != len(HEADS):
            raise ValueError(f"prediction: expected the heads {', '.join(HEADS)}, got {', '.join(heads)}")
        return cls(
            mask=np.asarray(mask, dtype=bool),
            box=np.asarray(box, dtype=np.float32),
            axis_params=np.asarray(axis_params, dtype=np.float32),
            affordance=np.asarray(affordance, dtype=np.float32),
            **{h: head_index(h, heads[h]) for h in HEADS},
        )

    @classmethod
    def from_query_result(cls, result: QueryResult) -> InstancePrediction:
        return cls.from_outputs(
            result.model_mask,
            result.box_normalized,
            result.axis.params,
            result.affordance,
            **{h: getattr(result, h).logits for h in HEADS},
        )


@dataclass(frozen=True)
class ImagePrediction:
    instances: tuple[InstancePrediction, ...]  # one per annotated instance, in order
    depth: np.ndarray | None = None  # (768, 1024) raw relative depth, model frame

    def __post_init__(self) -> None:
        if self.depth is not None and np.shape(self.depth) != (MODEL_HEIGHT, MODEL_WIDTH):
            raise ValueError(
                f"prediction depth: expected shape {(MODEL_HEIGHT, MODEL_WIDTH)}, got {np.shape(self.depth)}"
            )

    @classmethod
    def from_query_results(cls, results: Sequence[QueryResult], depth: np.ndarray | None) -> ImagePrediction:
        return cls(tuple(InstancePrediction.from_query_result(r) for r in results), depth)


@dataclass(frozen=True)
class InstanceRecord:
    """One instance's scores; a value is None where its ground truth is missing."""

    image: str
    source: str
    index: int
    gt: Mapping[str, int | None]  # head -> class index, None when not annotated
    pred: Mapping[str, int]  # head -> predicted class index
    box: float | None
    mask: float | None
    axis: float | None
    affordance: float | None  # SIM
    affordance_kl: float | None

    def value(self, column: str, protocol: str = "correct") -> float | None:
        """The instance's value in a column (accuracy columns: 1.0 right, 0.0 wrong)."""
        if column == "rigid" and protocol == "authors":
            return None if self.gt["movable"] is None else float(self.gt["rigid"] == self.pred["rigid"])
        if column in HEADS:
            truth = self.gt[column]
            return None if truth is None else float(truth == self.pred[column])
        if column not in INSTANCE_COLUMNS:
            raise ValueError(f"column: expected one of {', '.join(INSTANCE_COLUMNS)}, got {column!r}")
        return getattr(self, column)


@dataclass(frozen=True)
class ImageRecord:
    image: str
    source: str
    instances: int
    depth: metrics.DepthScore | None  # None: no usable metric depth ground truth

    def value(self, column: str) -> float | None:
        if column not in DEPTH_COLUMNS:
            raise ValueError(f"column: expected one of {', '.join(DEPTH_COLUMNS)}, got {column!r}")
        return None if self.depth is None else self.depth.within[DEPTH_COLUMNS.index(column)]


def _score_instance(
    image: str,
    source: str,
    index: int,
    gt_labels: Mapping[str, int | None],
    truth: InstanceGroundTruth,
    pred: InstancePrediction,
) -> InstanceRecord:
    def first(values: np.ndarray) -> float:
        return float(values[0])

    affordance = kl = None
    if truth.affordance is not None:
        affordance = first(metrics.affordance_sim(pred.affordance[None], truth.affordance[None]))
        kl = first(metrics.affordance_kl(pred.affordance[None], truth.affordance[None]))
    return InstanceRecord(
        image=image,
        source=source,
        index=index,
        gt=dict(gt_labels),
        pred={h: getattr(pred, h) for h in HEADS},
        box=None if truth.box is None else first(metrics.box_iou(pred.box[None], truth.box[None])),
        mask=first(metrics.mask_iou(pred.mask[None], truth.mask[None])) if truth.mask_valid else None,
        axis=None
        if truth.axis is None
        else first(metrics.axis_ea_score(pred.axis_params[None], pred.box[None], truth.axis[None]).score.ea),
        affordance=affordance,
        affordance_kl=kl,
    )


def score_image(
    annotation: ImageAnnotation,
    prediction: ImagePrediction,
    dataset: str,
    depth_gt: np.ndarray | None = None,
) -> tuple[tuple[InstanceRecord, ...], ImageRecord, tuple[InstanceGroundTruth, ...]]:
    """Score one image. `depth_gt` is its metric depth at its own resolution (metres, <= 0 or NaN invalid).

    Returns the instance records, the image record and the rasterised ground truth (for drawing).
    """
    if len(prediction.instances) != len(annotation.instances):
        raise ValueError(
            f"{annotation.name}: {len(prediction.instances)} predictions "
            f"for {len(annotation.instances)} annotated instances"
        )
    source = image_source(annotation.name, dataset)
    truths = tuple(rasterize(inst) for inst in annotation.instances)
    records = tuple(
        _score_instance(annotation.name, source, i, {h: inst.label(h) for h in HEADS}, truth, pred)
        for i, (inst, truth, pred) in enumerate(zip(annotation.instances, truths, prediction.instances))
    )
    depth = None
    if depth_gt is not None:
        if prediction.depth is None:
            raise ValueError(f"{annotation.name}: has metric depth ground truth but no predicted depth")
        depth = metrics.depth_alignment(prediction.depth, depth_to_model_frame(depth_gt))
    return records, ImageRecord(annotation.name, source, len(records), depth), truths


@dataclass(frozen=True)
class ColumnScore:
    mean: float | None  # None when no instance (image) has ground truth for the column
    count: int


@dataclass(frozen=True)
class ConfusionMatrix:
    head: str
    classes: tuple[str, ...]
    counts: np.ndarray  # (k, k) int64, rows = ground truth, columns = prediction

    @property
    def accuracy(self) -> float | None:
        total = int(self.counts.sum())
        return None if total == 0 else float(np.trace(self.counts) / total)


@dataclass(frozen=True)
class ScoreTable:
    protocol: str
    columns: Mapping[str, ColumnScore]
    by_source: Mapping[str, Mapping[str, ColumnScore]]
    confusion: Mapping[str, ConfusionMatrix]
    images: int
    instances: int

    def to_json(self) -> dict:
        def cols(c: Mapping[str, ColumnScore]) -> dict:
            return {k: {"mean": v.mean, "count": v.count} for k, v in c.items()}

        return {
            "protocol": self.protocol,
            "images": self.images,
            "instances": self.instances,
            "columns": cols(self.columns),
            "by_source": {s: cols(c) for s, c in self.by_source.items()},
            "confusion": {
                h: {"classes": list(m.classes), "counts": m.counts.tolist()} for h, m in self.confusion.items()
            },
        }


def _column(values: Iterable[float | None], column: str) -> ColumnScore:
    present = [v for v in values if v is not None]
    if column == "affordance_kl":
        present = [v for v in present if math.isfinite(v)]  # the authors drop infinite KL
    return ColumnScore(float(np.mean(present)) if present else None, len(present))


def _columns(
    instances: Sequence[InstanceRecord], images: Sequence[ImageRecord], protocol: str
) -> dict[str, ColumnScore]:
    out = {c: _column((r.value(c, protocol) for r in instances), c) for c in INSTANCE_COLUMNS}
    out.update({c: _column((r.value(c) for r in images), c) for c in DEPTH_COLUMNS})
    return out


def confusion_matrices(instances: Sequence[InstanceRecord]) -> dict[str, ConfusionMatrix]:
    """Per head, over the instances that have a label for it."""
    out = {}
    for head in HEADS:
        classes = HEADS[head]
        counts = np.zeros((len(classes), len(classes)), dtype=np.int64)
        for r in instances:
            if r.gt[head] is not None:
                counts[r.gt[head], r.pred[head]] += 1
        out[head] = ConfusionMatrix(head, classes, counts)
    return out


def summarize(
    instances: Sequence[InstanceRecord], images: Sequence[ImageRecord], protocol: str = "correct"
) -> ScoreTable:
    """The table over all records, per source (AR / EK / taskonomy / whirl / other), and the confusion matrices."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    sources = sorted({r.source for r in images} | {r.source for r in instances})
    by_source = {
        s: _columns([r for r in instances if r.source == s], [r for r in images if r.source == s], protocol)
        for s in sources
    }
    return ScoreTable(
        protocol,
        _columns(instances, images, protocol),
        by_source,
        confusion_matrices(instances),
        len(images),
        len(instances),
    )


@dataclass(frozen=True)
class GalleryItem:
    """What the contact sheet draws for one poorly scored instance (model frame, downscaled)."""

    column: str
    value: float
    record: InstanceRecord
    rgb: np.ndarray  # (h, w, 3) uint8 thumbnail of the image in the model frame's aspect
    gt_mask: np.ndarray  # (h, w) bool
    pred_mask: np.ndarray  # (h, w) bool
    keypoint: tuple[float, float]  # normalised
    gt_box: np.ndarray | None  # normalised xyxy
    pred_box: np.ndarray
    gt_axis: np.ndarray | None  # normalised segment
    pred_axis: np.ndarray  # decoded about the predicted box's centre
    gt_affordance: tuple[float, float] | None  # normalised point
    pred_affordance: tuple[float, float]  # normalised centre of the most likely cell


THUMBNAIL = (192, 256)  # height, width of a contact-sheet cell's image


def _peak(affordance: np.ndarray) -> tuple[float, float]:
    col, row = peak_cell(affordance)
    return (col + 0.5) / affordance.shape[1], (row + 0.5) / affordance.shape[0]


def _thumbnail_mask(mask: np.ndarray) -> np.ndarray:
    rows = np.linspace(0, mask.shape[0] - 1, THUMBNAIL[0]).astype(int)
    cols = np.linspace(0, mask.shape[1] - 1, THUMBNAIL[1]).astype(int)
    return mask[np.ix_(rows, cols)]


class Scorer:
    """Accumulates records image by image and keeps the worst instances of each column for the contact sheet.

    Only the gallery's few thumbnails are kept, so a whole split can be scored in bounded memory.
    """

    def __init__(self, dataset: str, gallery_size: int = 4) -> None:
        self.dataset = dataset
        self.gallery_size = gallery_size
        self.instances: list[InstanceRecord] = []
        self.images: list[ImageRecord] = []
        self._worst: dict[str, list[tuple[float, int, GalleryItem]]] = {}
        self._order = 0
        self._names: set[str] = set()

    def add(
        self,
        annotation: ImageAnnotation,
        prediction: ImagePrediction,
        depth_gt: np.ndarray | None = None,
        rgb: np.ndarray | None = None,
    ) -> tuple[InstanceRecord, ...]:
        """Score one image; with its RGB (any size) its worst instances become gallery candidates."""
        if annotation.name in self._names:
            raise ValueError(f"{annotation.name}: scored twice")
        records, image_record, truths = score_image(annotation, prediction, self.dataset, depth_gt)
        self._names.add(annotation.name)
        self.instances.extend(records)
        self.images.append(image_record)
        if rgb is not None and self.gallery_size > 0:
            self._offer(annotation, prediction, records, truths, rgb)
        return records

    def _offer(
        self,
        annotation: ImageAnnotation,
        prediction: ImagePrediction,
        records: Sequence[InstanceRecord],
        truths: Sequence[InstanceGroundTruth],
        rgb: np.ndarray,
    ) -> None:
        thumb = None
        for record, inst, truth, pred in zip(records, annotation.instances, truths, prediction.instances):
            for column in INSTANCE_COLUMNS:
                value = record.value(column)
                if value is None or not math.isfinite(value):
                    continue
                heap = self._worst.setdefault(column, [])
                # KL is lower-is-better: its worst are the largest; every other column's the smallest.
                key = value if column == "affordance_kl" else -value
                self._order += 1
                if len(heap) >= self.gallery_size and key <= heap[0][0]:
                    continue
                if thumb is None:
                    thumb = cv2.resize(rgb, (THUMBNAIL[1], THUMBNAIL[0]), interpolation=cv2.INTER_AREA)
                centers = metrics.box_centers(pred.box[None])
                item = GalleryItem(
                    column=column,
                    value=value,
                    record=record,
                    rgb=thumb,
                    gt_mask=_thumbnail_mask(truth.mask),
                    pred_mask=_thumbnail_mask(pred.mask),
                    keypoint=inst.keypoint,
                    gt_box=truth.box,
                    pred_box=pred.box,
                    gt_axis=None if truth.axis is None else metrics.border_segments(truth.axis[None], centers)[0],
                    pred_axis=decode_axis_head(pred.axis_params[None], centers)[0],
                    gt_affordance=inst.affordance,
                    pred_affordance=_peak(pred.affordance),
                )
                entry = (key, -self._order, item)
                if len(heap) < self.gallery_size:
                    heapq.heappush(heap, entry)
                else:
                    heapq.heapreplace(heap, entry)

    def gallery(self) -> dict[str, list[GalleryItem]]:
        """Per column, its worst instances, worst first (ties: the earliest scored first)."""
        return {
            c: [e[2] for e in sorted(self._worst[c], key=lambda e: (-e[0], -e[1]))]
            for c in INSTANCE_COLUMNS
            if c in self._worst
        }

    def table(self, protocol: str = "correct") -> ScoreTable:
        return summarize(self.instances, self.images, protocol)
