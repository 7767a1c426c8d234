"""A tiny training set in the authors' layout (docs/dataset.md), for the training tests.

Two train images and one val image, small random photos: a Taskonomy view with metric depth whose
top-left pixel is valid, an Internet frame without depth. Between them every selection rule of the
losses has something to select and something to leave out: a full door, a fixture (movable only),
an axis with x1 = 0 (not trained), a drawer without affordance, a mask of at most 10 pixels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_dataset import FIXTURE, door

from threedoi_ros.dataset import DepthGroundTruth, SplitImage, write_split

DATASET = "3doi_v1"
DEPTH_IMAGE = "taskonomy_scene_point_1_view_2_domain_rgb.png"
SIZE = (48, 64)  # (height, width) of the photos; the sample resizes them to 768 x 1024


DRAWER = door(
    keypoint=[0.7, 0.3],
    movable="two_hands",
    rigid="no",
    kinematic="translation",
    pull_or_push="push",
    affordance=[-1, -1],
    axis=[-1, -1, -1, -1],
    bbox=[0.6, 0.1, 0.9, 0.45],
    mask=[[0.6, 0.1], [0.9, 0.1], [0.9, 0.45], [0.6, 0.45]],
)
LEFT_AXIS = door(
    keypoint=[0.15, 0.6],
    axis=[0.0, 0.4, 0.1, 0.9],
    bbox=[0.0, 0.4, 0.2, 0.9],
    mask=[[0.0, 0.4], [0.2, 0.4], [0.2, 0.9], [0.0, 0.9]],
    pull_or_push="free movement",
)
SPECK = door(
    keypoint=[0.55, 0.75],
    kinematic="freeform",
    axis=[-1, -1, -1, -1],
    affordance=[0.99, 0.01],
    mask=[[0.55, 0.75], [0.552, 0.75], [0.552, 0.752]],
)

ENTRIES = {
    "train": [
        (DEPTH_IMAGE, [door(), FIXTURE, DRAWER]),
        ("AR_tiny_0.jpg", [LEFT_AXIS, SPECK, door(keypoint=[0.35, 0.45], rigid="n/a")]),
    ],
    "val": [("AR_tiny_1.png", [door(), DRAWER])],
}


def room_depth(size: tuple[int, int] = SIZE) -> DepthGroundTruth:
    """Metres that vary smoothly on the top-left eighth of each side, invalid elsewhere.

    A small valid region keeps the predicted values there far enough apart that float rounding
    between two implementations cannot change which pixel is their median (the shift-and-scale
    alignment's gradient all flows through that one pixel).
    """
    height, width = size
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    metres = 1.5 + 0.02 * xs + 0.05 * ys + 0.3 * np.sin(xs / 2.0)
    metres[height // 8 :] = -1.0
    metres[:, width // 8 :] = -1.0
    return DepthGroundTruth(metres.astype(np.float32), 1.0)


# The smallest run: one image, one query in each split (the command's end-to-end tests).
ONE_DOOR = {"train": [("AR_door_0.jpg", [door()])], "val": [("AR_door_1.jpg", [door(keypoint=[0.42, 0.55])])]}


def write_tiny_dataset(root: Path, seed: int = 0, entries: dict = ENTRIES) -> Path:
    """Write the splits of `entries` (split -> [(image name, instances)]) under `root`; returns `root`."""
    rng = np.random.default_rng(seed)
    for split, images in entries.items():
        items = [
            SplitImage(
                {"img_name": name, "instances": instances},
                rng.integers(0, 256, size=(*SIZE, 3), dtype=np.uint8),
                room_depth() if name.startswith("taskonomy_") else None,
            )
            for name, instances in images
        ]
        write_split(root, DATASET, split, items)
    return root
