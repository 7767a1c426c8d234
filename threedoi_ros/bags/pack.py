"""Packing images into an input bag: an annotated split in the authors' layout (`threedoi bag pack`)
or a folder of the user's own images with the same query points on each (`threedoi bag pack-images`).

Frame i is stamped START + i * interval, and its messages are logged a nanosecond apart in the order
camera_info, image, depth ground truth, ground truth, query points: a player that sends them in
log-time order gives the node its camera and image before the question about it. The same input
gives the same bag, byte for byte.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from threedoi_ros.dataset import DatasetError, DatasetImage, DatasetSplit, ImageAnnotation, read_image
from threedoi_ros.geometry import Intrinsics

from . import content, topics
from .bagfile import BagError, BagWriter, bag_qos, create_bag

START_NS = 1_700_000_000 * 1_000_000_000  # a fixed first stamp, so that packing is deterministic
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
SIGNATURES = {b"\xff\xd8\xff": "jpeg", b"\x89PNG\r\n\x1a\n": "png"}


@dataclass(frozen=True)
class Frame:
    """Everything written for one image."""

    name: str
    rgb: np.ndarray  # HxWx3 uint8, original size
    encoded: tuple[bytes, str] | None  # the file's bytes and their format, for CompressedImage
    intrinsics: Intrinsics
    camera: str  # content.CAMERA_SOURCES
    points: tuple[tuple[float, float], ...]  # query pixels
    annotation: ImageAnnotation | None  # None: no ground truth
    depth_m: np.ndarray | None  # metric depth ground truth, negative where invalid


@dataclass(frozen=True)
class PackResult:
    path: Path
    frames: int
    skipped: tuple[str, ...]  # "image: reason" for each image left out
    counts: dict[str, int]  # messages per topic


class PackRefused(BagError):
    """Bad images found without --skip-bad: nothing was written. `problems` lists every one found."""

    def __init__(self, message: str, problems: Sequence[str]) -> None:
        super().__init__(message)
        self.problems = tuple(problems)


def _encoded(path: Path, name: str) -> tuple[bytes, str]:
    data = path.read_bytes()
    for signature, fmt in SIGNATURES.items():
        if data.startswith(signature):
            return data, fmt
    raise DatasetError(
        name, "the compressed option keeps the file's own bytes, which must be JPEG or PNG; this file is neither"
    )


def dataset_frame(image: DatasetImage, compressed: bool) -> Frame:
    """A split's image with its annotation, depth and the field of view Omnidata records for it."""
    rgb = image.read_rgb()
    height, width = rgb.shape[:2]
    depth = image.read_depth()
    if depth is not None and depth.fov_rad is not None:
        intrinsics, camera = Intrinsics.default(width, height, hfov_rad=depth.fov_rad), "point_info"
    else:
        intrinsics, camera = Intrinsics.default(width, height), "default"
    return Frame(
        name=image.name,
        rgb=rgb,
        encoded=_encoded(image.path, image.name) if compressed else None,
        intrinsics=intrinsics,
        camera=camera,
        points=tuple(inst.query_pixel((height, width)) for inst in image.annotation.instances),
        annotation=image.annotation,
        depth_m=None if depth is None else depth.metres,
    )


def folder_frame(
    path: Path, points: Sequence[tuple[float, float]], intrinsics: Intrinsics | None, compressed: bool
) -> Frame:
    """A user's image: the given pixels, the given calibration (or the default), no ground truth."""
    rgb = read_image(path, path.name)
    height, width = rgb.shape[:2]
    outside = [p for p in points if not (0 <= p[0] < width and 0 <= p[1] < height)]
    if outside:
        raise DatasetError(
            path.name, f"query point {outside[0][0]:g},{outside[0][1]:g} lies outside the {width}x{height} image"
        )
    if intrinsics is not None and intrinsics.size != (height, width):
        raise DatasetError(
            path.name,
            f"the camera calibration is for {intrinsics.width}x{intrinsics.height} images, this one is "
            f"{width}x{height}",
        )
    return Frame(
        name=path.name,
        rgb=rgb,
        encoded=_encoded(path, path.name) if compressed else None,
        intrinsics=intrinsics or Intrinsics.default(width, height),
        camera="default" if intrinsics is None else "calibration",
        points=tuple((float(x), float(y)) for x, y in points),
        annotation=None,
        depth_m=None,
    )


def _add_topics(bag: BagWriter, compressed: bool, ground_truth: bool, depth: bool) -> None:
    names = [topics.CAMERA_INFO, topics.COMPRESSED_IMAGE if compressed else topics.IMAGE, topics.QUERY_POINTS]
    if ground_truth:
        names.append(topics.GROUND_TRUTH)
    if depth:
        names.append(topics.DEPTH_GROUND_TRUTH)
    for name in names:
        bag.add_topic(name, topics.TYPES[name], [bag_qos(topics.PLAYBACK_QOS)])
    bag.add_topic(topics.DESCRIPTION, topics.TYPES[topics.DESCRIPTION], [bag_qos(topics.DESCRIPTION_QOS)])


