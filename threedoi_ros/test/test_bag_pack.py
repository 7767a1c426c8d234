"""`threedoi bag pack` / `pack-images`: the shipped mini datasets in the authors' layout packed into
rosbag2 MCAP bags, read back with rosbags and with the independent `mcap` + `mcap-ros2-support`
decoder, every message checked against the dataset it came from."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from bags import topics
from bags.bagfile import BagError
from bags.content import parse_description
from bags.pack import START_NS, PackRefused, pack_images, pack_split
from threedoi_ros.dataset import load_split, parse_entry
from threedoi_ros.geometry import Intrinsics

from bag_helpers import DATA, TYPESTORE, demo_root, plain_env, threedoi

INTERVAL_S = 0.5
FRAME_OFFSETS = {
    topics.CAMERA_INFO: 0,
    topics.IMAGE: 1,
    topics.COMPRESSED_IMAGE: 1,
    topics.DEPTH_GROUND_TRUTH: 2,
    topics.GROUND_TRUTH: 3,
    topics.QUERY_POINTS: 4,
}


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return demo_root(tmp_path_factory.mktemp("datasets"))


@pytest.fixture(scope="module")
def bags(root, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("bags")
    split = load_split(root, "3doi_v1", "test")
    return {
        "raw": pack_split(split, out / "raw", interval_s=INTERVAL_S).path,
        "compressed": pack_split(split, out / "compressed", compressed=True, interval_s=INTERVAL_S).path,
    }


def rosbags_messages(bag: Path) -> list[tuple[str, int, object]]:
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        return [(c.topic, t, reader.deserialize(d, c.msgtype)) for c, t, d in reader.messages()]


def mcap_messages(bag: Path) -> list[tuple[str, int, object]]:
    """The independent reader: mcap's own parser and mcap-ros2-support's CDR decoder (schemas from the file)."""
    (path,) = bag.glob("*.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (channel.topic, message.log_time, decoded)
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True)
        ]


READERS = {"rosbags": rosbags_messages, "mcap": mcap_messages}


def as_bytes(data: object) -> bytes:
    return data.tobytes() if isinstance(data, np.ndarray) else bytes(data)


def check_frame(frame_msgs: dict[str, object], image, index: int, compressed: bool) -> None:
    rgb = image.read_rgb()
    height, width = rgb.shape[:2]
    stamp_ns = START_NS + index * int(INTERVAL_S * 1e9)
    for topic, msg in frame_msgs.items():
        if topic != topics.GROUND_TRUTH:
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp_ns, 10**9), topic
            assert msg.header.frame_id == topics.FRAME_ID, topic

    if compressed:
        msg = frame_msgs[topics.COMPRESSED_IMAGE]
        assert as_bytes(msg.data) == image.path.read_bytes()  # the file's own bytes, untouched
        assert msg.format == ("png" if image.path.suffix == ".png" else "jpeg")
    else:
        msg = frame_msgs[topics.IMAGE]
        assert (msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian) == (
            "rgb8",
            height,
            width,
            3 * width,
            0,
        )
        assert as_bytes(msg.data) == rgb.tobytes()

    depth = image.read_depth()
    info = frame_msgs[topics.CAMERA_INFO]
    expected = (
        Intrinsics.default(width, height, hfov_rad=depth.fov_rad)
        if depth is not None
        else Intrinsics.default(width, height)
    )
    assert (info.width, info.height, info.distortion_model) == (width, height, "plumb_bob")
    np.testing.assert_allclose(np.asarray(info.k), [expected.fx, 0, expected.cx, 0, expected.fy, expected.cy, 0, 0, 1])
    np.testing.assert_allclose(
        np.asarray(info.p), [expected.fx, 0, expected.cx, 0, 0, expected.fy, expected.cy, 0, 0, 0, 1, 0]
    )
    np.testing.assert_allclose(np.asarray(info.d), 0)

    points = [(p.x, p.y) for p in frame_msgs[topics.QUERY_POINTS].polygon.points]
    wanted = [inst.query_pixel((height, width)) for inst in image.annotation.instances]
    np.testing.assert_allclose(points, wanted, atol=1e-4)
    # Each pixel is what the Predictor turns into the authors' integer model-frame point.
    for (x, y), inst in zip(points, image.annotation.instances):
        assert (int(x * 1024 / width), int(y * 768 / height)) == inst.model_point

    doc = json.loads(frame_msgs[topics.GROUND_TRUTH].data)
    assert parse_entry(doc, 0) == image.annotation
    assert (doc["index"], doc["dataset"], doc["split"], doc["image"]) == (
        index,
        "3doi_v1",
        "test",
        {"width": width, "height": height},
    )
    assert doc["stamp"] == {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}
    assert doc["camera"] == ("point_info" if depth is not None else "default")
    assert doc["depth"] == (depth is not None)
    np.testing.assert_allclose(doc["query_points"], points, atol=1e-4)

    if depth is None:
        assert topics.DEPTH_GROUND_TRUTH not in frame_msgs
        return
    msg = frame_msgs[topics.DEPTH_GROUND_TRUTH]
    assert (msg.encoding, msg.height, msg.width, msg.step) == ("32FC1", height, width, 4 * width)
    metres = np.frombuffer(as_bytes(msg.data), dtype=np.float32).reshape(height, width)
    valid = depth.metres > 0
    assert valid.any() and (~valid).any()
    np.testing.assert_array_equal(metres[valid], depth.metres[valid])
    assert np.isnan(metres[~valid]).all()


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("kind", ["raw", "compressed"])
def test_every_message_round_trips(root, bags, reader, kind):
    split = load_split(root, "3doi_v1", "test")
    messages = READERS[reader](bags[kind])
    image_topic = topics.COMPRESSED_IMAGE if kind == "compressed" else topics.IMAGE
    *frame_part, (last_topic, last_time, last_msg) = messages
    assert last_topic == topics.DESCRIPTION and last_time == START_NS + len(split.images) * int(INTERVAL_S * 1e9)
    description = parse_description(last_msg.data)
    assert (
        description.dataset,
        description.split,
        description.frames,
        description.skipped,
        description.ground_truth,
    ) == ("3doi_v1", "test", 6, (), True)

    frames: dict[int, dict[str, object]] = {}
    for topic, log_time, msg in frame_part:
        index, offset = divmod(log_time - START_NS, int(INTERVAL_S * 1e9))
        assert offset == FRAME_OFFSETS[topic], topic  # fixed interval, fixed order inside a frame
        assert topic not in frames.setdefault(index, {})
        frames[index][topic] = msg
    assert sorted(frames) == list(range(len(split.images)))
    for index, image in enumerate(split.images):
        expected = {topics.CAMERA_INFO, image_topic, topics.QUERY_POINTS, topics.GROUND_TRUTH} | (
            {topics.DEPTH_GROUND_TRUTH} if image.depth_files else set()
        )
        assert set(frames[index]) == expected, image.name
        check_frame(frames[index], image, index, compressed=kind == "compressed")


def test_metadata_is_what_ros2_bag_info_reads(bags):
    bag = bags["raw"]
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["raw.mcap"] and (bag / "raw.mcap").is_file()
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts == {
        topics.CAMERA_INFO: 6,
        topics.IMAGE: 6,
        topics.QUERY_POINTS: 6,
        topics.GROUND_TRUTH: 6,
        topics.DEPTH_GROUND_TRUTH: 2,
        topics.DESCRIPTION: 1,
    }
    assert info["message_count"] == sum(counts.values()) == info["files"][0]["message_count"]
    assert info["starting_time"]["nanoseconds_since_epoch"] == START_NS
    assert info["duration"]["nanoseconds"] == 6 * int(INTERVAL_S * 1e9)
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        assert meta["type"] == topics.TYPES[meta["name"]] and meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == TYPESTORE.hash_rihs01(meta["type"])
        (qos,) = meta["offered_qos_profiles"]  # v9 stores a list of mappings (v8 a YAML string)
        assert qos["reliability"] == "reliable" and qos["history"] == "keep_last"
        assert qos["durability"] == ("transient_local" if meta["name"] == topics.DESCRIPTION else "volatile")
        assert set(qos) == {
            "history",
            "depth",
            "reliability",
            "durability",
            "deadline",
            "lifespan",
            "liveliness",
            "liveliness_lease_duration",
            "avoid_ros_namespace_conventions",
        }


def test_mcap_has_the_ros2_profile_schemas_qos_and_message_indexes(bags):
    (path,) = bags["raw"].glob("*.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == 27
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            topics.TYPES[c.topic]: "ros2msg" for c in summary.channels.values()
        }
        for channel in summary.channels.values():
            assert (
                channel.message_encoding == "cdr"
                and summary.schemas[channel.schema_id].name == topics.TYPES[channel.topic]
            )
            assert "reliability: reliable" in channel.metadata["offered_qos_profiles"]
        assert summary.chunk_indexes and all(
            c.message_index_offsets and c.message_index_length > 0 for c in summary.chunk_indexes
        )
        indexed = sum(len(c.message_index_offsets) for c in summary.chunk_indexes)
        assert indexed >= len(summary.channels)
        log_times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
    assert log_times == sorted(log_times)  # written in time order, so the indexes are in time order


def test_packing_is_deterministic(root, tmp_path, bags):
    again = pack_split(load_split(root, "3doi_v1", "test"), tmp_path / "raw", interval_s=INTERVAL_S).path
    assert (again / "raw.mcap").read_bytes() == (bags["raw"] / "raw.mcap").read_bytes()
    assert (again / "metadata.yaml").read_text() == (bags["raw"] / "metadata.yaml").read_text()


def test_an_existing_output_is_never_overwritten(root, bags):
    before = (bags["raw"] / "raw.mcap").stat().st_mtime_ns
    with pytest.raises(BagError, match="exists already"):
        pack_split(load_split(root, "3doi_v1", "test"), bags["raw"])
    assert (bags["raw"] / "raw.mcap").stat().st_mtime_ns == before


@pytest.fixture(scope="module")
def bad_root(tmp_path_factory) -> Path:
    """Beside the whirl split: `whirl_bad` with four bad entries among three good ones (an unknown
    label, a malformed instance, a missing image, an image that cannot be decoded) and
    `whirl_broken`, whose only fault (the undecodable image) shows only when the image is read."""
    root = demo_root(tmp_path_factory.mktemp("bad"))
    good = torch.load(root / "whirl" / "data_test.pt", weights_only=True)
    folder = root / "whirl_images"
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    shutil.copy(folder / good[0]["img_name"], folder / "third.png")
    unknown = {"img_name": "unknown.png", "instances": [dict(good[0]["instances"][0], movable="three_hands")]}
    malformed = {"img_name": "malformed.png", "instances": [{"movable": "one_hand"}]}
    missing = {"img_name": "missing.png", "instances": good[0]["instances"]}
    broken = {"img_name": "broken.png", "instances": good[1]["instances"]}
    third = {"img_name": "third.png", "instances": good[0]["instances"]}
    for name, entries in (
        ("whirl_bad", [good[0], unknown, malformed, good[1], missing, broken, third]),
        ("whirl_broken", [good[0], broken]),
    ):
        (root / name).mkdir()
        torch.save(entries, root / name / "data_test.pt")
    return root


def test_bad_data_refuses_the_whole_split_naming_the_images(bad_root, tmp_path):
    split = load_split(bad_root, "whirl_bad", "test", skip_bad=True)
    with pytest.raises(PackRefused) as refused:
        pack_split(split, tmp_path / "out")
    assert (
        "3 bad entries in whirl_bad/test" in str(refused.value)
        and "unknown.png" in str(refused.value)
        and "--skip-bad" in str(refused.value)
    )
    assert [p.split(":")[0] for p in refused.value.problems] == [
        "unknown.png instance 0",
        "malformed.png instance 0",
        "missing.png",
    ]
    assert "three_hands" in refused.value.problems[0] and "keypoint" in refused.value.problems[1]
    assert list(tmp_path.iterdir()) == []  # nothing written, not even a partial folder

    # An image that only fails when it is read (the loader cannot know) refuses the split too.
    with pytest.raises(PackRefused, match="broken.png: truncated PNG"):
        pack_split(load_split(bad_root, "whirl_broken", "test"), tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_skip_bad_packs_the_rest_and_says_what_was_left_out(bad_root, tmp_path):
    result = pack_split(load_split(bad_root, "whirl_bad", "test", skip_bad=True), tmp_path / "out", skip_bad=True)
    assert result.frames == 3
    assert [s.split(":")[0] for s in result.skipped] == [
        "unknown.png instance 0",
        "malformed.png instance 0",
        "missing.png",
        "broken.png",
    ]
    messages = rosbags_messages(result.path)
    names = [json.loads(m.data)["img_name"] for t, _, m in messages if t == topics.GROUND_TRUTH]
    assert names == ["dishwasher_000000.png", "oven_000000.png", "third.png"]
    description = parse_description(messages[-1][2].data)
    assert description.frames == 3 and description.skipped == result.skipped


def test_pack_command_line(root, bad_root, tmp_path):
    env = plain_env()
    done = threedoi(
        ["bag", "pack", str(root), "--dataset", "whirl", "--split", "test", "--out", str(tmp_path / "whirl")], env
    )
    assert done.returncode == 0, done.stderr
    assert "wrote" in done.stdout and "2 frames" in done.stdout and topics.IMAGE in done.stdout
    assert {t for t, _, _ in mcap_messages(tmp_path / "whirl")} == {
        topics.CAMERA_INFO,
        topics.IMAGE,
        topics.QUERY_POINTS,
        topics.GROUND_TRUTH,
        topics.DESCRIPTION,
    }

    refused = threedoi(["bag", "pack", str(bad_root), "--dataset", "whirl_bad", "--out", str(tmp_path / "bad")], env)
    lines = refused.stderr.strip().splitlines()
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert lines[-1].startswith("threedoi bag: error: 3 bad entries in whirl_bad/test") and len(lines) == 4
    assert all(line.startswith("bad: ") for line in lines[:-1])
    assert not (tmp_path / "bad").exists()

    skipped = threedoi(
        [
            "bag",
            "pack",
            str(bad_root),
            "--dataset",
            "whirl_bad",
            "--out",
            str(tmp_path / "bad"),
            "--skip-bad",
            "--interval",
            "0.1",
        ],
        env,
    )
    assert skipped.returncode == 0, skipped.stderr
    assert skipped.stderr.count("warning: left out") == 4 and "3 frames, 4 left out" in skipped.stdout
    times = [log_time for t, log_time, _ in rosbags_messages(tmp_path / "bad") if t == topics.QUERY_POINTS]
    assert np.diff(times).tolist() == [100_000_000, 100_000_000]

    missing = threedoi(
        ["bag", "pack", str(tmp_path / "nowhere"), "--dataset", "whirl", "--out", str(tmp_path / "x")], env
    )
    assert (
        missing.returncode == 1
        and missing.stderr.strip().count("\n") == 0
        and "data_test.pt not found" in missing.stderr
    )


def test_pack_images_without_ground_truth(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    shutil.copy(DATA / "images" / "AR_0Mi_dDnmF2Y_6_2610_15.jpg", folder / "a.jpg")  # 1280 x 720
    shutil.copy(DATA / "images" / "taskonomy_wando_point_156_view_3_domain_rgb.png", folder / "b.png")  # 512 x 512
    (folder / "notes.txt").write_text("not an image")
    points = [(100.0, 200.0), (400.5, 300.25)]
    result = pack_images(folder, points, tmp_path / "bag", compressed=True)
    assert result.frames == 2 and topics.GROUND_TRUTH not in result.counts
    messages = mcap_messages(result.path)
    images = [m for t, _, m in messages if t == topics.COMPRESSED_IMAGE]
    assert [as_bytes(m.data) for m in images] == [(folder / "a.jpg").read_bytes(), (folder / "b.png").read_bytes()]
    assert [m.format for m in images] == ["jpeg", "png"]
    for _, _, m in (x for x in messages if x[0] == topics.QUERY_POINTS):
        assert [(p.x, p.y) for p in m.polygon.points] == points
    infos = [m for t, _, m in messages if t == topics.CAMERA_INFO]
    assert [(m.width, m.height) for m in infos] == [(1280, 720), (512, 512)]
    assert infos[0].k[0] == pytest.approx(640 / math.tan(0.5))  # the authors' default 1 rad field of view
    assert parse_description(messages[-1][2].data).ground_truth is False

    with pytest.raises(PackRefused, match="b.png: query point 600,10 lies outside the 512x512 image"):
        pack_images(folder, [(600.0, 10.0)], tmp_path / "outside")
    assert not (tmp_path / "outside").exists()


def test_pack_images_uses_a_camera_calibration(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    shutil.copy(DATA / "images" / "AR_4ftr44oANPU_34_900_35.jpg", folder / "a.jpg")
    calibration = tmp_path / "camera.yaml"
    calibration.write_text(
        yaml.safe_dump(
            {
                "image_width": 1280,
                "image_height": 720,
                "camera_matrix": {"rows": 3, "cols": 3, "data": [900.0, 0, 640, 0, 910.0, 360, 0, 0, 1]},
            }
        )
    )
    done = threedoi(
        [
            "bag",
            "pack-images",
            str(folder),
            "--point",
            "10,20",
            "--point",
            "30,40",
            "--camera-info",
            str(calibration),
            "--out",
            str(tmp_path / "bag"),
        ],
        plain_env(),
    )
    assert done.returncode == 0, done.stderr
    (info,) = [m for t, _, m in rosbags_messages(tmp_path / "bag") if t == topics.CAMERA_INFO]
    assert list(info.k) == [900.0, 0, 640, 0, 910.0, 360, 0, 0, 1]
    rgb = cv2.imread(str(folder / "a.jpg"))
    (image,) = [m for t, _, m in rosbags_messages(tmp_path / "bag") if t == topics.IMAGE]
    assert image.data.tobytes() == cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB).tobytes()
