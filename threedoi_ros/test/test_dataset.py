"""The authors' annotation layout: parsing and checking, reading and writing, ground truth in the model frame."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from threedoi_ros.dataset import (
    DatasetError,
    DepthGroundTruth,
    SplitImage,
    affordance_map,
    depth_to_model_frame,
    gaussian_kernel,
    load_split,
    omnidata_files,
    parse_entry,
    parse_instance,
    polygon_mask,
    rasterize,
    read_depth,
    write_demo_datasets,
    write_depth,
    write_split,
)
from threedoi_ros.heads import ACTION, ARTICULATION, MOVABLE, RIGID
from threedoi_ros.inference.preprocess import points_to_model

DATA = Path(__file__).resolve().parent / "data"
ANNOTATIONS = DATA / "annotations.json"
PHOTOS = DATA / "images"
SIGMA = 11 / 6


def door(**changes) -> dict:
    """A complete instance in the authors' format (a rotating door), with fields overridden."""
    raw = {
        "keypoint": [0.4, 0.5],
        "movable": "one_hand",
        "rigid": "yes",
        "kinematic": "rotation",
        "pull_or_push": "pull",
        "affordance": [0.45, 0.5],
        "axis": [0.3, 0.2, 0.3, 0.8],
        "bbox": [0.3, 0.2, 0.5, 0.8],
        "mask": [[0.3, 0.2], [0.5, 0.2], [0.5, 0.8], [0.3, 0.8]],
    }
    raw.update(changes)
    return raw


FIXTURE = {
    "keypoint": [0.1, 0.9],
    "movable": "fixture",
    "rigid": "n/a",
    "kinematic": "n/a",
    "pull_or_push": "n/a",
    "affordance": [-1, -1],
    "axis": [-1, -1, -1, -1],
    "bbox": [-1, -1, -1, -1],
    "mask": [],
}


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    write_demo_datasets(ANNOTATIONS, PHOTOS, root)
    return root


# ---------------------------------------------------------------- parsing


def test_labels_become_class_indices_of_the_heads():
    inst = parse_instance(door(), "img.jpg", 0)
    assert (inst.movable, inst.rigid, inst.articulation, inst.action) == (
        MOVABLE.index("one_hand"),
        RIGID.index("yes"),
        ARTICULATION.index("rotation"),
        ACTION.index("pull"),
    )
    assert inst.keypoint == (0.4, 0.5) and inst.box == (0.3, 0.2, 0.5, 0.8) and len(inst.polygon) == 4


def test_free_movement_is_the_free_action():
    assert parse_instance(door(pull_or_push="free movement"), "a.jpg", 0).action == ACTION.index("free")
    assert parse_instance(door(pull_or_push="free"), "a.jpg", 0).action == ACTION.index("free")


def test_not_annotated_values_are_none():
    inst = parse_instance(FIXTURE, "a.jpg", 3)
    assert inst.movable == MOVABLE.index("fixture")
    assert (inst.rigid, inst.articulation, inst.action, inst.affordance, inst.axis, inst.box) == (None,) * 6
    assert inst.polygon == ()
    # A fixture written with only keypoint and movable reads the same.
    assert parse_instance({"keypoint": [0.1, 0.9], "movable": "fixture"}, "a.jpg", 3) == inst


def test_to_dict_round_trips_in_the_authors_format():
    for raw in (door(), FIXTURE):
        inst = parse_instance(raw, "a.jpg", 0)
        assert inst.to_dict() == raw
        assert parse_instance(inst.to_dict(), "a.jpg", 0) == inst


