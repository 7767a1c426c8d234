"""The evaluation report: report.md beside the paper's numbers, results.json, CSVs and pictures.

Every file is written atomically. A report whose caller says frames were missed or scoring was
partial is marked incomplete in report.md (banner) and results.json ("complete": false), and
stub files saying so replace any previous report before anything else is written, so that an
interrupted run never leaves an old "complete" report vouching for new files.
"""

from __future__ import annotations

import json
import os
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from matplotlib.figure import Figure

from ..heads import HEADS
from ..io.files import csv_text, save_figure, write_text_atomic
from ..io.images import write_image_file
from .scoring import (
    COLUMNS,
    DEPTH_COLUMNS,
    INSTANCE_COLUMNS,
    ConfusionMatrix,
    GalleryItem,
    ImageRecord,
    InstanceRecord,
    ScoreTable,
)

# The paper's tables (docs/metrics.md): accuracies, IoUs, EA and depth in percent, SIM as a fraction.
PUBLISHED: dict[str, dict[str, float]] = {
    "3doi": {
        "movable": 85.3,
        "box": 69.9,
        "mask": 77.1,
        "rigid": 90.1,
        "articulation": 89.4,
        "axis": 80.3,
        "action": 89.7,
        "affordance": 0.167,
        "depth_1.25": 96.7,
        "depth_1.25^2": 99.3,
    },
    "whirl": {
        "movable": 91.1,
        "box": 68.7,
        "mask": 70.2,
        "rigid": 95.6,
        "articulation": 80.0,
        "axis": 68.5,
        "action": 84.4,
        "affordance": 0.148,
    },
}

# column -> (heading, factor from our value to the paper's unit, decimals)
DISPLAY: dict[str, tuple[str, float, int]] = {
    "movable": ("Movable (accuracy %)", 100, 1),
    "box": ("Localization: Box (mean IoU %)", 100, 1),
    "mask": ("Localization: Mask (mean IoU %)", 100, 1),
    "rigid": ("Rigidity (accuracy %)", 100, 1),
    "articulation": ("Articulation: Cat. (accuracy %)", 100, 1),
    "axis": ("Articulation: Axis (mean EA %)", 100, 1),
    "action": ("Action (accuracy %)", 100, 1),
    "affordance": ("Affordance (mean SIM)", 1, 3),
    "affordance_kl": ("Affordance KL (extra, lower is better)", 1, 3),
    "depth_1.25": ("Depth: within 1.25 (% of pixels)", 100, 1),
    "depth_1.25^2": ("Depth: within 1.25^2 (% of pixels)", 100, 1),
    "depth_1.25^3": ("Depth: within 1.25^3 (% of pixels)", 100, 1),
}

REPORT = "report.md"
RESULTS = "results.json"


def published_numbers(dataset: str) -> dict[str, float] | None:
    """The paper's numbers for a dataset name (3doi_v1 -> 3DOI test split, whirl -> WHIRL), if any."""
    for prefix, numbers in PUBLISHED.items():
        if dataset.lower().startswith(prefix):
            return numbers
    return None


@dataclass(frozen=True)
class LatencySummary:
    """Per-frame answer latency of a replay (seconds) and the frames that got no answer."""

    frames: int
    misses: int
    p50_s: float | None
    p95_s: float | None
    max_s: float | None

    @classmethod
    def from_samples(cls, latencies_s: Sequence[float], misses: int) -> LatencySummary:
        """`latencies_s`: one per answered frame; `misses`: frames that timed out unanswered."""
        if misses < 0:
            raise ValueError(f"misses: expected >= 0, got {misses}")
        arr = np.asarray(latencies_s, dtype=np.float64)
        if arr.size and (not np.isfinite(arr).all() or (arr < 0).any()):
            raise ValueError("latencies: expected finite, non-negative seconds")
        if arr.size == 0:
            return cls(misses, misses, None, None, None)
        p50, p95 = np.percentile(arr, [50, 95])
        return cls(int(arr.size) + misses, misses, float(p50), float(p95), float(arr.max()))

    def to_json(self) -> dict:
        return {
            "frames": self.frames,
            "misses": self.misses,
            "p50_s": self.p50_s,
            "p95_s": self.p95_s,
            "max_s": self.max_s,
        }


@dataclass(frozen=True)
class ReportFiles:
    directory: Path
    files: tuple[Path, ...]  # everything written, report.md last
    complete: bool
    problems: tuple[str, ...]


def _fmt(value: float | None, column: str) -> str:
    if value is None:
        return "n/a"
    _, factor, digits = DISPLAY[column]
    return f"{value * factor:.{digits}f}"


