"""The authors' training sample (docs/training.md, "The sample"): one annotated image as the tensors
their data loader yields, padded to 15 query slots, and the default collation of a batch.

Every target is drawn by the functions that draw the evaluation's ground truth
(`dataset.groundtruth`), so training and scoring agree on what an annotation means. The image is
prepared exactly as the predictor prepares it (`inference.preprocess.image_to_input`), so a model
is trained on the inputs it will see.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ..dataset.annotation import MAX_INSTANCES, DatasetError, ImageAnnotation, Instance
from ..dataset.groundtruth import affordance_map, depth_to_model_frame, polygon_mask
from ..dataset.layout import INVALID_DEPTH, DatasetImage, load_split
from ..heads import HEADS
from ..inference.preprocess import image_to_input
from ..network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, MODEL_HEIGHT, MODEL_WIDTH

QUERY_SLOTS = MAX_INSTANCES  # query slots per image (the authors' num_queries): no entry has more
IGNORE = -100  # class label of a padded slot or an unannotated head (cross-entropy's ignore_index)
MISSING = -1.0  # coordinates of a missing affordance, axis or box; depth and fov where unknown
PADDED_AFFORDANCE = -100.0  # the affordance map of a padded slot (the authors' value; never read)

# The keys of a sample, by what building them costs (`TrainingSet.labels`, `.targets`, `.depth`, `.image`).
LABEL_KEYS = ("valid", "keypoints", "movable", "rigid", "articulation", "action", "affordance", "axis", "bbox")
TARGET_KEYS = ("masks", "affordance_map")
DEPTH_KEYS = ("depth", "fov")


def check_trainable(annotation: ImageAnnotation) -> None:
    """Refuse (DatasetError naming the image) what the authors' loader would mistrain silently: an
    axis without the box its target is centred on (docs/training.md, quirk Q16). More instances
    than query slots (Q7, their collation breaks) the dataset loader already refuses."""
    for index, instance in enumerate(annotation.instances):
        if instance.axis is not None and instance.box is None:
            raise DatasetError(
                annotation.name, "axis annotated without a bbox (the axis target is centred on it)", index
            )


def _padded(rows: Sequence[Sequence[float]] | Sequence[float], fill: float, dtype: torch.dtype) -> torch.Tensor:
    """(QUERY_SLOTS, ...) tensor of `rows` followed by padding slots of `fill`."""
    values = torch.as_tensor(np.asarray(rows, dtype=np.float64), dtype=dtype)
    out = torch.full((QUERY_SLOTS, *values.shape[1:]), fill, dtype=dtype)
    out[: len(values)] = values
    return out


def labels(annotation: ImageAnnotation) -> dict[str, torch.Tensor]:
    """The light part of a sample, (QUERY_SLOTS, ...) per key, real instances first:

    valid bool (Q,); keypoints int64 (Q, 2) model-frame pixels (int(x * 1024), int(y * 768)),
    padding (0, 0); movable, rigid, articulation, action int64 (Q,) class indices (`heads.HEADS`),
    IGNORE where not annotated or padded; affordance float32 (Q, 2) normalised (x, y); axis and
    bbox float32 (Q, 4) normalised as annotated; MISSING (-1) where not annotated or padded.
    """
    instances = annotation.instances
    count = len(instances)
    out = {"valid": torch.arange(QUERY_SLOTS) < count}
    out["keypoints"] = _padded([inst.model_point for inst in instances], 0, torch.int64)
    for head in HEADS:
        values = [IGNORE if inst.label(head) is None else inst.label(head) for inst in instances]
        out[head] = _padded(values, IGNORE, torch.int64)
    for key, attribute, size in (("affordance", "affordance", 2), ("axis", "axis", 4), ("bbox", "box", 4)):
        values = [getattr(inst, attribute) or (MISSING,) * size for inst in instances]
        out[key] = _padded(values, MISSING, torch.float32)
    return out


def _affordance_target(instance: Instance) -> np.ndarray:
    """The Gaussian bump of a real slot; zeros where the affordance is not annotated."""
    if instance.affordance is None:
        return np.zeros((AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH), dtype=np.float32)
    return affordance_map(instance.affordance)


def targets(annotation: ImageAnnotation) -> dict[str, torch.Tensor]:
    """The rasterised part: masks bool (Q, 768, 1024), the polygon as COCO fills it (all False
    without one or for padding); affordance_map float32 (Q, 192, 256), CornerNet's bump (zeros
    without an affordance, PADDED_AFFORDANCE for padding)."""
    masks = torch.zeros((QUERY_SLOTS, MODEL_HEIGHT, MODEL_WIDTH), dtype=torch.bool)
    maps = torch.full((QUERY_SLOTS, AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH), PADDED_AFFORDANCE, dtype=torch.float32)
    for i, instance in enumerate(annotation.instances):
        masks[i] = torch.from_numpy(polygon_mask(instance.polygon))
        maps[i] = torch.from_numpy(_affordance_target(instance))
    return {"masks": masks, "affordance_map": maps}


def depth(image: DatasetImage) -> dict[str, torch.Tensor]:
    """depth float32 (768, 1024): metres by nearest neighbour, MISSING at invalid pixels and
    everywhere for images without metric depth; fov float32 (): Omnidata's field of view, else
    MISSING (no loss reads it)."""
    truth = image.read_depth()
    if truth is None:
        metres = np.full((MODEL_HEIGHT, MODEL_WIDTH), INVALID_DEPTH, dtype=np.float32)
    else:
        metres = depth_to_model_frame(truth.metres)
    fov = MISSING if truth is None or truth.fov_rad is None else truth.fov_rad
    return {"depth": torch.from_numpy(metres), "fov": torch.tensor(fov, dtype=torch.float32)}


def image_tensor(rgb: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 RGB -> (3, 768, 1024) float32, ImageNet-normalised, as the predictor's input
    (the padding rows below it are added by the forward pass)."""
    return image_to_input(rgb, torch.device("cpu"))[0, :, :MODEL_HEIGHT].contiguous()


