"""The picture a person looks at first: masks, boxes, axes, affordance heat and labels on the image.

The overlay keeps the input image's size, so a click on it (rqt_image_view) is a click on the image.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from ..inference.postprocess import resize_maps
from ..inference.results import QueryResult

MAX_LABELS = 255  # a mono8 label image: 0 is background, 1..255 the queries

# Distinct BGR colours, one per query (cycled beyond ten).
PALETTE = (
    (40, 40, 230),
    (60, 200, 60),
    (230, 120, 30),
    (0, 200, 230),
    (200, 60, 200),
    (230, 230, 40),
    (120, 60, 230),
    (30, 140, 255),
    (150, 220, 150),
    (180, 120, 90),
)


def query_color(index: int) -> tuple[int, int, int]:
    return PALETTE[index % len(PALETTE)]


def describe(result: QueryResult) -> str:
    """One line per query: the four answers with the probability of each."""
    parts = []
    for head in (result.movable, result.rigid, result.articulation, result.action):
        parts.append(f"{head.label} {head.probs[head.label]:.2f}")
    return ", ".join(parts)


def affordance_at_input(results: Sequence[QueryResult], size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32: the per-pixel maximum of the queries' affordance probabilities, resized
    (bilinear) from the 192x256 model-frame maps to the image."""
    if not results:
        return np.zeros(size, dtype=np.float32)
    return resize_maps(np.stack([r.affordance for r in results]), size).max(axis=0)


def label_image(results: Sequence[QueryResult]) -> np.ndarray:
    """(H, W) uint8: 0 background, k = query k (1-based); where masks overlap, the query with the
    larger mask logit wins."""
    if len(results) > MAX_LABELS:
        raise ValueError(f"queries: at most {MAX_LABELS} fit a mono8 label image, got {len(results)}")
    if not results:
        raise ValueError("queries: a label image needs at least one query")
    # OpenCV's compare, max and masked copy keep this to a few passes over the image, with no
    # (N, H, W) stack; a tie keeps the earlier query, as an argmax would
    best = np.array(results[0].mask_logits, dtype=np.float32)
    labels = np.ones(best.shape, dtype=np.uint8)
    for k, r in enumerate(results[1:], start=2):
        logits = np.asarray(r.mask_logits, dtype=np.float32)
        labels = cv2.copyTo(np.full_like(labels, k), cv2.compare(logits, best, cv2.CMP_GT), labels)
        cv2.max(best, logits, dst=best)
    labels = cv2.copyTo(np.zeros_like(labels), cv2.compare(best, 0.0, cv2.CMP_LE), labels)
    return labels


def heat_overlay(rgb: np.ndarray, heat: np.ndarray) -> np.ndarray:
    """BGR uint8 image: the photo blended with a jet colouring of `heat` (0..1), more where hotter."""
    canvas = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    heat = np.clip(heat, 0, 1)
    colored = cv2.applyColorMap((heat * 255).astype(np.uint8), cv2.COLORMAP_JET)
    alpha = (0.6 * heat).astype(np.float32)
    return cv2.blendLinear(colored, canvas, alpha, 1 - alpha)


def draw_overlay(
    rgb: np.ndarray,
    results: Sequence[QueryResult],
    legend: bool = True,
    heat: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    heated: np.ndarray | None = None,
) -> np.ndarray:
    """BGR uint8 image of the input's size with every query's answer drawn on it.

    `heat` (affordance at input resolution), `labels` (`label_image`) and `heated` (`heat_overlay`
    of the photo, left unchanged) if the caller has them.
    """
    height, width = rgb.shape[:2]
    thickness = max(1, round(min(height, width) / 300))
    if heated is not None:
        out = heated.copy()
    else:
        out = heat_overlay(rgb, affordance_at_input(results, (height, width)) if heat is None else heat)
    if results:
        labels = label_image(results) if labels is None else labels
        colors = np.zeros((256, 1, 3), dtype=np.uint8)
        for i in range(len(results)):
            colors[i + 1, 0] = query_color(i)
        tint = cv2.applyColorMap(labels, colors)
        out = cv2.copyTo(cv2.addWeighted(out, 0.55, tint, 0.45, 0), labels, out)  # where any query's mask is
    for i, r in enumerate(results):
        color = query_color(i)
        x0, y0, x1, y1 = (int(round(v)) for v in r.box)
        cv2.rectangle(out, (x0, y0), (x1, y1), color, thickness)
        if r.articulation.label == "rotation":
            ax0, ay0, ax1, ay1 = (int(round(v)) for v in r.axis.segment)
            cv2.line(out, (ax0, ay0), (ax1, ay1), (255, 255, 255), thickness + 2, cv2.LINE_AA)
            cv2.line(out, (ax0, ay0), (ax1, ay1), color, thickness, cv2.LINE_AA)
        px, py = (int(round(v)) for v in r.point)
        cv2.drawMarker(out, (px, py), (255, 255, 255), cv2.MARKER_CROSS, 6 * thickness + 8, thickness + 2)
        cv2.drawMarker(out, (px, py), color, cv2.MARKER_CROSS, 6 * thickness + 6, thickness)
        gx, gy = (int(round(v)) for v in r.affordance_peak)
        cv2.circle(out, (gx, gy), 3 * thickness + 2, color, thickness, cv2.LINE_AA)
        cv2.putText(
            out,
            str(i + 1),
            (px + 4 * thickness, py - 4 * thickness),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4 * thickness + 0.2,
            color,
            thickness,
            cv2.LINE_AA,
        )
    if legend and results:
        _draw_legend(out, results, thickness)
    return out


def _draw_legend(out: np.ndarray, results: Sequence[QueryResult], thickness: int) -> None:
    """Labels in a translucent box at the top left, inside the image."""
    scale = 0.35 * thickness + 0.15
    lines = [f"{i + 1}: {describe(r)}" for i, r in enumerate(results)]
    sizes = [cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0] for line in lines]
    line_h = max(h for _, h in sizes) + 6 * thickness
    box_w = min(out.shape[1], max(w for w, _ in sizes) + 12)
    box_h = min(out.shape[0], line_h * len(lines) + 8)
    region = out[:box_h, :box_w]
    region[:] = (region.astype(np.float32) * 0.35).astype(np.uint8)
    for i, line in enumerate(lines):
        y = 4 + line_h * (i + 1) - 3 * thickness
        cv2.putText(out, line, (6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, query_color(i), 1, cv2.LINE_AA)