def _paper(numbers: Mapping[str, float] | None, column: str) -> str:
    if numbers is None or column not in numbers:
        return "n/a"
    return f"{numbers[column]:.{DISPLAY[column][2]}f}"


def _markdown(
    table: ScoreTable,
    dataset: str,
    split: str,
    command: str,
    versions: Mapping[str, str],
    latency: LatencySummary | None,
    problems: Sequence[str],
    pictures: Sequence[str],
) -> str:
    paper = published_numbers(dataset)
    complete = not problems
    lines = [f"# 3DOI evaluation: {dataset} / {split}" + ("" if complete else " (INCOMPLETE)"), ""]
    if not complete:
        lines += ["> **INCOMPLETE REPORT: these numbers do not cover the whole split.**", ">"]
        lines += [f"> - {p}" for p in problems]
        lines.append("")
    rigid_rule = (
        "instances with a rigid label"
        if table.protocol == "correct"
        else "instances with a movable label; no rigid label counts as wrong (the authors' code)"
    )
    lines += [
        f"{table.images} images, {table.instances} instances. "
        f"Protocol: `{table.protocol}` (Rigidity over {rigid_rule}).",
        "Instance columns are averaged over instances with ground truth for them, "
        "depth over images with metric ground truth.",
        "",
        "| column | ours | paper | count |",
        "| --- | ---: | ---: | ---: |",
    ]
    for column in COLUMNS:
        score = table.columns[column]
        lines.append(f"| {DISPLAY[column][0]} | {_fmt(score.mean, column)} | {_paper(paper, column)} | {score.count} |")
    if paper is None:
        lines += ["", f"The paper publishes no numbers for a dataset named `{dataset}`."]
    lines += [
        "",
        "## Per source",
        "",
        "| column | " + " | ".join(table.by_source) + " |",
        "| --- |" + " ---: |" * len(table.by_source),
    ]
    for column in COLUMNS:
        cells = [f"{_fmt(c[column].mean, column)} ({c[column].count})" for c in table.by_source.values()]
        lines.append(f"| {DISPLAY[column][0]} | " + " | ".join(cells) + " |")
    lines += ["", "## Confusion matrices (rows: ground truth, columns: prediction; instances with a label)", ""]
    for head, matrix in table.confusion.items():
        lines += [
            f"**{head}**",
            "",
            "| gt \\ pred | " + " | ".join(matrix.classes) + " |",
            "| --- |" + " ---: |" * len(matrix.classes),
        ]
        lines += [
            f"| {name} | " + " | ".join(str(int(v)) for v in row) + " |"
            for name, row in zip(matrix.classes, matrix.counts)
        ]
        lines.append("")
    lines += ["## Latency", ""]
    if latency is None:
        lines.append("Not measured (scored without a replay).")
    else:

        def ms(v: float | None) -> str:
            return "n/a" if v is None else f"{v * 1000:.1f} ms"

        lines += [
            "| frames | answered | misses | p50 | p95 | max |",
            "| ---: | ---: | ---: | ---: | ---: | ---: |",
            f"| {latency.frames} | {latency.frames - latency.misses} | {latency.misses} "
            f"| {ms(latency.p50_s)} | {ms(latency.p95_s)} | {ms(latency.max_s)} |",
        ]
    lines += ["", "## Files", ""] + [f"- `{p}`" for p in pictures]
    lines += ["", "## Provenance", "", "```", command, "```", ""]
    lines += [f"- {k}: {v}" for k, v in versions.items()]
    return "\n".join(lines) + "\n"


def per_instance_csv(instances: Sequence[InstanceRecord], protocol: str) -> str:
    def name(head: str, index: int | None) -> str | None:
        return None if index is None else HEADS[head][index]

    header = (
        ["image", "source", "index"]
        + [f"{h}_{side}" for h in HEADS for side in ("gt", "pred")]
        + list(INSTANCE_COLUMNS)
    )
    rows = [
        [r.image, r.source, r.index]
        + [v for h in HEADS for v in (name(h, r.gt[h]), name(h, r.pred[h]))]
        + [r.value(c, protocol) for c in INSTANCE_COLUMNS]
        for r in instances
    ]
    return csv_text(header, rows)


def per_image_csv(images: Sequence[ImageRecord]) -> str:
    header = ["image", "source", "instances", "depth_pixels", "depth_scale", "depth_shift"] + list(DEPTH_COLUMNS)
    rows = [
        [r.image, r.source, r.instances]
        + ([None] * 3 if r.depth is None else [r.depth.pixels, r.depth.scale, r.depth.shift])
        + [r.value(c) for c in DEPTH_COLUMNS]
        for r in images
    ]
    return csv_text(header, rows)


