"""The affordance heatmap: where on the part to interact (grasp, push)."""

from __future__ import annotations

import numpy as np


def peak_cell(prob: np.ndarray) -> tuple[int, int]:
    """(column, row) of the most likely cell of a (h, w) probability map (first one on ties)."""
    row, col = np.unravel_index(int(np.argmax(prob)), prob.shape)
    return int(col), int(row)


def cell_to_pixel(cell: tuple[int, int], map_size: tuple[int, int], image_size: tuple[int, int]) -> tuple[float, float]:
    """Centre of a map cell in pixel coordinates (x, y) of an image of (height, width).

    Pixel coordinates are indices (the centre of pixel 0 is 0.0), like the query points.
    """
    (col, row), (map_h, map_w), (height, width) = cell, map_size, image_size
    return (col + 0.5) * width / map_w - 0.5, (row + 0.5) * height / map_h - 0.5