@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"movable": "three_hands"}, "movable: unknown label 'three_hands'"),
        ({"movable": "n/a"}, "movable: unknown label 'n/a'"),
        ({"rigid": "maybe"}, "rigid: unknown label 'maybe'"),
        ({"kinematic": "sliding"}, "kinematic: unknown label 'sliding'"),
        ({"pull_or_push": "twist"}, "pull_or_push: unknown label 'twist'"),
        ({"keypoint": [0.5]}, "keypoint: expected a list of 2 numbers"),
        ({"keypoint": [0.5, "x"]}, "keypoint: expected finite numbers"),
        ({"keypoint": [0.5, float("nan")]}, "keypoint: expected finite numbers"),
        ({"keypoint": [1.5, 0.5]}, "keypoint: normalised coordinates must lie in [0, 1]"),
        ({"bbox": [0.5, 0.2, 0.3, 0.8]}, "bbox: expected x1 <= x2"),
        ({"axis": [0.1, 0.2, 0.3]}, "axis: expected a list of 4 numbers"),
        ({"mask": [[0.1, 0.1], [0.2, 0.2]]}, "mask: a polygon needs at least 3 points"),
        ({"mask": "polygon"}, "mask: expected a list"),
    ],
)
def test_malformed_instances_name_the_image_and_the_instance(changes, fragment):
    with pytest.raises(DatasetError) as err:
        parse_instance(door(**changes), "AR_kitchen.jpg", 7)
    assert str(err.value).startswith("AR_kitchen.jpg instance 7: ")
    assert fragment in str(err.value)
    assert (err.value.image, err.value.index) == ("AR_kitchen.jpg", 7)


def test_missing_keypoint_and_non_dict_instances_are_errors():
    with pytest.raises(DatasetError, match=r"^x.jpg instance 0: keypoint: missing"):
        parse_instance({"movable": "fixture"}, "x.jpg", 0)
    with pytest.raises(DatasetError, match=r"^x.jpg instance 2: expected a dict"):
        parse_entry({"img_name": "x.jpg", "instances": [door(), door(), ["not", "a", "dict"]]}, 0)


def test_bad_entries_name_the_image_or_its_position():
    with pytest.raises(DatasetError, match=r"^entry 4: img_name"):
        parse_entry({"instances": [door()]}, 4)
    with pytest.raises(DatasetError, match=r"^entry 1: img_name"):
        parse_entry({"img_name": "../escape.jpg", "instances": [door()]}, 1)
    with pytest.raises(DatasetError, match=r"^a.jpg: instances: no instance"):
        parse_entry({"img_name": "a.jpg", "instances": []}, 0)


def test_model_point_truncates_like_the_authors_and_query_pixel_maps_back():
    inst = parse_instance(door(keypoint=[0.5004, 0.99999]), "a.jpg", 0)
    assert inst.model_point == (int(0.5004 * 1024), int(0.99999 * 768)) == (512, 767)
    for size in ((720, 1280), (1080, 1920), (512, 512), (333, 777)):
        pixel = np.array([inst.query_pixel(size)])
        assert tuple(points_to_model(pixel, size)[0]) == inst.model_point


# ---------------------------------------------------------------- ground truth rasters


def test_polygon_mask_of_a_rectangle_truncates_then_fills_like_coco():
    # 0.1 * 1024 = 102.4 -> 102, 0.3 * 1024 = 307.2 -> 307, 0.1 * 768 = 76.8 -> 76, 0.2 * 768 = 153.6 -> 153.
    mask = polygon_mask(((0.1, 0.1), (0.3, 0.1), (0.3, 0.2), (0.1, 0.2)))
    assert mask.shape == (768, 1024) and mask.dtype == bool
    rows, cols = np.nonzero(mask)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (102, 306, 76, 152)
    assert mask.sum() == (307 - 102) * (153 - 76)


def test_polygon_mask_of_an_l_shape_has_the_area_of_its_two_rectangles():
    # Vertices on exact pixel multiples:
    # x in {0.25, 0.5, 0.75} -> 256, 512, 768; y in {0.25, 0.5, 0.75} -> 192, 384, 576.
    l_shape = ((0.25, 0.25), (0.5, 0.25), (0.5, 0.5), (0.75, 0.5), (0.75, 0.75), (0.25, 0.75))
    mask = polygon_mask(l_shape)
    assert mask.sum() == 256 * 384 + 256 * 192
    assert mask[300, 300] and mask[500, 700] and not mask[300, 700]


def test_gaussian_bump_values_at_known_offsets():
    heat = affordance_map((100 / 256, 50 / 192))
    assert heat.shape == (192, 256) and heat.dtype == np.float32
    assert heat[50, 100] == 1.0
    for dx, dy in ((1, 0), (0, 3), (2, 2), (5, 5), (-5, 4)):
        expected = math.exp(-(dx * dx + dy * dy) / (2 * SIGMA * SIGMA))
        assert heat[50 + dy, 100 + dx] == pytest.approx(expected, rel=1e-6)
    assert heat[50, 106] == 0 and heat[56, 100] == 0 and heat[44, 100] == 0
    assert np.count_nonzero(heat) == 121