def confusion_figure(matrix: ConfusionMatrix) -> Figure:
    fig = Figure(figsize=(4, 3.6), layout="constrained")
    ax = fig.add_subplot()
    ax.imshow(matrix.counts, cmap="Blues")
    k = len(matrix.classes)
    ax.set_xticks(range(k), matrix.classes, rotation=30, ha="right")
    ax.set_yticks(range(k), matrix.classes)
    ax.set_xlabel("prediction")
    ax.set_ylabel("ground truth")
    accuracy = matrix.accuracy
    ax.set_title(f"{matrix.head}" + ("" if accuracy is None else f" (accuracy {accuracy * 100:.1f}%)"))
    peak = max(int(matrix.counts.max()), 1)
    for i in range(k):
        for j in range(k):
            value = int(matrix.counts[i, j])
            ax.text(j, i, str(value), ha="center", va="center", color="white" if value > peak / 2 else "black")
    return fig


def columns_figure(
    table: ScoreTable, instances: Sequence[InstanceRecord], images: Sequence[ImageRecord], dataset: str
) -> Figure:
    """Bars of ours vs the paper (percent columns), then the distribution of per-instance values."""
    paper = published_numbers(dataset) or {}
    fig = Figure(figsize=(13, 7), layout="constrained")
    axes = fig.subplots(2, 3)
    bars = [c for c in COLUMNS if DISPLAY[c][1] == 100]
    ours = [np.nan if table.columns[c].mean is None else table.columns[c].mean * 100 for c in bars]
    theirs = [paper.get(c, np.nan) for c in bars]
    x = np.arange(len(bars))
    ax = axes[0, 0]
    ax.bar(x - 0.2, ours, 0.4, label="ours")
    ax.bar(x + 0.2, theirs, 0.4, label="paper")
    ax.set_xticks(x, [c.replace("depth_", "d<") for c in bars], rotation=45, ha="right")
    ax.set_ylim(0, 100)
    ax.set_title("column means (%)")
    ax.legend()
    panels = [("box", "box IoU"), ("mask", "mask IoU"), ("axis", "axis EA"), ("affordance", "affordance SIM")]
    for ax, (column, title) in zip(axes.flat[1:], panels):
        values = [v for r in instances if (v := r.value(column)) is not None]
        ax.hist(values, bins=20, range=(0, 1))
        ax.set_title(f"{title} per instance (n={len(values)})")
    ax = axes[1, 2]
    depth = [r.value("depth_1.25") for r in images if r.depth is not None]
    ax.hist(depth, bins=20, range=(0, 1))
    ax.set_title(f"depth within 1.25 per image (n={len(depth)})")
    return fig


GT_COLOR = (60, 200, 60)  # BGR
PRED_COLOR = (40, 40, 230)


def _point_px(point: Sequence[float], size: tuple[int, int]) -> tuple[int, int]:
    """Normalised (x, y) -> pixel of a (height, width) cell."""
    return int(round(float(point[0]) * size[1])), int(round(float(point[1]) * size[0]))


