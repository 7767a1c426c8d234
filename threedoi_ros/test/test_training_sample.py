"""The training sample against hand-computed values (docs/training.md, "The sample"): truncated
query points, the Gaussian bump, the padding and ignore values, and the data it refuses."""

from __future__ import annotations

import math

import pytest
import torch

from threedoi_ros.dataset import DatasetError
from threedoi_ros.dataset.layout import annotation_path
from threedoi_ros.training import TrainingSet, collate

from training_data import DATASET, DEPTH_IMAGE, ENTRIES, FIXTURE, door, write_tiny_dataset

SIGMA = 11 / 6


@pytest.fixture(scope="module")
def train_set(tmp_path_factory) -> TrainingSet:
    return TrainingSet(write_tiny_dataset(tmp_path_factory.mktemp("tiny_set")), DATASET, "train")


def test_a_sample_has_the_authors_keys_shapes_and_dtypes(train_set):
    item = train_set[0]
    shapes = {
        "image": ((3, 768, 1024), torch.float32),
        "keypoints": ((15, 2), torch.int64),
        "masks": ((15, 768, 1024), torch.bool),
        "movable": ((15,), torch.int64),
        "rigid": ((15,), torch.int64),
        "articulation": ((15,), torch.int64),
        "action": ((15,), torch.int64),
        "affordance": ((15, 2), torch.float32),
        "affordance_map": ((15, 192, 256), torch.float32),
        "depth": ((768, 1024), torch.float32),
        "axis": ((15, 4), torch.float32),
        "bbox": ((15, 4), torch.float32),
        "fov": ((), torch.float32),
        "valid": ((15,), torch.bool),
    }
    assert set(item) == set(shapes)
    for key, (shape, dtype) in shapes.items():
        assert (tuple(item[key].shape), item[key].dtype) == (shape, dtype), key
    batch = collate([train_set[0], train_set[1]])
    assert batch["masks"].shape == (2, 15, 768, 1024)


def test_points_truncate_and_padding_is_the_authors(train_set):
    item = train_set[0]  # door, fixture, drawer
    assert item["keypoints"][:3].tolist() == [[int(0.4 * 1024), int(0.5 * 768)], [102, 691], [716, 230]]
    assert item["keypoints"][3:].eq(0).all()
    assert item["movable"][:3].tolist() == [0, 2, 1] and item["movable"][3:].eq(-100).all()
    assert item["rigid"][:3].tolist() == [1, -100, 0]  # the fixture's n/a is ignored
    assert item["articulation"][:3].tolist() == [1, -100, 2] and item["action"][:3].tolist() == [1, -100, 2]
    for key in ("axis", "bbox", "affordance"):
        assert item[key][3:].eq(-1).all() and item[key][1].eq(-1).all(), key
    assert item["affordance_map"][3:].eq(-100).all()  # padded slots (never selected)
    assert item["affordance_map"][1].eq(0).all() and item["affordance_map"][2].eq(0).all()  # not annotated
    assert not item["masks"][1].any() and not item["masks"][3:].any()
    assert item["valid"].tolist() == [True] * 3 + [False] * 12


def test_the_affordance_bump_is_cornernets_gaussian_at_the_truncated_cell(train_set):
    bump = train_set[0]["affordance_map"][0]
    x, y = int(0.45 * 256), int(0.5 * 192)
    assert float(bump[y, x]) == 1.0 and float(bump.max()) == 1.0
    assert float(bump[y, x + 1]) == pytest.approx(math.exp(-1 / (2 * SIGMA**2)), rel=1e-6)
    assert float(bump[y + 2, x - 2]) == pytest.approx(math.exp(-8 / (2 * SIGMA**2)), rel=1e-6)
    assert float(bump[y, x + 6]) == 0.0  # outside the radius
    corner = train_set[1]["affordance_map"][1]  # at (0.99, 0.01): clipped at the borders
    assert float(corner[int(0.01 * 192), int(0.99 * 256)]) == 1.0 and float(corner[0, 0]) == 0.0


def test_depth_is_metres_where_valid_and_minus_one_elsewhere(train_set):
    names = [image.name for image in train_set.images]
    depth = train_set[names.index(DEPTH_IMAGE)]["depth"]
    assert float(depth[0, 0]) == pytest.approx(1.5, abs=1 / 512)
    assert float(depth[-1, -1]) == -1.0
    other = train_set[1 - names.index(DEPTH_IMAGE)]
    assert other["depth"].eq(-1).all() and float(other["fov"]) == -1.0


def test_more_than_15_instances_or_an_axis_without_a_box_are_refused_naming_the_image(tmp_path):
    write_tiny_dataset(tmp_path, entries={"train": ENTRIES["train"]})
    path = annotation_path(tmp_path, DATASET, "train")  # the crowded entry added by hand: write_split refuses it
    torch.save([{"img_name": "AR_crowded.jpg", "instances": [door()] * 16}, *torch.load(path, weights_only=True)], path)
    with pytest.raises(DatasetError, match="AR_crowded.jpg.*instances: 16, more than the model's 15 query slots"):
        TrainingSet(tmp_path, DATASET, "train")
    assert len(TrainingSet(tmp_path, DATASET, "train", skip_bad=True)) == 2
    boxless = tmp_path / "boxless"
    write_tiny_dataset(boxless, entries={"train": [("AR_boxless.jpg", [door(bbox=[-1, -1, -1, -1]), FIXTURE])]})
    with pytest.raises(DatasetError, match="AR_boxless.jpg"):
        TrainingSet(boxless, DATASET, "train")