def test_gaussian_bump_is_clipped_at_the_borders_without_wrapping():
    corner = affordance_map((0.0, 0.0))
    assert corner[0, 0] == 1.0
    assert corner[0, 5] == pytest.approx(math.exp(-25 / (2 * SIGMA * SIGMA)), rel=1e-6)
    assert np.count_nonzero(corner) == 36 and corner[-1, -1] == 0 and corner[0, -1] == 0
    # x = y = 1.0 puts the centre one cell past the last one: only the bump's upper-left part lands.
    beyond = affordance_map((1.0, 1.0))
    assert np.count_nonzero(beyond) == 25
    assert beyond[191, 255] == pytest.approx(math.exp(-2 / (2 * SIGMA * SIGMA)), rel=1e-6)
    assert beyond[0, 0] == 0


def test_gaussian_kernel_is_cornernets():
    kernel = gaussian_kernel(5)
    assert kernel.shape == (11, 11) and kernel[5, 5] == 1.0
    assert np.allclose(kernel, kernel.T) and np.allclose(kernel, kernel[::-1])
    assert kernel.min() > 0  # nothing falls below eps * peak at radius 5


def test_rasterize_applies_the_authors_validity_rules():
    truth = rasterize(parse_instance(door(), "a.jpg", 0))
    assert truth.mask_valid and truth.box is not None and truth.affordance is not None
    assert truth.axis is not None and truth.axis.tolist() == pytest.approx([0.3, 0.2, 0.3, 0.8])
    # An axis starting exactly on the left border is not scored, as in the authors' code (x1 > 0).
    assert rasterize(parse_instance(door(axis=[0.0, 0.2, 0.0, 0.8]), "a.jpg", 0)).axis is None
    # A sliver polygon of 10 pixels or fewer does not count as a mask.
    sliver = [[0.5, 0.5], [0.5 + 4 / 1024, 0.5], [0.5 + 4 / 1024, 0.5 + 2 / 768], [0.5, 0.5 + 2 / 768]]
    assert not rasterize(parse_instance(door(mask=sliver), "a.jpg", 0)).mask_valid
    empty = rasterize(parse_instance(FIXTURE, "a.jpg", 0))
    assert not empty.mask.any() and empty.box is None and empty.axis is None and empty.affordance is None


def test_depth_to_model_frame_is_pytorch_legacy_nearest():
    depth = np.arange(512 * 512, dtype=np.float32).reshape(512, 512)
    model = depth_to_model_frame(depth)
    assert model.shape == (768, 1024)
    # row i <- floor(i * 512 / 768), column j <- floor(j * 512 / 1024)
    assert model[2, 3] == depth[1, 1] and model[767, 1023] == depth[511, 511] and model[3, 2] == depth[2, 1]


# ---------------------------------------------------------------- layout: read and write


def test_omnidata_paths_follow_the_authors_loader(tmp_path):
    files = omnidata_files(tmp_path, "taskonomy_bonfield_point_42_view_6_domain_rgb.png")
    assert files.depth == tmp_path / "depth_zbuffer/taskonomy/bonfield/point_42_view_6_domain_depth_zbuffer.png"
    assert files.mask == tmp_path / "mask_valid/taskonomy/bonfield/point_42_view_6_domain_depth_zbuffer.png"
    assert files.point_info == tmp_path / "point_info/taskonomy/bonfield/point_42_view_6_domain_point_info.json"
    assert omnidata_files(tmp_path, "AR_0Mi_dDnmF2Y_6_2610_15.jpg") is None


def test_depth_round_trips_in_units_of_1_512_metre(tmp_path):
    metres = np.array([[1.0, 2.5, -1.0], [0.001, 3.0 + 1 / 1024, 127.0]], dtype=np.float32)
    name = "taskonomy_wando_point_156_view_3_domain_rgb.png"
    files = write_depth(tmp_path, name, DepthGroundTruth(metres, 0.9))
    raw = cv2.imread(str(files.depth), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[512, 1280, 0], [1, round((3.0 + 1 / 1024) * 512), 127 * 512]]
    back = read_depth(files, name)
    assert back.fov_rad == 0.9
    np.testing.assert_allclose(
        back.metres, [[1.0, 2.5, -1.0], [1 / 512, round((3 + 1 / 1024) * 512) / 512, 127.0]], rtol=1e-6
    )
    with pytest.raises(ValueError, match="beyond 128 m"):
        write_depth(tmp_path, name, DepthGroundTruth(np.full((2, 2), 200.0, dtype=np.float32), None))