class TrainingSet(torch.utils.data.Dataset):
    """One split in the authors' layout (docs/dataset.md) as training samples.

    `ds[i]` is a dict of tensors: image, the LABEL_KEYS, masks, affordance_map, depth and fov
    (shapes in `labels`, `targets`, `depth`, `image_tensor`). Bad entries (an unloadable
    annotation, a missing image, an unknown label, more than 15 instances, an axis without its
    box) raise DatasetError naming the image, or with `skip_bad` are left out and listed in
    `bad`. `check_files` also decodes every image and depth file up front, so that a corrupt file
    is found before training rather than hours into it.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        dataset: str = "3doi_v1",
        split: str = "train",
        *,
        skip_bad: bool = False,
        depth_root: str | os.PathLike | None = None,
        check_files: bool = False,
    ) -> None:
        loaded = load_split(root, dataset, split, skip_bad=skip_bad, depth_root=depth_root)
        images, bad = [], list(loaded.bad)
        for image in loaded.images:
            try:
                check_trainable(image.annotation)
                if check_files:
                    image.read_rgb()
                    image.read_depth()
            except DatasetError as exc:
                if not skip_bad:
                    raise
                bad.append(exc)
                continue
            images.append(image)
        self.dataset, self.split = dataset, split
        self.images: tuple[DatasetImage, ...] = tuple(images)
        self.bad: tuple[DatasetError, ...] = tuple(bad)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {**self.labels(index), **self.targets(index), **self.depth(index), "image": self.image(index)}

    def labels(self, index: int) -> dict[str, torch.Tensor]:
        return labels(self.images[index].annotation)

    def targets(self, index: int) -> dict[str, torch.Tensor]:
        return targets(self.images[index].annotation)

    def depth(self, index: int) -> dict[str, torch.Tensor]:
        return depth(self.images[index])

    def image(self, index: int) -> torch.Tensor:
        return image_tensor(self.images[index].read_rgb())


def collate(items: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Samples with the same keys -> a batch: each tensor stacked along a new leading axis B."""
    if not items:
        raise ValueError("collate: no samples")
    keys = set(items[0])
    for item in items[1:]:
        if set(item) != keys:
            raise ValueError(f"collate: samples with different keys ({sorted(keys ^ set(item))})")
    return {key: torch.stack([item[key] for item in items]) for key in items[0]}


def take(batch: Mapping[str, torch.Tensor], rows: slice) -> dict[str, torch.Tensor]:
    """The images `rows` of a batch (a loss group)."""
    return {key: value[rows] for key, value in batch.items()}