def _segment_px(segment: np.ndarray, size: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    return _point_px(segment[:2], size), _point_px(segment[2:], size)


def draw_gallery_item(item: GalleryItem) -> np.ndarray:
    """BGR cell: ground truth in green (mask outline, box; axis / affordance point in their columns),
    prediction in red, the query as a white cross."""
    canvas = cv2.cvtColor(item.rgb, cv2.COLOR_RGB2BGR).astype(np.float32)
    canvas[item.pred_mask] = 0.5 * canvas[item.pred_mask] + 0.5 * np.array(PRED_COLOR, dtype=np.float32)
    cell = np.clip(canvas, 0, 255).astype(np.uint8)
    size = cell.shape[:2]
    contours, _ = cv2.findContours(item.gt_mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(cell, contours, -1, GT_COLOR, 1)
    if item.gt_box is not None:
        cv2.rectangle(cell, *_segment_px(item.gt_box, size), GT_COLOR, 1)
    cv2.rectangle(cell, *_segment_px(item.pred_box, size), PRED_COLOR, 1)
    if item.column == "axis":
        if item.gt_axis is not None:
            cv2.line(cell, *_segment_px(item.gt_axis, size), GT_COLOR, 2, cv2.LINE_AA)
        cv2.line(cell, *_segment_px(item.pred_axis, size), PRED_COLOR, 2, cv2.LINE_AA)
    if item.column.startswith("affordance"):
        for point, color in ((item.gt_affordance, GT_COLOR), (item.pred_affordance, PRED_COLOR)):
            if point is not None:
                cv2.circle(cell, _point_px(point, size), 5, color, 2, cv2.LINE_AA)
    cv2.drawMarker(cell, _point_px(item.keypoint, size), (255, 255, 255), cv2.MARKER_CROSS, 12, 2)
    caption = f"{item.record.image[:30]} #{item.record.index}  {item.value:.3f}"
    cv2.rectangle(cell, (0, size[0] - 14), (size[1], size[0]), (0, 0, 0), -1)
    cv2.putText(cell, caption, (2, size[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.32, (255, 255, 255), 1, cv2.LINE_AA)
    return cell


def contact_sheet(gallery: Mapping[str, Sequence[GalleryItem]]) -> np.ndarray:
    """One row per column (its label on the left), its worst instances left to right."""
    rows = [(column, items) for column, items in gallery.items() if items]
    if not rows:
        raise ValueError("contact sheet: no gallery items")
    cell_h, cell_w = rows[0][1][0].rgb.shape[:2]
    per_row = max(len(items) for _, items in rows)
    label_w, pad = 120, 4
    sheet = np.full((len(rows) * (cell_h + pad) + pad, label_w + per_row * (cell_w + pad) + pad, 3), 40, dtype=np.uint8)
    for r, (column, items) in enumerate(rows):
        top = pad + r * (cell_h + pad)
        cv2.putText(
            sheet, column, (6, top + cell_h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
        for c, item in enumerate(items):
            left = label_w + pad + c * (cell_w + pad)
            sheet[top : top + cell_h, left : left + cell_w] = draw_gallery_item(item)
    return sheet


def _command_text(command: str | Sequence[str]) -> str:
    return command if isinstance(command, str) else shlex.join(command)


def write_report(
    out_dir: str | os.PathLike,
    table: ScoreTable,
    instances: Sequence[InstanceRecord],
    images: Sequence[ImageRecord],
    *,
    dataset: str,
    split: str,
    command: str | Sequence[str],
    versions: Mapping[str, str],
    latency: LatencySummary | None = None,
    gallery: Mapping[str, Sequence[GalleryItem]] | None = None,
    problems: Sequence[str] = (),
) -> ReportFiles:
    """Write the report files into `out_dir`; incomplete when `problems` are given or frames were missed.

    `problems`: one line each for anything that makes the numbers partial (a truncated bag, a
    frame that could not be scored, ...); missed frames in `latency` are added automatically.
    """
    out = Path(out_dir)
    problems = list(problems)
    if latency is not None and latency.misses:
        problems.append(f"{latency.misses} of {latency.frames} frames got no answer from the node")
    command_text = _command_text(command)
    stub = {"complete": False, "problems": ["the report is being written (or its writing was interrupted)"]}
    write_text_atomic(out / RESULTS, json.dumps(stub, indent=2) + "\n")
    write_text_atomic(
        out / REPORT,
        "# 3DOI evaluation (INCOMPLETE)\n\n> **The report is being written, or its writing was interrupted.**\n",
    )

    written: list[Path] = []
    for head, matrix in table.confusion.items():
        dest = out / f"confusion_{head}.png"
        save_figure(confusion_figure(matrix), dest)
        written.append(dest)
    dest = out / "columns.png"
    save_figure(columns_figure(table, instances, images, dataset), dest)
    written.append(dest)
    dest = out / "contact_sheet.png"
    if gallery and any(gallery.values()):
        write_image_file(dest, contact_sheet(gallery))
        written.append(dest)
    else:
        dest.unlink(missing_ok=True)  # an earlier run's sheet would not belong to this report
    for name, text in (
        ("per_instance.csv", per_instance_csv(instances, table.protocol)),
        ("per_image.csv", per_image_csv(images)),
    ):
        write_text_atomic(out / name, text)
        written.append(out / name)

    paper = published_numbers(dataset)
    results = {
        "complete": not problems,
        "problems": problems,
        "dataset": dataset,
        "split": split,
        **table.to_json(),
        "published": paper,
        "latency": None if latency is None else latency.to_json(),
        "command": command_text,
        "versions": dict(versions),
        "files": [p.name for p in written] + [RESULTS, REPORT],
    }
    write_text_atomic(out / RESULTS, json.dumps(results, indent=2) + "\n")
    written.append(out / RESULTS)
    names = [p.name for p in written]
    write_text_atomic(out / REPORT, _markdown(table, dataset, split, command_text, versions, latency, problems, names))
    written.append(out / REPORT)
    return ReportFiles(out, tuple(written), not problems, tuple(problems))