def _photo_items(names_and_instances, photos=PHOTOS):
    return [SplitImage({"img_name": n, "instances": insts}, photos / n) for n, insts in names_and_instances]


def test_write_then_load_returns_the_same_annotations(tmp_path):
    items = _photo_items(
        [
            ("AR_0Mi_dDnmF2Y_6_2610_15.jpg", [door(pull_or_push="free movement"), FIXTURE]),
            ("EK_0037_P28_101_frame_0000031096.jpg", [door()]),
        ]
    )
    pt = write_split(tmp_path, "3doi_v1", "val", items)
    assert pt == tmp_path / "3doi_v1" / "data_val.pt"
    # Plain data as given, loadable without unpickling anything else.
    raw = torch.load(pt, weights_only=True)
    assert (
        raw[0]["instances"][0]["pull_or_push"] == "free movement"
        and raw[1]["img_name"] == "EK_0037_P28_101_frame_0000031096.jpg"
    )
    split = load_split(tmp_path, "3doi_v1", "val")
    assert [img.name for img in split.images] == [
        "AR_0Mi_dDnmF2Y_6_2610_15.jpg",
        "EK_0037_P28_101_frame_0000031096.jpg",
    ]
    assert split.images[0].annotation == parse_entry(items[0].annotation, 0)
    assert split.images[0].path == tmp_path / "images" / "AR_0Mi_dDnmF2Y_6_2610_15.jpg"
    assert split.images[0].path.read_bytes() == (PHOTOS / "AR_0Mi_dDnmF2Y_6_2610_15.jpg").read_bytes()
    assert [img.source for img in split.images] == ["AR", "EK"] and split.bad == () and split.instance_count == 3
    assert not list(tmp_path.rglob("*.part*"))


def test_whirl_datasets_keep_their_images_in_whirl_images(tmp_path):
    rgb = np.zeros((30, 40, 3), dtype=np.uint8)
    rgb[..., 0] = 200
    write_split(tmp_path, "whirl", "test", [SplitImage({"img_name": "door_000000.png", "instances": [door()]}, rgb)])
    split = load_split(tmp_path, "whirl", "test")
    assert split.images[0].path == tmp_path / "whirl_images" / "door_000000.png"
    assert split.images[0].source == "whirl"
    assert np.array_equal(split.images[0].read_rgb(), rgb)


def test_writer_refuses_bad_data_and_writes_nothing(tmp_path):
    items = _photo_items(
        [("AR_0Mi_dDnmF2Y_6_2610_15.jpg", [door()]), ("AR_4ftr44oANPU_34_900_35.jpg", [door(rigid="perhaps")])]
    )
    with pytest.raises(DatasetError, match=r"^AR_4ftr44oANPU_34_900_35.jpg instance 0: rigid: unknown label"):
        write_split(tmp_path, "3doi_v1", "test", items)
    assert not any(tmp_path.iterdir())
    with pytest.raises(DatasetError, match="not plain data"):
        write_split(
            tmp_path,
            "3doi_v1",
            "test",
            _photo_items([("AR_0Mi_dDnmF2Y_6_2610_15.jpg", [door(keypoint=np.float32([0.4, 0.5]))])]),
        )
    with pytest.raises(DatasetError, match="metric depth can only be stored"):
        write_split(
            tmp_path,
            "3doi_v1",
            "test",
            [
                SplitImage(
                    {"img_name": "AR_x.jpg", "instances": [door()]},
                    PHOTOS / "AR_0Mi_dDnmF2Y_6_2610_15.jpg",
                    DepthGroundTruth(np.ones((2, 2), np.float32), None),
                )
            ],
        )
    good = _photo_items([("AR_0Mi_dDnmF2Y_6_2610_15.jpg", [door()])])
    with pytest.raises(DatasetError, match=r"^AR_grey.png: expected an HxWx3 uint8 RGB array"):
        write_split(
            tmp_path,
            "3doi_v1",
            "test",
            good + [SplitImage({"img_name": "AR_grey.png", "instances": [door()]}, np.zeros((4, 4), np.uint8))],
        )
    with pytest.raises(DatasetError, match=r"^AR_lost.jpg: image file not found"):
        write_split(
            tmp_path,
            "3doi_v1",
            "test",
            good + [SplitImage({"img_name": "AR_lost.jpg", "instances": [door()]}, tmp_path / "lost.jpg")],
        )
    assert not any(tmp_path.iterdir())


