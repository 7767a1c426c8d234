"""`threedoi bag eval` / `bag score` against the real node process (tiny synthetic weights, fp32)
over Fast DDS: the whole replay, the recording read back independently, scores equal to the
Predictor's own, determinism, misses, and a node that cannot be reached or used."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from bags import topics
from bags.inputs import frame_pixels, read_input_bag
from bags.pack import pack_split
from bags.score import score_recording
from msg_adapters.evaluation import parse_evaluation
from nodes.launcher import NodeProcess
from threedoi_ros import Predictor
from threedoi_ros.dataset import load_split
from threedoi_ros.evaluation.scoring import ImagePrediction, Scorer

from bag_helpers import demo_root, rewrite_bag, threedoi
from ros_helpers import install_env, new_domain_id

pytestmark = pytest.mark.ros

# Every output the node publishes for every answer (no depth image is played: ~/depth, metric only, stays silent).
OUTPUTS = (
    "masks",
    "affordance",
    "affordance/color",
    "depth/relative",
    "overlay",
    "overlay/compressed",
    "markers",
    "interactions",
    "interactions/json",
    "evaluation",
)
REPORT_FILES = (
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
)
NODE = "/interaction_node/"


def domain_env() -> dict[str, str]:
    return install_env() | {"ROS_DOMAIN_ID": str(new_domain_id())}


def eval_args(bag: Path, out: Path, *extra: str) -> list[str]:
    return ["bag", "eval", str(bag), "--checkpoint", "synthetic:tiny", "--precision", "fp32", "--out", str(out), *extra]


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def scores(doc: dict) -> dict:
    return {k: doc[k] for k in ("columns", "by_source", "confusion", "images", "instances", "protocol")}


def recorded(bag: Path) -> list[tuple[str, int, object]]:
    (path,) = bag.glob("*.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, d) for _, c, m, d in reader.iter_decoded_messages(log_time_order=True)]


@pytest.fixture(scope="module")
def whirl(tmp_path_factory) -> Path:
    """The shipped WHIRL mini split, packed with its PNGs kept as CompressedImage."""
    tmp = tmp_path_factory.mktemp("whirl")
    return pack_split(load_split(demo_root(tmp / "data"), "whirl", "test"), tmp / "bag", compressed=True).path


@pytest.fixture(scope="module")
def first_run(whirl, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "results"
    started = time.monotonic()
    done = threedoi(eval_args(whirl, out), domain_env())
    return done, out, time.monotonic() - started


def test_a_replay_writes_the_recording_and_the_report(first_run, whirl):
    done, out, _ = first_run
    assert done.returncode == 0, done.stdout + done.stderr
    assert "replayed 2 frames: 2 answered, 0 missed" in done.stdout
    for name in REPORT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    doc = results(out)
    assert doc["complete"] is True and doc["problems"] == []
    assert (doc["dataset"], doc["split"], doc["images"], doc["instances"]) == ("whirl", "test", 2, 8)
    assert (
        doc["latency"]["frames"] == 2
        and doc["latency"]["misses"] == 0
        and 0 < doc["latency"]["p50_s"] <= doc["latency"]["max_s"]
    )
    assert doc["command"].startswith(f"threedoi bag eval {whirl} --checkpoint synthetic:tiny --out {out}")
    assert doc["versions"]["checkpoint"].startswith("synthetic:tiny") and doc["versions"]["precision"] == "fp32"
    assert doc["columns"]["movable"]["count"] == 8 and doc["columns"]["depth_1.25"]["count"] == 0
    report = (out / "report.md").read_text()
    assert (
        "INCOMPLETE" not in report and "| 2 | 2 | 0 |" in report and "91.1" in report
    )  # latency row; the paper's WHIRL movable


def test_the_recording_holds_every_output_of_every_frame(first_run, whirl):
    _, out, _ = first_run
    recording = out / "recording"
    info = yaml.safe_load((recording / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    for name in OUTPUTS:
        assert counts[NODE + name] == 2, name
    assert counts[topics.REPLAY_LOG] == 2 and "/rosout" not in counts and "/parameter_events" not in counts
    for t in info["topics_with_message_count"]:
        if t["topic_metadata"]["name"].startswith(NODE):
            assert [q["reliability"] for q in t["topic_metadata"]["offered_qos_profiles"]] == [
                "reliable"
            ]  # as the node offers them

    stamps = [(f.stamp[0], f.stamp[1]) for f in read_input_bag(whirl).frames]
    by_topic: dict[str, list] = {}
    for topic, _, msg in recorded(recording):
        by_topic.setdefault(topic, []).append(msg)
    assert counts[NODE + "depth/image"] == 0 and counts[NODE + "depth/camera_info"] == 0
    for name in ("masks", "affordance", "affordance/color", "depth/relative", "overlay"):
        msgs = by_topic[NODE + name]
        assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in msgs] == stamps, name
        assert all((m.height, m.width, m.header.frame_id) == (512, 512, topics.FRAME_ID) for m in msgs), name
    assert [
        (m.markers[0].header.stamp.sec, m.markers[0].header.stamp.nanosec) for m in by_topic[NODE + "markers"]
    ] == stamps
    for name in ("interactions/json", "evaluation"):
        assert [tuple(json.loads(m.data)["stamp"].values()) for m in by_topic[NODE + name]] == stamps, name
    typed = by_topic[NODE + "interactions"]  # threedoi_msgs/InteractionArray, decoded from the schema in the bag
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in typed] == stamps and all(
        len(m.interactions) == 4 for m in typed
    )
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in by_topic[NODE + "overlay/compressed"]] == stamps
    log = [json.loads(m.data) for m in by_topic[topics.REPLAY_LOG]]
    assert [e["image"] for e in log] == ["dishwasher_000000.png", "oven_000000.png"] and all(
        e["latency_s"] > 0 for e in log
    )


def direct_scorer(bag: Path) -> Scorer:
    """The same frames through the Predictor in this process, no ROS in between."""
    inputs = read_input_bag(bag)
    predictor = Predictor.open("synthetic:tiny", precision="fp32")
    scorer = Scorer(inputs.dataset)
    frames = {f.stamp: f for f in inputs.frames}
    for pixels in frame_pixels(inputs, set(frames)):
        frame = frames[pixels.stamp]
        predictor.set_image(pixels.rgb)
        answers = predictor.predict(np.array(frame.points))
        scorer.add(
            frame.truth.annotation,
            ImagePrediction.from_query_results(answers, predictor.depth),
            pixels.depth_m,
            pixels.rgb,
        )
    return scorer


def test_scores_from_the_recording_equal_the_predictors_own(first_run, whirl):
    _, out, _ = first_run
    direct = direct_scorer(whirl)
    assert scores(results(out)) == json.loads(json.dumps(direct.table().to_json()))
    from_bag = score_recording(out / "recording", read_input_bag(whirl)).scorer
    assert from_bag.instances == direct.instances and from_bag.images == direct.images
    with open(out / "per_instance.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["image"], int(r["index"])) for r in rows] == [(r.image, r.index) for r in direct.instances]


def test_a_second_replay_in_real_time_gives_the_same_scores(first_run, whirl, tmp_path):
    _, out, _ = first_run
    done = threedoi(eval_args(whirl, tmp_path / "again", "--rate", "realtime"), domain_env())
    assert done.returncode == 0, done.stdout + done.stderr
    assert scores(results(tmp_path / "again")) == scores(results(out))
    first = {m.data: None for t, _, m in recorded(out / "recording") if t == NODE + "evaluation"}
    again = [m.data for t, _, m in recorded(tmp_path / "again" / "recording") if t == NODE + "evaluation"]
    for text in again:  # every answer, array for array
        _, _, prediction = parse_evaluation(text)
        assert any(_same(prediction, parse_evaluation(other)[2]) for other in first)


def _same(a: ImagePrediction, b: ImagePrediction) -> bool:
    return np.array_equal(a.depth, b.depth) and all(
        np.array_equal(x.mask, y.mask)
        and np.array_equal(x.affordance, y.affordance)
        and np.array_equal(x.axis_params, y.axis_params)
        for x, y in zip(a.instances, b.instances)
    )


def test_bag_score_rescores_a_recording_without_replaying(first_run, whirl, tmp_path):
    _, out, _ = first_run
    done = threedoi(
        [
            "bag",
            "score",
            str(out / "recording"),
            str(whirl),
            "--out",
            str(tmp_path / "scored"),
            "--protocol",
            "authors",
        ],
        domain_env(),
    )
    assert done.returncode == 0, done.stderr
    assert "scored 2 of 2 frames" in done.stdout
    doc = results(tmp_path / "scored")
    assert doc["complete"] is True and doc["protocol"] == "authors" and doc["latency"]["frames"] == 2
    first = results(out)
    assert {k: v for k, v in doc["columns"].items() if k != "rigid"} == {
        k: v for k, v in first["columns"].items() if k != "rigid"
    }
    # The authors' rigidity counts every instance with a movable label (8), ours only rigid labels (6).
    assert doc["columns"]["rigid"]["count"] == 8 and first["columns"]["rigid"]["count"] == 6


def test_a_frame_the_node_does_not_answer_is_a_miss_not_a_hang(whirl, tmp_path):
    def wrong_camera(topic: str, msg, log_time: int):
        if topic == topics.CAMERA_INFO and msg.header.stamp.sec == read_input_bag(whirl).frames[1].stamp[0]:
            msg.width, msg.height = 1280, 720  # not the image's aspect: the node refuses to answer this frame
        return msg

    bag = rewrite_bag(whirl, tmp_path / "bag", wrong_camera)
    started = time.monotonic()
    done = threedoi(eval_args(bag, tmp_path / "out", "--timeout", "15"), domain_env())  # the answered frame within it
    assert time.monotonic() - started < 600  # ends: the node's silence on one frame is waited out, not forever
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(
        "threedoi bag: error: the run is INCOMPLETE: 1 of 2 frames have no answer in the recording: oven_000000.png"
    )
    assert "replayed 2 frames: 1 answered, 1 missed" in done.stdout
    doc = results(tmp_path / "out")
    assert doc["complete"] is False and doc["latency"]["misses"] == 1 and doc["images"] == 1
    assert any("1 of 2 frames got no answer from the node" in p for p in doc["problems"])
    assert any(p.startswith("the node said: ") and "camera info is for 1280x720 images" in p for p in doc["problems"])
    assert "(INCOMPLETE)" in (tmp_path / "out" / "report.md").read_text().splitlines()[0]


def test_a_bag_of_own_images_is_replayed_and_recorded_without_scores(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "kitchen.png").write_bytes(
        (Path(__file__).parent / "data" / "images" / "taskonomy_wando_point_156_view_3_domain_rgb.png").read_bytes()
    )
    packed = threedoi(
        ["bag", "pack-images", str(folder), "--point", "100,200", "--point", "300,400", "--out", str(tmp_path / "bag")],
        domain_env(),
    )
    assert packed.returncode == 0, packed.stderr
    done = threedoi(eval_args(tmp_path / "bag", tmp_path / "out"), domain_env())
    assert done.returncode == 0, done.stdout + done.stderr
    assert "replayed 1 frames: 1 answered, 0 missed" in done.stdout and "nothing scored" in done.stdout
    assert not (tmp_path / "out" / "report.md").exists()
    (answer,) = [m for t, _, m in recorded(tmp_path / "out" / "recording") if t == NODE + "interactions/json"]
    assert [q["point"] for q in json.loads(answer.data)["queries"]] == [[100.0, 200.0], [300.0, 400.0]]


def test_an_unreachable_node_ends_with_one_line_and_nothing_written(whirl, tmp_path):
    env = domain_env()
    done = threedoi(eval_args(whirl, tmp_path / "out", "--attach", "--startup-timeout", "2"), env)
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert (
        f"no node /interaction_node found in ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']} within 2 s" in line
        and "publish.evaluation:=true" in line
    )
    assert not (tmp_path / "out").exists()


def test_a_node_that_cannot_start_is_reported(whirl, tmp_path):
    broken = tmp_path / "broken.pth"
    broken.write_bytes(b"not a checkpoint")
    done = threedoi(
        ["bag", "eval", str(whirl), "--checkpoint", str(broken), "--out", str(tmp_path / "out")], domain_env()
    )
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert "the node could not start: /interaction_node exited with status 1" in line and "broken.pth" in line
    assert not (tmp_path / "out").exists()


def test_a_terminated_eval_stops_its_node_and_leaves_no_recording(whirl, tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "threedoi_ros.cli", *eval_args(whirl, tmp_path / "out")],
        env=domain_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.monotonic() + 60
    while not (node := children.read_text().split()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert node, "the harness did not start a node"
    time.sleep(3)  # the node is up and answering
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert not Path(f"/proc/{node[0]}").exists()  # stopped, not orphaned
    assert not (tmp_path / "out" / "recording").exists() and not list((tmp_path / "out").glob(".recording*"))


def test_attaching_to_a_running_node(first_run, whirl, tmp_path):
    env = domain_env()
    remaps = {
        "image/compressed": topics.COMPRESSED_IMAGE,
        "camera_info": topics.CAMERA_INFO,
        "query_points": topics.QUERY_POINTS,
    }
    base = {
        "checkpoint": "synthetic:tiny",
        "precision": "fp32",
        "image_reliability": "reliable",
        "image_transport": "compressed",
    }

    node = NodeProcess(base, remaps, env=env)  # without ~/evaluation
    try:
        done = threedoi(eval_args(whirl, tmp_path / "refused", "--attach", "--startup-timeout", "30"), env)
    finally:
        node.stop()
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert "does not publish /interaction_node/evaluation: restart it with -p publish.evaluation:=true" in line
    assert not (tmp_path / "refused").exists()

    node = NodeProcess(base | {"publish.evaluation": True}, remaps, env=env)
    try:
        done = threedoi(
            eval_args(
                whirl,
                tmp_path / "attached",
                "--attach",
                "--limit",
                "1",
                "--record",
                "evaluation",
                "--startup-timeout",
                "30",
            ),
            env,
        )
        assert node.running()  # the harness leaves a node it did not start alone
    finally:
        node.stop()
    assert done.returncode == 0, done.stdout + done.stderr
    doc = results(tmp_path / "attached")
    assert doc["complete"] is False and doc["problems"] == ["only 1 of the bag's 2 frames were replayed (--limit)"]
    assert (
        doc["versions"]["node"] == "/interaction_node (attached)"
        and doc["versions"]["node checkpoint"] == "synthetic:tiny"
    )
    counts = {t for t, _, _ in recorded(tmp_path / "attached" / "recording")}
    assert counts == {NODE + "evaluation", topics.REPLAY_LOG}
    _, out, _ = first_run
    with (
        open(out / "per_instance.csv", newline="") as f,
        open(tmp_path / "attached" / "per_instance.csv", newline="") as g,
    ):
        first_frame = [r for r in csv.DictReader(f) if r["image"] == "dishwasher_000000.png"]
        assert list(csv.DictReader(g)) == first_frame