def _write_frame(bag: BagWriter, frame: Frame, index: int, stamp_ns: int, dataset: str, split: str) -> None:
    hdr = content.header(stamp_ns)
    bag.write(topics.CAMERA_INFO, stamp_ns, content.camera_info(frame.intrinsics, hdr))
    if frame.encoded is not None:
        bag.write(topics.COMPRESSED_IMAGE, stamp_ns + 1, content.compressed_image(*frame.encoded, hdr))
    else:
        bag.write(topics.IMAGE, stamp_ns + 1, content.rgb_image(frame.rgb, hdr))
    if frame.depth_m is not None:
        bag.write(topics.DEPTH_GROUND_TRUTH, stamp_ns + 2, content.depth_image(frame.depth_m, hdr))
    if frame.annotation is not None:
        height, width = frame.rgb.shape[:2]
        stamp = divmod(stamp_ns, 1_000_000_000)
        truth = content.FrameTruth(
            index,
            stamp,
            dataset,
            split,
            width,
            height,
            frame.annotation,
            frame.points,
            frame.camera,
            frame.depth_m is not None,
        )
        bag.write(topics.GROUND_TRUTH, stamp_ns + 3, content.string(truth.to_json()))
    bag.write(topics.QUERY_POINTS, stamp_ns + 4, content.query_points(frame.points, hdr))


def write_bag(
    out: str | os.PathLike,
    frames: Iterable[Callable[[], Frame]],
    *,
    dataset: str | None,
    split: str | None,
    compressed: bool,
    ground_truth: bool,
    depth: bool,
    skip_bad: bool,
    interval_s: float,
    skipped: Sequence[str] = (),
    replace: bool = False,
) -> PackResult:
    """Write one frame per callable (each reads its image when called, so memory stays flat).

    A callable raising DatasetError is skipped with `skip_bad`, else nothing is written.
    `skipped` are entries already left out before (annotation errors found while loading);
    `replace` lets the bag replace an older bag at `out` (never anything else).
    """
    if not interval_s > 0:
        raise ValueError(f"interval: expected a positive number of seconds, got {interval_s}")
    interval_ns = int(round(interval_s * 1e9))
    left_out = list(skipped)
    with create_bag(out, replace=replace) as bag:
        _add_topics(bag, compressed, ground_truth, depth)
        index = 0
        for make in frames:
            try:
                frame = make()
            except DatasetError as exc:
                if not skip_bad:
                    raise PackRefused(
                        f"{exc}; nothing written (--skip-bad leaves bad images out)", [str(exc)]
                    ) from None
                left_out.append(str(exc))
                continue
            _write_frame(bag, frame, index, START_NS + index * interval_ns, dataset or "", split or "")
            index += 1
        if index == 0:
            raise BagError(f"{out}: no image could be packed" + (f" ({len(left_out)} left out)" if left_out else ""))
        description = content.BagDescription(dataset, split, index, tuple(left_out), ground_truth)
        bag.write(topics.DESCRIPTION, START_NS + index * interval_ns, content.string(description.to_json()))
        counts = dict(bag.counts)
    return PackResult(Path(out), index, tuple(left_out), counts)


def pack_split(
    split: DatasetSplit,
    out: str | os.PathLike,
    *,
    compressed: bool = False,
    skip_bad: bool = False,
    interval_s: float = 1.0,
    replace: bool = False,
) -> PackResult:
    """An annotated split (load_split(..., skip_bad=True)) as an input bag with ground truth.

    Entries the loader found bad refuse the whole split unless `skip_bad`.
    """
    problems = [str(e) for e in split.bad]
    if problems and not skip_bad:
        raise PackRefused(
            f"{len(problems)} bad entr{'y' if len(problems) == 1 else 'ies'} in {split.dataset}/{split.split} "
            f"(first: {problems[0]}); "
            "nothing written (--skip-bad leaves them out)",
            problems,
        )
    depth = any(image.depth_files is not None for image in split.images)
    return write_bag(
        out,
        (lambda image=image: dataset_frame(image, compressed) for image in split.images),
        dataset=split.dataset,
        split=split.split,
        compressed=compressed,
        ground_truth=True,
        depth=depth,
        skip_bad=skip_bad,
        interval_s=interval_s,
        skipped=problems,
        replace=replace,
    )


def folder_images(folder: str | os.PathLike) -> list[Path]:
    """The image files of a folder (by extension), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    images = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not images:
        raise ValueError(f"{folder}: no image files ({', '.join(IMAGE_EXTENSIONS)})")
    return images


def pack_images(
    folder: str | os.PathLike,
    points: Sequence[tuple[float, float]],
    out: str | os.PathLike,
    *,
    intrinsics: Intrinsics | None = None,
    compressed: bool = False,
    skip_bad: bool = False,
    interval_s: float = 1.0,
) -> PackResult:
    """Every image of `folder` with the query `points` (pixels) on each; no ground truth."""
    if not points:
        raise ValueError("points: give at least one query point")
    return write_bag(
        out,
        (lambda path=path: folder_frame(path, points, intrinsics, compressed) for path in folder_images(folder)),
        dataset=None,
        split=None,
        compressed=compressed,
        ground_truth=False,
        depth=False,
        skip_bad=skip_bad,
        interval_s=interval_s,
    )
