"""Per-instance records and the paper's table: validity per column, protocols, confusion matrices,
per-source breakdown, and an end-to-end run of the tiny predictor on the shipped mini dataset."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from threedoi_ros.dataset import depth_to_model_frame, load_split, parse_entry, rasterize, write_demo_datasets
from threedoi_ros.evaluation.metrics import box_centers
from threedoi_ros.evaluation.scoring import (
    COLUMNS,
    ImagePrediction,
    InstancePrediction,
    Scorer,
    head_index,
    score_image,
    summarize,
)
from threedoi_ros.heads import ACTION, ARTICULATION, MOVABLE, RIGID, encode_axis
from threedoi_ros.inference.postprocess import box_from_mask

DATA = Path(__file__).resolve().parent / "data"


def inst(
    movable="one_hand",
    rigid="yes",
    kinematic="rotation",
    action="pull",
    axis=True,
    box=True,
    mask=True,
    affordance=True,
    x=0.3,
):
    """An instance dict in the authors' format around x (normalised), pieces switched off on request."""
    poly = [[x, 0.2], [x + 0.2, 0.2], [x + 0.2, 0.8], [x, 0.8]]
    return {
        "keypoint": [x + 0.1, 0.5],
        "movable": movable,
        "rigid": rigid,
        "kinematic": kinematic,
        "pull_or_push": action,
        "affordance": [x + 0.15, 0.5] if affordance else [-1, -1],
        "axis": [x, 0.2, x, 0.8] if axis else [-1, -1, -1, -1],
        "bbox": [x, 0.2, x + 0.2, 0.8] if box else [-1, -1, -1, -1],
        "mask": poly if mask else [],
    }


def prediction_from_truth(annotation, labels=None) -> ImagePrediction:
    """A prediction that reproduces the ground truth (labels overridable per instance)."""
    out = []
    for i, instance in enumerate(annotation.instances):
        truth = rasterize(instance)
        box = truth.box if truth.box is not None else box_from_mask(truth.mask)
        axis = (
            encode_axis(truth.axis[None], box_centers(box[None]))[0]
            if truth.axis is not None
            else np.array([1.0, 0.0, 0.0])
        )
        heads = {
            h: (instance.label(h) if instance.label(h) is not None else 0)
            for h in ("movable", "rigid", "articulation", "action")
        }
        heads.update((labels or {}).get(i, {}))
        # Sigmoid probabilities are never exactly 0 (a 0 where the bump is 0 would make KL NaN).
        affordance = (
            np.maximum(truth.affordance, 1e-9)
            if truth.affordance is not None
            else np.full((192, 256), 0.01, np.float32)
        )
        out.append(InstancePrediction.from_outputs(truth.mask, box, axis, affordance, **heads))
    return ImagePrediction(tuple(out))


def annotation(name, *instances):
    return parse_entry({"img_name": name, "instances": list(instances)}, 0)


# ---------------------------------------------------------------- inputs


def test_head_answers_may_be_indices_labels_or_logits():
    assert (
        head_index("movable", 2)
        == head_index("movable", "fixture")
        == head_index("movable", np.array([0.1, 0.2, 3.0]))
        == 2
    )
    assert head_index("action", np.int64(1)) == ACTION.index("pull")
    with pytest.raises(ValueError, match="rigid: unknown label 'maybe'"):
        head_index("rigid", "maybe")
    with pytest.raises(ValueError, match="articulation: expected 3 logits, got 2"):
        head_index("articulation", np.zeros(2))
    with pytest.raises(ValueError, match=r"movable: expected a class index in \[0, 3\)"):
        head_index("movable", 3)


