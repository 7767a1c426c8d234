"""`threedoi bag demo`: the whole loop in one command, as a new user runs it from a sourced install,
on the photos and annotations shipped in the repository."""

from __future__ import annotations

import json

import pytest

from bags import topics
from bags.inputs import read_input_bag

from bag_helpers import threedoi
from ros_helpers import install_env, new_domain_id

pytestmark = pytest.mark.ros


def test_the_demo_packs_replays_scores_and_reports(tmp_path):
    env = install_env() | {"ROS_DOMAIN_ID": str(new_domain_id())}
    done = threedoi(
        ["bag", "demo", "--checkpoint", "synthetic:tiny"], env, cwd=tmp_path
    )  # default --out, in the working folder
    assert done.returncode == 0, done.stdout + done.stderr
    out = tmp_path / "threedoi_bag_demo"
    assert (
        "wrote" in done.stdout
        and "6 frames" in done.stdout
        and "replayed 6 frames: 6 answered, 0 missed" in done.stdout
    )

    bag = read_input_bag(out / "bag")
    assert [f.truth.dataset for f in bag.frames] == ["3doi_v1"] * 6 and sum(f.depth for f in bag.frames) == 2
    doc = json.loads((out / "results" / "results.json").read_text())
    assert doc["complete"] is True and doc["dataset"] == "3doi_v1" and doc["images"] == 6 and doc["instances"] == 28
    assert sorted(doc["by_source"]) == ["AR", "EK", "taskonomy"]
    assert doc["columns"]["depth_1.25"]["count"] == 2 and 0 <= doc["columns"]["depth_1.25"]["mean"] <= 1
    assert doc["command"].startswith(
        "threedoi bag demo --checkpoint synthetic:tiny --out threedoi_bag_demo --dataset 3doi_v1"
    )
    assert "synthetic test weights" in doc["versions"]["checkpoint"]
    report = (out / "results" / "report.md").read_text()
    assert "# 3DOI evaluation: 3doi_v1 / test" in report and "85.3" in report  # beside the paper's 3DOI numbers
    assert (out / "results" / "contact_sheet.png").stat().st_size > 0
    assert (out / "results" / "recording" / "metadata.yaml").is_file()

    # Run again, on the other split: bag and results are replaced, nothing else is touched.
    (out / "notes.txt").write_text("mine")
    again = threedoi(["bag", "demo", "--checkpoint", "synthetic:tiny", "--out", str(out), "--dataset", "whirl"], env)
    assert again.returncode == 0, again.stdout + again.stderr
    assert [f.truth.dataset for f in read_input_bag(out / "bag").frames] == ["whirl", "whirl"]
    assert json.loads((out / "results" / "results.json").read_text())["dataset"] == "whirl"
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == ["bag", "notes.txt", "results"]
    assert topics.COMPRESSED_IMAGE not in read_input_bag(out / "bag").played
