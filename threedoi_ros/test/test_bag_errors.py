"""Broken input bags: a truncated file, a missing topic, corrupt ground truth. Each ends `bag eval`
and `bag score` with one clear line and exit status 1 before a node is started, and leaves no
report behind."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from bags import topics
from bags.bagfile import BagError
from bags.inputs import read_input_bag
from bags.pack import pack_split
from threedoi_ros.dataset import load_split

from bag_helpers import demo_root, plain_env, rewrite_bag, threedoi


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("good")
    return pack_split(load_split(demo_root(tmp / "data"), "whirl", "test"), tmp / "whirl").path


def truncated(good: Path, dest: Path) -> Path:
    shutil.copytree(good, dest)
    (mcap,) = dest.glob("*.mcap")
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    return dest


def shortened(good: Path, dest: Path) -> Path:
    """The last query points dropped, metadata.yaml still counting them (a recording cut short)."""
    with Reader(good) as reader:
        final = max(t for c, t, _ in reader.messages() if c.topic == topics.QUERY_POINTS)
    rewrite_bag(
        good, dest, lambda topic, msg, log_time: None if (topic, log_time) == (topics.QUERY_POINTS, final) else msg
    )
    (dest / "metadata.yaml").write_text(
        (good / "metadata.yaml").read_text().replace(f"{good.name}.mcap", f"{dest.name}.mcap")
    )
    return dest


def corrupt_truth(text: str):
    def edit(topic: str, msg, log_time: int):
        if topic == topics.GROUND_TRUTH and json.loads(msg.data)["index"] == 1:
            msg.data = text
        return msg

    return edit


def broken_bags(good: Path, tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (bag, what the error must say)."""
    return {
        "truncated": (truncated(good, tmp / "truncated"), "truncated or corrupt"),
        "cut short": (
            shortened(good, tmp / "short"),
            f"metadata.yaml lists 2 messages on {topics.QUERY_POINTS} but the bag holds 1: it is truncated",
        ),
        "no query points": (
            rewrite_bag(good, tmp / "no_queries", lambda t, m, lt: m, drop_topics=(topics.QUERY_POINTS,)),
            f"missing topic {topics.QUERY_POINTS}",
        ),
        "no ground truth": (
            rewrite_bag(good, tmp / "no_truth", lambda t, m, lt: m, drop_topics=(topics.GROUND_TRUTH,)),
            f"missing topic {topics.GROUND_TRUTH}: its description says",
        ),
        "no image": (
            rewrite_bag(good, tmp / "no_image", lambda t, m, lt: m, drop_topics=(topics.IMAGE,)),
            "neither of the image topics",
        ),
        "corrupt json": (
            rewrite_bag(good, tmp / "bad_json", corrupt_truth('{"schema": "threedoi_ros/ground_truth", "ver')),
            "is corrupt: not valid JSON",
        ),
        "wrong schema": (
            rewrite_bag(good, tmp / "bad_schema", corrupt_truth('{"schema": "threedoi_ros/ground_truth"}')),
            "is corrupt: not a threedoi_ros/ground_truth v1 document",
        ),
    }


@pytest.fixture(scope="module")
def broken(good, tmp_path_factory) -> dict[str, tuple[Path, str]]:
    return broken_bags(good, tmp_path_factory.mktemp("broken"))


def test_the_good_bag_reads(good):
    bag = read_input_bag(good)
    assert [f.name for f in bag.frames] == ["dishwasher_000000.png", "oven_000000.png"]


@pytest.mark.parametrize(
    "case", ["truncated", "cut short", "no query points", "no ground truth", "no image", "corrupt json", "wrong schema"]
)
def test_a_broken_bag_is_refused_with_its_reason(broken, case):
    bag, reason = broken[case]
    with pytest.raises(BagError) as refused:
        read_input_bag(bag)
    assert str(bag) in str(refused.value) and reason in str(refused.value)


def test_a_wrong_label_in_the_ground_truth_names_the_image(good, tmp_path):
    def edit(topic: str, msg, log_time: int):
        if topic == topics.GROUND_TRUTH:
            doc = json.loads(msg.data)
            if doc["index"] == 1:
                doc["instances"][2]["kinematic"] = "sideways"
                msg.data = json.dumps(doc)
        return msg

    with pytest.raises(BagError, match=r"corrupt: oven_000000.png instance 2: kinematic: unknown label 'sideways'"):
        read_input_bag(rewrite_bag(good, tmp_path / "bag", edit))


@pytest.mark.parametrize("case", ["truncated", "no query points", "corrupt json"])
def test_eval_and_score_stop_with_one_line_and_no_report(broken, good, tmp_path, case):
    bag, reason = broken[case]
    env = plain_env()
    for args in (
        ["bag", "eval", str(bag), "--checkpoint", "synthetic:tiny", "--out", str(tmp_path / "eval")],
        ["bag", "score", str(good), str(bag), "--out", str(tmp_path / "score")],
    ):
        done = threedoi(args, env)
        assert done.returncode == 1, done.stdout + done.stderr
        (line,) = done.stderr.strip().splitlines()
        assert line.startswith("threedoi bag: error: ") and reason in line and str(bag) in line
        assert not (tmp_path / "eval").exists() and not (tmp_path / "score").exists()


def test_score_refuses_a_truncated_recording(broken, good, tmp_path):
    recording, _ = broken["truncated"]
    done = threedoi(["bag", "score", str(recording), str(good), "--out", str(tmp_path / "score")], plain_env())
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert "truncated or corrupt" in line and not (tmp_path / "score").exists()


def test_eval_refuses_a_missing_checkpoint_before_starting_anything(good, tmp_path):
    done = threedoi(
        ["bag", "eval", str(good), "--checkpoint", str(tmp_path / "none.pth"), "--out", str(tmp_path / "out")],
        plain_env(),
    )
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert "none.pth is not a file" in line and not (tmp_path / "out").exists()