def test_predictions_are_checked():
    good = dict(
        mask=np.zeros((768, 1024), bool), box=np.zeros(4), axis_params=np.zeros(3), affordance=np.zeros((192, 256))
    )
    InstancePrediction.from_outputs(**good, movable=0, rigid=0, articulation=0, action=0)
    with pytest.raises(ValueError, match=r"prediction mask: expected shape \(768, 1024\)"):
        InstancePrediction.from_outputs(
            **{**good, "mask": np.zeros((10, 10), bool)}, movable=0, rigid=0, articulation=0, action=0
        )
    with pytest.raises(ValueError, match="prediction: expected the heads"):
        InstancePrediction.from_outputs(**good, movable=0, rigid=0, articulation=0)
    ann = annotation("AR_a.jpg", inst(), inst())
    with pytest.raises(ValueError, match="AR_a.jpg: 1 predictions for 2 annotated instances"):
        score_image(ann, ImagePrediction(prediction_from_truth(ann).instances[:1]), "3doi_v1")


# ---------------------------------------------------------------- records and columns


def test_a_prediction_equal_to_the_ground_truth_scores_full_marks():
    ann = annotation("AR_a.jpg", inst(), inst(kinematic="translation", axis=False, x=0.6))
    records, image, _ = score_image(ann, prediction_from_truth(ann), "3doi_v1")
    for r in records:
        for column in ("movable", "rigid", "articulation", "action"):
            assert r.value(column) == 1.0
        assert (
            r.box == pytest.approx(1.0)
            and r.mask == pytest.approx(1.0)
            and r.affordance == pytest.approx(1.0, abs=1e-4)
        )
        assert r.affordance_kl == pytest.approx(0.0, abs=1e-4)
    assert records[0].axis == pytest.approx(1.0, abs=1e-5) and records[1].axis is None
    assert image.depth is None and image.source == "AR"


def test_each_column_counts_only_instances_with_ground_truth():
    ann = annotation(
        "EK_b.jpg",
        inst(),
        inst(rigid="n/a", action="n/a", x=0.5),
        inst(kinematic="n/a", axis=False, mask=False, x=0.1),
        {"keypoint": [0.9, 0.9], "movable": "fixture"},
    )
    records, _, _ = score_image(ann, prediction_from_truth(ann), "3doi_v1")
    table = summarize(records, [])
    counts = {c: table.columns[c].count for c in COLUMNS}
    assert counts == {
        "movable": 4,
        "box": 3,
        "mask": 2,
        "rigid": 2,
        "articulation": 2,
        "axis": 2,
        "action": 2,
        "affordance": 3,
        "affordance_kl": 3,
        "depth_1.25": 0,
        "depth_1.25^2": 0,
        "depth_1.25^3": 0,
    }
    assert table.columns["depth_1.25"].mean is None and table.instances == 4


def test_rigidity_protocols_differ_on_an_instance_without_a_rigid_label():
    ann = annotation("AR_c.jpg", inst(rigid="yes"), inst(rigid="n/a", x=0.5), inst(rigid="no", x=0.1))
    yes = RIGID.index("yes")
    pred = prediction_from_truth(ann, labels={0: {"rigid": yes}, 1: {"rigid": yes}, 2: {"rigid": yes}})
    records, images = score_image(ann, pred, "3doi_v1")[:2]
    correct = summarize(records, [images]).columns["rigid"]
    authors = summarize(records, [images], protocol="authors").columns["rigid"]
    assert (correct.mean, correct.count) == (0.5, 2)  # right on "yes", wrong on "no"
    assert (authors.mean, authors.count) == (pytest.approx(1 / 3), 3)  # the unlabelled one counts as wrong
    assert [r.value("rigid", "authors") for r in records] == [1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="protocol: expected one of correct, authors"):
        summarize(records, [images], protocol="paper")


