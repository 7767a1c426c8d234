"""The authors' dataset folder: reading and writing `<root>/<dataset>/data_<split>.pt`, the images
beside it, and Taskonomy metric depth in the Omnidata layout.

Paths follow the authors' loader (3DOI repository, monoarti/dataset.py):
  annotations  <root>/<dataset>/data_<split>.pt          torch.save of a list of plain dicts
  images       <root>/whirl_images/<img_name>             datasets whose name starts with "whirl"
               <root>/images/<img_name>                   every other dataset (3doi_v1, ...)
  depth        <depth_root>/depth_zbuffer/taskonomy/<scene>/point_<p>_view_<v>_domain_depth_zbuffer.png
               (16-bit PNG, 1/512 m), for images named taskonomy_<scene>_point_<p>_view_<v>_...
  valid mask   <depth_root>/mask_valid/taskonomy/<scene>/point_<p>_view_<v>_domain_depth_zbuffer.png
               (8-bit PNG; < 127 means invalid; the authors reuse the depth file's name)
  camera       <depth_root>/point_info/taskonomy/<scene>/point_<p>_view_<v>_domain_point_info.json
               ({"field_of_view_rads": ...})
with <depth_root> = <root>/omnidata_filtered by default (the authors' DEFAULT_DEPTH_ROOT).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..io.files import atomic_path, write_text_atomic
from ..io.images import ImageFileError, read_rgb, write_image_file
from ..io.torch_files import DataFileError, load_weights_only, plain
from .annotation import DatasetError, ImageAnnotation, image_source, parse_entry

SPLITS = ("train", "val", "test")
DEPTH_UNITS_PER_METRE = 512.0
VALID_THRESHOLD = 127  # mask_valid values below this are invalid
INVALID_DEPTH = -1.0


def image_folder(dataset: str) -> str:
    return "whirl_images" if dataset.startswith("whirl") else "images"


def annotation_path(root: str | os.PathLike, dataset: str, split: str) -> Path:
    return Path(root) / dataset / f"data_{split}.pt"


def _check_names(dataset: str, split: str) -> None:
    if not dataset or "/" in dataset or "\\" in dataset or dataset in (".", ".."):
        raise ValueError(f"dataset: expected a folder name, got {dataset!r}")
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")


@dataclass(frozen=True)
class DepthFiles:
    """The three Omnidata files of one Taskonomy view."""

    depth: Path
    mask: Path
    point_info: Path


def omnidata_files(depth_root: str | os.PathLike, image_name: str) -> DepthFiles | None:
    """Where a Taskonomy image's depth lives; None for a name that is not taskonomy_<scene>_point_<p>_view_<v>_..."""
    parts = image_name.split("_")
    if len(parts) < 6 or parts[0] != "taskonomy" or parts[2] != "point" or parts[4] != "view":
        return None
    try:
        point, view = int(parts[3]), int(parts[5])
    except ValueError:
        return None
    root, scene = Path(depth_root), parts[1]
    stem = f"point_{point}_view_{view}_domain"
    return DepthFiles(
        depth=root / "depth_zbuffer" / "taskonomy" / scene / f"{stem}_depth_zbuffer.png",
        mask=root / "mask_valid" / "taskonomy" / scene / f"{stem}_depth_zbuffer.png",
        point_info=root / "point_info" / "taskonomy" / scene / f"{stem}_point_info.json",
    )


@dataclass(frozen=True)
class DepthGroundTruth:
    """Metric depth of one image at its own resolution."""

    metres: np.ndarray  # (H, W) float32, INVALID_DEPTH (-1) where the valid mask says so
    fov_rad: float | None  # horizontal field of view, when point_info has it


def _read_png(path: Path, image: str, what: str) -> np.ndarray:
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise DatasetError(image, f"{what}: cannot read {path}")
    return data if data.ndim == 2 else data[..., 0]


def read_image(path: Path, image: str) -> np.ndarray:
    """HxWx3 uint8 RGB of a dataset image, or DatasetError naming the image."""
    try:
        return read_rgb(path)
    except ImageFileError as exc:
        raise DatasetError(image, exc.reason) from exc