def _write_raw(root: Path, entries: list, dataset: str = "3doi_v1", split: str = "test") -> None:
    (root / dataset).mkdir(parents=True, exist_ok=True)
    torch.save(entries, root / dataset / f"data_{split}.pt")


def _good_images(root: Path) -> None:
    (root / "images").mkdir(parents=True, exist_ok=True)
    for name in ("AR_0Mi_dDnmF2Y_6_2610_15.jpg", "EK_0037_P28_101_frame_0000031096.jpg"):
        (root / "images" / name).write_bytes((PHOTOS / name).read_bytes())


def test_a_missing_image_is_an_error_naming_it_and_skip_bad_collects_it(tmp_path):
    _good_images(tmp_path)
    entries = [
        {"img_name": "AR_0Mi_dDnmF2Y_6_2610_15.jpg", "instances": [door()]},
        {"img_name": "AR_gone.jpg", "instances": [door()]},
        {"img_name": "EK_0037_P28_101_frame_0000031096.jpg", "instances": [door(), door(kinematic="wobble")]},
        {"img_name": "AR_0Mi_dDnmF2Y_6_2610_15.jpg", "instances": [door()]},
    ]
    _write_raw(tmp_path, entries)
    with pytest.raises(DatasetError, match=r"^AR_gone.jpg: image file not found: .*images/AR_gone.jpg"):
        load_split(tmp_path, "3doi_v1", "test")
    split = load_split(tmp_path, "3doi_v1", "test", skip_bad=True)
    assert [img.name for img in split.images] == ["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    assert [str(e) for e in split.bad] == [
        f"AR_gone.jpg: image file not found: {tmp_path / 'images' / 'AR_gone.jpg'}",
        "EK_0037_P28_101_frame_0000031096.jpg instance 1: kinematic: unknown label 'wobble' (expected one of "
        "freeform, rotation, translation, n/a)",
        "AR_0Mi_dDnmF2Y_6_2610_15.jpg: image listed twice",
    ]


