"""The small shipped dataset: hand-made annotations of the test photos (test/data/annotations.json),
written out in the authors' layout so that tests and `threedoi bag demo` run the whole loop.

The Taskonomy photos get SYNTHETIC metric depth from a box-shaped room, so that the depth column
is exercised; it says nothing about the model.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..io.images import read_rgb
from .layout import INVALID_DEPTH, DepthGroundTruth, SplitImage, write_split


def synthetic_room_depth(
    image_size: tuple[int, int],
    fov_rad: float,
    back_wall_m: float,
    floor_below_m: float,
    ceiling_above_m: float,
    side_walls_m: float,
    invalid_boxes: Sequence[Sequence[float]] = (),
) -> DepthGroundTruth:
    """Z-buffer depth (metres along the optical axis) of a pinhole camera in a box-shaped room.

    The camera looks at a back wall `back_wall_m` ahead; floor, ceiling and side walls are planes at
    the given distances; each pixel sees the nearest one. `invalid_boxes` (normalised x1, y1, x2,
    y2) are marked invalid, as Omnidata's mask_valid marks surfaces without a mesh.
    """
    height, width = image_size
    focal_px = (width / 2) / np.tan(fov_rad / 2)
    ray_x = (np.arange(width) + 0.5 - width / 2) / focal_px
    ray_y = (np.arange(height) + 0.5 - height / 2) / focal_px
    with np.errstate(divide="ignore"):
        vertical = np.where(ray_y > 0, floor_below_m / ray_y, ceiling_above_m / -ray_y)
        sideways = side_walls_m / np.abs(ray_x)
    depth = np.minimum(np.minimum(vertical[:, None], sideways[None, :]), back_wall_m)
    for x1, y1, x2, y2 in invalid_boxes:
        depth[int(y1 * height) : int(np.ceil(y2 * height)), int(x1 * width) : int(np.ceil(x2 * width))] = INVALID_DEPTH
    return DepthGroundTruth(depth.astype(np.float32), float(fov_rad))


def _photo_size(path: Path) -> tuple[int, int]:
    height, width = read_rgb(path).shape[:2]
    return height, width


def _depth_for(photo: Path, entry: Mapping) -> DepthGroundTruth | None:
    params = entry.get("synthetic_depth")
    if params is None:
        return None
    return synthetic_room_depth(_photo_size(photo), **params)


def write_demo_datasets(
    annotations: str | os.PathLike, photos: str | os.PathLike, root: str | os.PathLike
) -> tuple[tuple[str, str], ...]:
    """Write every (dataset, split) listed in `annotations` under `root`; returns them in file order.

    `photos` is the folder holding the photos the file names (test/data/images).
    """
    try:
        doc = json.loads(Path(annotations).read_text(encoding="utf-8"))
        datasets, images = doc["datasets"], doc["images"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"demo data: cannot read {annotations} ({exc})") from None
    written = []
    for dataset, splits in datasets.items():
        for split, members in splits.items():
            items = []
            for name, photo_name in members.items():
                if photo_name not in images:
                    raise ValueError(f"demo data: {dataset}/{split} names {photo_name!r}, which has no annotations")
                photo = Path(photos) / photo_name
                entry = images[photo_name]
                depth = _depth_for(photo, entry) if name.startswith("taskonomy_") else None
                items.append(SplitImage({"img_name": name, "instances": entry["instances"]}, photo, depth))
            write_split(root, dataset, split, items)
            written.append((dataset, split))
    return tuple(written)