def read_depth(files: DepthFiles, image: str) -> DepthGroundTruth:
    """Depth PNG / 512 in metres, -1 where mask_valid < 127; errors name the image."""
    depth = _read_png(files.depth, image, "depth").astype(np.float64) / DEPTH_UNITS_PER_METRE
    mask = _read_png(files.mask, image, "depth valid mask")
    if mask.shape != depth.shape:
        raise DatasetError(
            image, f"depth valid mask is {mask.shape[1]}x{mask.shape[0]}, depth is {depth.shape[1]}x{depth.shape[0]}"
        )
    depth[mask < VALID_THRESHOLD] = INVALID_DEPTH
    fov = None
    if files.point_info.is_file():
        try:
            info = json.loads(files.point_info.read_text(encoding="utf-8"))
            fov = float(info["field_of_view_rads"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DatasetError(image, f"point_info {files.point_info}: {exc}") from None
    return DepthGroundTruth(depth.astype(np.float32), fov)


@dataclass(frozen=True)
class DatasetImage:
    """An annotated image of a split and where its files are."""

    annotation: ImageAnnotation
    dataset: str
    path: Path
    depth_files: DepthFiles | None  # None: no metric depth ground truth

    @property
    def name(self) -> str:
        return self.annotation.name

    @property
    def source(self) -> str:
        return image_source(self.name, self.dataset)

    def read_rgb(self) -> np.ndarray:
        """HxWx3 uint8 RGB, or DatasetError naming the image."""
        return read_image(self.path, self.name)

    def read_depth(self) -> DepthGroundTruth | None:
        return None if self.depth_files is None else read_depth(self.depth_files, self.name)


@dataclass(frozen=True)
class DatasetSplit:
    root: Path
    dataset: str
    split: str
    images: tuple[DatasetImage, ...]
    bad: tuple[DatasetError, ...]  # entries left out (only with skip_bad)

    @property
    def instance_count(self) -> int:
        return sum(len(img.annotation.instances) for img in self.images)


def _load_entries(path: Path) -> list:
    """The file's image entries as plain data (numpy numbers and arrays accepted as numbers)."""
    if not path.is_file():
        raise ValueError(f"annotations: {path} not found")
    try:
        entries = plain(load_weights_only(path))
    except DataFileError as exc:
        raise ValueError(f"annotations: {exc}") from None
    if not isinstance(entries, list):
        raise ValueError(f"annotations: {path} holds a {type(entries).__name__}, expected a list of image entries")
    return entries


def _locate(annotation: ImageAnnotation, root: Path, dataset: str, depth_root: Path) -> DatasetImage:
    path = root / image_folder(dataset) / annotation.name
    if not path.is_file():
        raise DatasetError(annotation.name, f"image file not found: {path}")
    files = omnidata_files(depth_root, annotation.name)
    if files is not None and not files.depth.is_file():
        files = None
    if files is not None and not files.mask.is_file():
        raise DatasetError(annotation.name, f"depth valid mask not found: {files.mask}")
    return DatasetImage(annotation, dataset, path, files)


def load_split(
    root: str | os.PathLike,
    dataset: str,
    split: str,
    skip_bad: bool = False,
    depth_root: str | os.PathLike | None = None,
) -> DatasetSplit:
    """Read and check one split; the first bad entry raises DatasetError unless `skip_bad` collects it.

    A missing or unloadable data_<split>.pt is always an error (ValueError).
    """
    _check_names(dataset, split)
    root = Path(root)
    depth_root = Path(depth_root) if depth_root is not None else root / "omnidata_filtered"
    images: list[DatasetImage] = []
    bad: list[DatasetError] = []
    seen: set[str] = set()
    for position, raw in enumerate(_load_entries(annotation_path(root, dataset, split))):
        try:
            annotation = parse_entry(raw, position)
            if annotation.name in seen:
                raise DatasetError(annotation.name, "image listed twice")
            seen.add(annotation.name)
            images.append(_locate(annotation, root, dataset, depth_root))
        except DatasetError as exc:
            if not skip_bad:
                raise
            bad.append(exc)
    return DatasetSplit(root, dataset, split, tuple(images), tuple(bad))


@dataclass(frozen=True)
class SplitImage:
    """What `write_split` needs for one image."""

    annotation: ImageAnnotation | Mapping  # parsed, or a raw dict in the authors' format (kept as given)
    image: Path | np.ndarray  # a file copied byte for byte, or HxWx3 RGB encoded by the name's extension
    depth: DepthGroundTruth | None = None  # written in the Omnidata layout (Taskonomy names only)


def write_depth(depth_root: str | os.PathLike, image_name: str, depth: DepthGroundTruth) -> DepthFiles:
    """Omnidata files for one Taskonomy image: depth * 512 as uint16, mask 255/0, point_info."""
    files = omnidata_files(depth_root, image_name)
    if files is None:
        raise ValueError(
            f"{image_name}: metric depth can only be stored for taskonomy_<scene>_point_<p>_view_<v>_... names"
        )
    metres = np.asarray(depth.metres, dtype=np.float64)
    valid = np.isfinite(metres) & (metres >= 0)
    units = np.where(valid, np.round(metres * DEPTH_UNITS_PER_METRE), 0)
    if units.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(
            f"{image_name}: depth beyond {np.iinfo(np.uint16).max / DEPTH_UNITS_PER_METRE:.0f} m cannot be stored"
        )
    write_image_file(files.depth, units.astype(np.uint16))
    write_image_file(files.mask, np.where(valid, 255, 0).astype(np.uint8))
    info = {} if depth.fov_rad is None else {"field_of_view_rads": float(depth.fov_rad)}
    write_text_atomic(files.point_info, json.dumps(info))
    return files


def _check_image(name: str, image: Path | np.ndarray) -> None:
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise DatasetError(name, f"expected an HxWx3 uint8 RGB array, got {image.dtype} {image.shape}")
    elif not Path(image).is_file():
        raise DatasetError(name, f"image file not found: {image}")


def _write_image(dest: Path, image: Path | np.ndarray) -> None:
    if isinstance(image, np.ndarray):
        write_image_file(dest, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        return
    with atomic_path(dest) as tmp:
        shutil.copyfile(image, tmp)


def _plain(entry: Mapping, position: int) -> dict:
    """The entry as plain JSON types, so that torch.load(weights_only=True) can read it back."""
    try:
        return json.loads(json.dumps(entry, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"entry {position}", f"not plain data ({exc})") from None


def write_split(
    root: str | os.PathLike,
    dataset: str,
    split: str,
    images: Sequence[SplitImage],
    depth_root: str | os.PathLike | None = None,
) -> Path:
    """Write one split in the authors' layout; returns the data_<split>.pt path.

    Every entry is checked first (DatasetError names the bad one, nothing is written); each file is
    written atomically and the annotation file last, so a reader never finds an entry whose image
    is not there yet.
    """
    _check_names(dataset, split)
    root = Path(root)
    depth_root = Path(depth_root) if depth_root is not None else root / "omnidata_filtered"
    entries = []
    for position, item in enumerate(images):
        raw = _plain(
            item.annotation.to_dict() if isinstance(item.annotation, ImageAnnotation) else item.annotation, position
        )
        name = parse_entry(raw, position).name
        if item.depth is not None and omnidata_files(depth_root, name) is None:
            raise DatasetError(
                name, "metric depth can only be stored for taskonomy_<scene>_point_<p>_view_<v>_... names"
            )
        _check_image(name, item.image)
        entries.append(raw)
    if len({e["img_name"] for e in entries}) != len(entries):
        raise ValueError("images: an img_name is listed twice")
    for item, raw in zip(images, entries):
        _write_image(root / image_folder(dataset) / raw["img_name"], item.image)
        if item.depth is not None:
            write_depth(depth_root, raw["img_name"], item.depth)
    dest = annotation_path(root, dataset, split)
    with atomic_path(dest) as tmp:
        torch.save(entries, tmp)
    return dest