def test_confusion_matrices_count_labelled_instances():
    ann = annotation(
        "AR_d.jpg",
        inst(kinematic="rotation"),
        inst(kinematic="rotation", x=0.5),
        inst(kinematic="translation", axis=False, x=0.1),
        inst(kinematic="n/a", axis=False, x=0.7),
    )
    rot, tr, free = (ARTICULATION.index(n) for n in ("rotation", "translation", "freeform"))
    pred = prediction_from_truth(
        ann,
        labels={0: {"articulation": rot}, 1: {"articulation": tr}, 2: {"articulation": tr}, 3: {"articulation": free}},
    )
    records = score_image(ann, pred, "3doi_v1")[0]
    matrix = summarize(records, []).confusion["articulation"]
    assert matrix.classes == ARTICULATION
    expected = np.zeros((3, 3), int)
    expected[rot, rot] = 1
    expected[rot, tr] = 1
    expected[tr, tr] = 1
    assert matrix.counts.tolist() == expected.tolist() and matrix.accuracy == pytest.approx(2 / 3)
    assert summarize(records, []).confusion["movable"].counts[MOVABLE.index("one_hand"), MOVABLE.index("one_hand")] == 4


def test_per_source_breakdown_follows_name_prefixes_and_the_whirl_dataset():
    scorer = Scorer("3doi_v1")
    wrong = {0: {"movable": MOVABLE.index("fixture")}}
    for name, labels in (
        ("AR_e.jpg", None),
        ("EK_f.jpg", wrong),
        ("taskonomy_x_point_1_view_2_domain_rgb.png", None),
        ("misc.jpg", wrong),
    ):
        ann = annotation(name, inst(), inst(x=0.6))
        scorer.add(ann, prediction_from_truth(ann, labels))
    table = scorer.table()
    assert list(table.by_source) == ["AR", "EK", "other", "taskonomy"]
    assert table.by_source["EK"]["movable"].mean == 0.5 and table.by_source["AR"]["movable"].mean == 1.0
    assert table.by_source["EK"]["movable"].count == 2 and table.columns["movable"].mean == 0.75
    whirl = Scorer("whirl")
    ann = annotation("fridge_000000.png", inst())
    whirl.add(ann, prediction_from_truth(ann))
    assert list(whirl.table().by_source) == ["whirl"]
    with pytest.raises(ValueError, match="fridge_000000.png: scored twice"):
        whirl.add(ann, prediction_from_truth(ann))


def test_depth_is_scored_per_image_in_the_model_frame():
    ann = annotation("taskonomy_x_point_1_view_2_domain_rgb.png", inst())
    gt = np.linspace(1.0, 4.0, 512 * 512, dtype=np.float32).reshape(512, 512)
    gt[:64] = -1.0
    # A prediction that is an affine map of the (model-frame) ground truth fits exactly.
    model_gt = depth_to_model_frame(gt)
    pred_depth = np.where(model_gt > 0, (model_gt - 0.5) / 5.0, 0.3).astype(np.float32)
    prediction = ImagePrediction(prediction_from_truth(ann).instances, pred_depth)
    image = score_image(ann, prediction, "3doi_v1", gt)[1]
    assert image.depth.within == (1.0, 1.0, 1.0) and image.depth.pixels == 672 * 1024
    assert image.depth.scale == pytest.approx(5.0, rel=1e-4) and image.depth.shift == pytest.approx(0.5, abs=1e-3)
    assert score_image(ann, prediction, "3doi_v1", None)[1].depth is None
    with pytest.raises(ValueError, match="has metric depth ground truth but no predicted depth"):
        score_image(ann, ImagePrediction(prediction.instances), "3doi_v1", gt)
    with pytest.raises(ValueError, match=r"prediction depth: expected shape \(768, 1024\)"):
        ImagePrediction(prediction.instances, gt)


def test_gallery_keeps_the_worst_instances_per_column():
    scorer = Scorer("3doi_v1", gallery_size=2)
    rgb = np.full((60, 80, 3), 128, np.uint8)
    for k, shift in enumerate((0.0, 0.02, 0.1, 0.05)):
        ann = annotation(f"AR_{k}.jpg", inst())
        pred = prediction_from_truth(ann).instances[0]
        moved = np.roll(pred.mask, int(shift * 1024), axis=1)
        scorer.add(
            ann,
            ImagePrediction(
                (
                    InstancePrediction.from_outputs(
                        moved, pred.box, pred.axis_params, pred.affordance, movable=0, rigid=1, articulation=1, action=1
                    ),
                )
            ),
            rgb=rgb,
        )
    worst = scorer.gallery()["mask"]
    assert [item.record.image for item in worst] == ["AR_2.jpg", "AR_3.jpg"]
    assert (
        worst[0].value < worst[1].value and worst[0].rgb.shape == (192, 256, 3) and worst[0].gt_mask.shape == (192, 256)
    )
    assert worst[0].pred_affordance == pytest.approx(worst[0].gt_affordance, abs=1 / 192)