def test_unloadable_annotation_files_are_errors(tmp_path):
    with pytest.raises(ValueError, match=r"data_test.pt not found"):
        load_split(tmp_path, "3doi_v1", "test")
    _write_raw(tmp_path, {"img_name": "a.jpg"})
    with pytest.raises(ValueError, match="holds a dict, expected a list"):
        load_split(tmp_path, "3doi_v1", "test")
    (tmp_path / "3doi_v1" / "data_test.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="data_test.pt: not a file written by torch.save"):
        load_split(tmp_path, "3doi_v1", "test")
    with pytest.raises(ValueError, match="split: expected one of train, val, test"):
        load_split(tmp_path, "3doi_v1", "dev")


class Payload:
    """Not plain data: torch.load(weights_only=True) must refuse to rebuild it."""


def test_annotation_files_with_arbitrary_objects_are_not_unpickled(tmp_path):
    _write_raw(tmp_path, [{"img_name": "a.jpg", "instances": [Payload()]}])
    with pytest.raises(ValueError, match="data_test.pt: it needs arbitrary unpickling .* refused for safety"):
        load_split(tmp_path, "3doi_v1", "test")
    _write_raw(tmp_path, [{"img_name": "a.jpg", "instances": [{"keypoint": np.array(["0.5", 0.5], dtype=object)}]}])
    with pytest.raises(ValueError, match="refused for safety"):  # an object array is not data
        load_split(tmp_path, "3doi_v1", "test")


def test_annotation_files_written_with_numpy_numbers_load_as_plain_numbers(tmp_path):
    """Scripts that build annotations with numpy leave np.float32 / np.int64 scalars and numeric
    arrays in the lists: they are data, and parse as the same instance as plain floats."""
    name = "AR_0Mi_dDnmF2Y_6_2610_15.jpg"
    write_split(tmp_path, "3doi_v1", "test", [SplitImage({"img_name": name, "instances": [door()]}, PHOTOS / name)])
    expected = load_split(tmp_path, "3doi_v1", "test").images[0].annotation
    raw = door()
    raw["keypoint"] = [np.float32(raw["keypoint"][0]), np.float64(raw["keypoint"][1])]
    raw["bbox"] = np.array(raw["bbox"], dtype=np.float64)
    raw["mask"] = np.array(raw["mask"], dtype=np.float64)
    _write_raw(tmp_path, [{"img_name": name, "instances": [raw]}])
    got = load_split(tmp_path, "3doi_v1", "test").images[0].annotation
    assert got.instances[0].keypoint == pytest.approx(expected.instances[0].keypoint)
    assert (
        got.instances[0].box == expected.instances[0].box and got.instances[0].polygon == expected.instances[0].polygon
    )


def test_a_depth_file_without_its_valid_mask_is_bad(tmp_path):
    name = "taskonomy_wando_point_156_view_3_domain_rgb.png"
    write_split(
        tmp_path,
        "3doi_v1",
        "test",
        [
            SplitImage(
                {"img_name": name, "instances": [door()]},
                PHOTOS / name,
                DepthGroundTruth(np.ones((512, 512), np.float32), None),
            )
        ],
    )
    assert load_split(tmp_path, "3doi_v1", "test").images[0].depth_files is not None
    omnidata_files(tmp_path / "omnidata_filtered", name).mask.unlink()
    with pytest.raises(DatasetError, match=f"^{name}: depth valid mask not found"):
        load_split(tmp_path, "3doi_v1", "test")


# ---------------------------------------------------------------- the shipped demo data


def test_shipped_annotations_cover_every_label_kind():
    doc = json.loads(ANNOTATIONS.read_text())
    assert "SYNTHETIC" in doc["synthetic_depth"]
    instances = [
        parse_instance(raw, name, i) for name, e in doc["images"].items() for i, raw in enumerate(e["instances"])
    ]
    assert sorted(doc["images"]) == sorted(p.name for p in PHOTOS.iterdir())
    for head, classes in (("movable", MOVABLE), ("articulation", ARTICULATION), ("action", ACTION), ("rigid", RIGID)):
        assert {inst.label(head) for inst in instances} >= set(range(len(classes))), head
    raws = [raw for e in doc["images"].values() for raw in e["instances"]]
    assert any(r["pull_or_push"] == "free movement" for r in raws)
    assert any(r["rigid"] == "n/a" and r["movable"] != "fixture" for r in raws)
    assert any(r["pull_or_push"] == "n/a" and r["movable"] != "fixture" for r in raws)
    for inst in instances:
        if inst.movable == MOVABLE.index("fixture"):
            assert inst.box is None and inst.polygon == () and inst.rigid is None
        if inst.articulation == ARTICULATION.index("rotation"):
            assert inst.axis is not None
    assert all(2 <= len(e["instances"]) <= 5 for e in doc["images"].values())


def test_demo_datasets_are_written_in_the_authors_layout(demo_root):
    split = load_split(demo_root, "3doi_v1", "test")
    assert len(split.images) == 6 and split.instance_count == 28
    with_depth = [img.name for img in split.images if img.depth_files is not None]
    assert with_depth == [
        "taskonomy_bonfield_point_42_view_6_domain_rgb.png",
        "taskonomy_wando_point_156_view_3_domain_rgb.png",
    ]
    depth = split.images[-1].read_depth()
    assert depth.metres.shape == (512, 512) and depth.fov_rad == 1.0
    valid = depth.metres[depth.metres > 0]
    assert 0.5 < valid.min() and valid.max() <= 4.0  # the synthetic room: back wall at 4 m
    assert (depth.metres < 0).any()  # the window marked invalid
    whirl = load_split(demo_root, "whirl", "test")
    assert [img.name for img in whirl.images] == ["dishwasher_000000.png", "oven_000000.png"]
    assert all(img.depth_files is None and img.source == "whirl" for img in whirl.images)
    assert (
        whirl.images[0].annotation.instances
        == next(i for i in split.images if i.name.startswith("taskonomy_wando")).annotation.instances
    )
