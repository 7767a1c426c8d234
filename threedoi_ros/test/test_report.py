"""The report: files written atomically, the paper's numbers beside ours, and incomplete runs flagged."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from threedoi_ros.dataset import parse_entry, rasterize
from threedoi_ros.evaluation.metrics import box_centers
from threedoi_ros.evaluation.report import PUBLISHED, LatencySummary, contact_sheet, published_numbers, write_report
from threedoi_ros.evaluation.scoring import INSTANCE_COLUMNS, ImagePrediction, InstancePrediction, Scorer
from threedoi_ros.heads import encode_axis

VERSIONS = {"threedoi_ros": "0.1.0", "checkpoint_sha256": "ab" * 32}
COMMAND = ["threedoi", "bag", "eval", "bags/demo", "--out", "results dir"]


def _instance(x: float, kinematic: str = "rotation", rigid: str = "yes") -> dict:
    return {
        "keypoint": [x + 0.1, 0.5],
        "movable": "one_hand",
        "rigid": rigid,
        "kinematic": kinematic,
        "pull_or_push": "pull",
        "affordance": [x + 0.15, 0.5],
        "axis": [x, 0.2, x, 0.8] if kinematic == "rotation" else [-1, -1, -1, -1],
        "bbox": [x, 0.2, x + 0.2, 0.8],
        "mask": [[x, 0.2], [x + 0.2, 0.2], [x + 0.2, 0.8], [x, 0.8]],
    }


def _scored(names=("AR_a.jpg", "EK_b.jpg", "taskonomy_s_point_1_view_1_domain_rgb.png")) -> Scorer:
    """Three images scored against predictions whose masks are shifted by growing amounts."""
    scorer = Scorer("3doi_v1", gallery_size=2)
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[:, :, 1] = 90
    for k, name in enumerate(names):
        ann = parse_entry({"img_name": name, "instances": [_instance(0.2), _instance(0.6, "translation", "n/a")]}, k)
        preds = []
        for instance in ann.instances:
            truth = rasterize(instance)
            mask = np.roll(truth.mask, 40 * k, axis=1)
            axis = (
                encode_axis(truth.axis[None], box_centers(truth.box[None]))[0]
                if truth.axis is not None
                else np.array([0.0, 1.0, 0.0])
            )
            preds.append(
                InstancePrediction.from_outputs(
                    mask,
                    truth.box,
                    axis,
                    np.maximum(truth.affordance, 1e-6),
                    movable="one_hand",
                    rigid="yes",
                    articulation="rotation",
                    action="push",
                )
            )
        depth_gt = np.full((64, 64), 2.0, np.float32) if name.startswith("taskonomy_") else None
        depth = np.linspace(0.1, 0.9, 768 * 1024, dtype=np.float32).reshape(768, 1024)
        scorer.add(ann, ImagePrediction(tuple(preds), depth), depth_gt, rgb)
    return scorer


def _write(out: Path, scorer: Scorer, **kwargs):
    table = scorer.table(kwargs.pop("protocol", "correct"))
    gallery = kwargs.pop("gallery", scorer.gallery())
    return write_report(
        out,
        table,
        scorer.instances,
        scorer.images,
        dataset="3doi_v1",
        split="test",
        command=COMMAND,
        versions=VERSIONS,
        gallery=gallery,
        **kwargs,
    )


def test_latency_summary_from_samples():
    summary = LatencySummary.from_samples([0.1, 0.2, 0.3, 0.4, 1.0], misses=2)
    assert (summary.frames, summary.misses) == (7, 2)
    assert summary.p50_s == pytest.approx(0.3) and summary.p95_s == pytest.approx(0.88) and summary.max_s == 1.0
    assert LatencySummary.from_samples([], misses=3).p50_s is None
    with pytest.raises(ValueError, match="latencies"):
        LatencySummary.from_samples([0.1, -0.2], misses=0)


def test_published_numbers_are_chosen_by_dataset_name():
    assert published_numbers("3doi_v1")["movable"] == 85.3 and published_numbers("3doi_v1")["depth_1.25"] == 96.7
    assert published_numbers("whirl")["affordance"] == 0.148 and "depth_1.25" not in published_numbers("whirl")
    assert published_numbers("my_robot_lab") is None
    assert set(PUBLISHED["3doi"]) <= set(INSTANCE_COLUMNS) | {"depth_1.25", "depth_1.25^2"}


def test_a_complete_report_writes_every_file(tmp_path):
    scorer = _scored()
    files = _write(tmp_path / "results", scorer, latency=LatencySummary.from_samples([0.05, 0.07, 0.06], misses=0))
    out = tmp_path / "results"
    assert files.complete and files.files[-1] == out / "report.md"
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [
            "report.md",
            "results.json",
            "per_instance.csv",
            "per_image.csv",
            "columns.png",
            "contact_sheet.png",
            "confusion_movable.png",
            "confusion_rigid.png",
            "confusion_articulation.png",
            "confusion_action.png",
        ]
    )
    for png in out.glob("*.png"):
        assert cv2.imread(str(png)) is not None, png.name

    results = json.loads((out / "results.json").read_text())
    assert results["complete"] is True and results["problems"] == []
    assert results["dataset"] == "3doi_v1" and results["protocol"] == "correct" and results["instances"] == 6
    assert results["columns"]["rigid"]["count"] == 3 and results["columns"]["movable"]["count"] == 6
    assert results["columns"]["axis"] == {"mean": pytest.approx(1.0, abs=1e-5), "count": 3}
    assert results["columns"]["depth_1.25"]["count"] == 1
    assert results["published"]["mask"] == 77.1
    assert results["confusion"]["action"]["counts"] == [[0, 0, 0], [0, 0, 6], [0, 0, 0]]
    assert results["latency"]["frames"] == 3 and results["latency"]["misses"] == 0
    assert results["command"] == "threedoi bag eval bags/demo --out 'results dir'"
    assert results["versions"] == VERSIONS

    report = (out / "report.md").read_text()
    assert "INCOMPLETE" not in report
    assert "| Movable (accuracy %) | 100.0 | 85.3 | 6 |" in report
    assert "| Rigidity (accuracy %) | 100.0 | 90.1 | 3 |" in report
    assert "| Action (accuracy %) | 0.0 | 89.7 | 6 |" in report
    assert "| Affordance (mean SIM) |" in report and "| 0.167 |" in report
    assert "threedoi bag eval bags/demo --out 'results dir'" in report and "checkpoint_sha256" in report
    assert "| 3 | 3 | 0 | 60.0 ms | 69.0 ms | 70.0 ms |" in report
    assert not [p for p in out.iterdir() if ".part" in p.name]


def test_per_instance_csv_holds_every_record(tmp_path):
    scorer = _scored()
    _write(tmp_path, scorer, protocol="authors")
    rows = list(csv.DictReader(io.StringIO((tmp_path / "per_instance.csv").read_text())))
    assert len(rows) == 6
    first = rows[0]
    assert (first["image"], first["source"], first["index"]) == ("AR_a.jpg", "AR", "0")
    assert (first["articulation_gt"], first["articulation_pred"], first["action_pred"]) == (
        "rotation",
        "rotation",
        "push",
    )
    assert float(first["mask"]) == pytest.approx(1.0)
    # The authors' protocol scores the unlabelled rigidity as wrong; the correct one leaves it empty.
    second = rows[1]
    assert (second["rigid_gt"], second["rigid"], second["axis"]) == ("", "0.0", "")
    images = list(csv.DictReader(io.StringIO((tmp_path / "per_image.csv").read_text())))
    assert [r["depth_1.25"] != "" for r in images] == [False, False, True]


def test_missed_frames_and_problems_mark_the_report_incomplete(tmp_path):
    scorer = _scored()
    files = _write(
        tmp_path,
        scorer,
        latency=LatencySummary.from_samples([0.05], misses=2),
        problems=["ground truth JSON of frame 3 is corrupt"],
    )
    assert not files.complete
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["complete"] is False
    assert results["problems"] == [
        "ground truth JSON of frame 3 is corrupt",
        "2 of 3 frames got no answer from the node",
    ]
    report = (tmp_path / "report.md").read_text()
    assert report.startswith("# 3DOI evaluation: 3doi_v1 / test (INCOMPLETE)")
    assert "> **INCOMPLETE REPORT" in report and "> - 2 of 3 frames got no answer from the node" in report


def test_an_interrupted_report_never_leaves_an_old_complete_one(tmp_path):
    _write(tmp_path, _scored())
    assert json.loads((tmp_path / "results.json").read_text())["complete"] is True
    scorer = _scored()
    broken = {"mask": [scorer.gallery()["mask"][0]], "box": ["not a gallery item"]}
    with pytest.raises(AttributeError):
        write_report(
            tmp_path,
            scorer.table(),
            scorer.instances,
            scorer.images,
            dataset="3doi_v1",
            split="test",
            command=COMMAND,
            versions=VERSIONS,
            gallery=broken,
        )
    assert json.loads((tmp_path / "results.json").read_text())["complete"] is False
    assert "INCOMPLETE" in (tmp_path / "report.md").read_text()
    assert not [p for p in tmp_path.iterdir() if ".part" in p.name]


def test_contact_sheet_has_a_row_per_column_and_the_worst_first(tmp_path):
    gallery = _scored().gallery()
    assert [item.record.image for item in gallery["mask"]] == ["taskonomy_s_point_1_view_1_domain_rgb.png"] * 2
    sheet = contact_sheet(gallery)
    rows = sum(1 for items in gallery.values() if items)
    assert sheet.shape == (rows * (192 + 4) + 4, 120 + 2 * (256 + 4) + 4, 3)
    with pytest.raises(ValueError, match="no gallery items"):
        contact_sheet({})


def test_a_dataset_without_published_numbers_says_so(tmp_path):
    scorer = _scored()
    write_report(
        tmp_path,
        scorer.table(),
        scorer.instances,
        scorer.images,
        dataset="my_lab",
        split="val",
        command="x",
        versions={},
    )
    report = (tmp_path / "report.md").read_text()
    assert "The paper publishes no numbers for a dataset named `my_lab`." in report
    assert "Not measured (scored without a replay)." in report
    assert not (tmp_path / "contact_sheet.png").exists()


def test_a_rewritten_report_without_a_gallery_drops_the_old_contact_sheet(tmp_path):
    out = tmp_path / "results"
    _write(out, _scored())
    assert (out / "contact_sheet.png").is_file()
    _write(out, _scored(), gallery={})
    assert not (out / "contact_sheet.png").exists()