# ---------------------------------------------------------------- end to end with the tiny predictor


@pytest.fixture(scope="module")
def tiny_scores(tmp_path_factory, tiny_predictor):
    root = tmp_path_factory.mktemp("demo")
    write_demo_datasets(DATA / "annotations.json", DATA / "images", root)
    split = load_split(root, "3doi_v1", "test")
    scorer = Scorer("3doi_v1")
    for image in split.images:
        rgb = image.read_rgb()
        tiny_predictor.set_image(rgb)
        instances = image.annotation.instances
        results = tiny_predictor.predict([i.query_pixel(rgb.shape[:2]) for i in instances])
        assert [r.model_point for r in results] == [i.model_point for i in instances]
        depth = image.read_depth()
        scorer.add(
            image.annotation,
            ImagePrediction.from_query_results(results, tiny_predictor.depth),
            None if depth is None else depth.metres,
            rgb,
        )
    return split, scorer


def test_tiny_predictor_on_the_shipped_dataset_end_to_end(tiny_scores):
    split, scorer = tiny_scores
    instances = [i for img in split.images for i in img.annotation.instances]
    truths = [rasterize(i) for i in instances]
    expected = {
        "movable": len(instances),
        "box": sum(t.box is not None for t in truths),
        "mask": sum(t.mask_valid for t in truths),
        "rigid": sum(i.rigid is not None for i in instances),
        "articulation": sum(i.articulation is not None for i in instances),
        "axis": sum(t.axis is not None for t in truths),
        "action": sum(i.action is not None for i in instances),
        "affordance": sum(t.affordance is not None for t in truths),
        "depth_1.25": sum(img.depth_files is not None for img in split.images),
    }
    table = scorer.table()
    assert (table.images, table.instances) == (6, 28)
    for column, count in expected.items():
        assert table.columns[column].count == count, column
        assert math.isfinite(table.columns[column].mean), column
    assert expected["axis"] == 7 and expected["depth_1.25"] == 2 and expected["rigid"] == 21
    for column in ("box", "mask", "axis", "affordance", "depth_1.25"):
        assert 0.0 <= table.columns[column].mean <= 1.0
    assert table.columns["depth_1.25"].mean <= table.columns["depth_1.25^2"].mean <= table.columns["depth_1.25^3"].mean
    assert sum(m.counts.sum() for m in table.confusion.values()) == sum(
        expected[h] for h in ("movable", "rigid", "articulation", "action")
    )
    assert set(scorer.gallery()) >= {"movable", "box", "mask", "axis", "affordance"}


def test_scores_from_plain_arrays_equal_scores_from_query_results(tiny_scores, tiny_predictor):
    split, scorer = tiny_scores
    image = split.images[0]
    rgb = image.read_rgb()
    tiny_predictor.set_image(rgb)
    results = tiny_predictor.predict([i.query_pixel(rgb.shape[:2]) for i in image.annotation.instances])
    # What a bag carries: masks, boxes, labels as strings, raw axis params, affordance maps.
    plain = ImagePrediction(
        tuple(
            InstancePrediction.from_outputs(
                np.array(r.model_mask),
                r.box_normalized.tolist(),
                r.axis.params.tolist(),
                np.array(r.affordance),
                movable=r.movable.label,
                rigid=r.rigid.label,
                articulation=r.articulation.label,
                action=r.action.label,
            )
            for r in results
        ),
        tiny_predictor.depth.copy(),
    )
    records = score_image(image.annotation, plain, "3doi_v1")[0]
    direct = [r for r in scorer.instances if r.image == image.name]
    assert records == tuple(direct)
