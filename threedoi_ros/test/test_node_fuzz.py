"""Malformed messages over DDS to the running node (issue 24): a few hundred on every input, drawn
from a seeded generator, then one valid image and click. The node must still be alive, have logged
every kind of problem with its reason, have counted each bad message, hold no more memory than
the bound below, and answer the click.

Memory bound: no malformed message is kept (the caches take only decoded frames), so after the
flood the node holds what it held before plus allocator slack; the largest message sent is
RAW_LIMIT bytes, and the bound allows a few dozen of them."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from geometry_msgs.msg import Point, Point32, PointStamped, PolygonStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String

from msg_adapters.image import array_to_image, rgb_to_compressed

from conftest import PHOTOS, load_rgb
from ros_helpers import JSON, Client, answered, diagnostic, header, running_node, seen_frames, wait_ready

pytestmark = pytest.mark.ros

PHOTO = np.ascontiguousarray(load_rgb(next(p for p in PHOTOS if p.name.startswith("AR_0Mi")))[:360, :640])
RAW_LIMIT = 1 << 20  # bytes of data in the largest malformed message
RSS_BOUND_MIB = 64.0
UINT32 = 2**32 - 1


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for process {pid}")


def bad_images(rng: np.random.Generator, n: int) -> Iterator[tuple[Image, str]]:
    """Image messages that are each wrong in one way, with the reason the node must log."""
    for i in range(n):
        width, height = int(rng.integers(1, 700)), int(rng.integers(1, 700))
        kind = i % 5
        if kind == 0:
            encoding = str(rng.choice(["yuv422", "rgb16", "", "RGB8", "bgr8 ", "16UC1"]))
            yield Image(encoding=encoding, width=4, height=4, step=12, data=bytes(48)), "unsupported image encoding"
        elif kind == 1:
            length = int(rng.integers(0, min(width * height * 3, RAW_LIMIT)))
            msg = Image(encoding="rgb8", width=width, height=height, step=width * 3, data=bytes(length))
            yield msg, "truncated or padded"
        elif kind == 2:
            step = int(rng.integers(0, width * 3))
            msg = Image(encoding="bgr8", width=width, height=height, step=step, data=bytes(step * height))
            yield msg, "is less than width x pixel size"
        elif kind == 3:
            yield Image(encoding="rgb8", width=0, height=height, step=0, data=b""), "image is empty"
        else:
            msg = Image(encoding="rgb8", width=UINT32, height=int(rng.integers(5, UINT32)), step=UINT32, data=b"")
            yield msg, "pixels allowed"


def bad_depths(rng: np.random.Generator, n: int) -> Iterator[tuple[Image, str]]:
    for i in range(n):
        width, height = int(rng.integers(1, 500)), int(rng.integers(1, 500))
        if i % 3 == 0:
            yield Image(encoding="mono16", width=2, height=2, step=4, data=bytes(8)), "unsupported depth encoding"
        elif i % 3 == 1:
            length = int(rng.integers(0, min(width * height * 2, RAW_LIMIT)))
            msg = Image(encoding="16UC1", width=width, height=height, step=width * 2, data=bytes(length))
            yield msg, "truncated or padded"
        else:
            yield Image(encoding="32FC1", width=UINT32, height=UINT32, step=UINT32, data=b""), "pixels allowed"


def bad_camera_infos(rng: np.random.Generator, n: int) -> Iterator[tuple[CameraInfo, str]]:
    for i in range(n):
        k = [900.0, 0.0, 640.0, 0.0, 900.0, 360.0, 0.0, 0.0, 1.0]
        msg = CameraInfo(width=1280, height=720)
        if i % 4 == 0:
            msg.k, reason = [0.0] * 9, "K is all zero"
        elif i % 4 == 1:
            k[int(rng.choice([0, 2, 4, 5]))] = float(rng.choice([np.nan, np.inf, -np.inf]))
            msg.k, reason = k, "non-finite entries"
        elif i % 4 == 2:
            k[0] = -float(rng.uniform(1, 1e6))
            msg.k, reason = k, "focal lengths must be positive"
        else:
            msg.k, msg.width, reason = k, 0, "camera info has no image size"
        yield msg, reason


def bad_clicks(rng: np.random.Generator, n: int) -> Iterator[tuple[Point, str]]:
    for _ in range(n):
        x, y = (float(v) for v in rng.choice([np.nan, np.inf, -np.inf, 1.0], size=2))
        yield Point(x=x, y=np.nan if np.isfinite(x) and np.isfinite(y) else y), "not finite"


def bad_polygons(rng: np.random.Generator, n: int) -> Iterator[tuple[PolygonStamped, str]]:
    for i in range(n):
        msg = PolygonStamped()
        if i % 3 == 0:
            yield msg, "has no points"
        elif i % 3 == 1:
            msg.polygon.points = [Point32(x=1.0, y=1.0)] * int(rng.integers(33, 5000))
            yield msg, "queries allowed per message"
        else:
            points = [Point32(x=float(rng.uniform(0, 600)), y=float(rng.uniform(0, 300))) for _ in range(5)]
            points[int(rng.integers(0, 5))] = Point32(x=float("nan"), y=1.0)
            msg.polygon.points = points
            yield msg, "not finite"


def bad_stamped(rng: np.random.Generator, n: int) -> Iterator[tuple[PointStamped, str]]:
    for _ in range(n):
        yield PointStamped(point=Point(x=float(rng.choice([np.nan, np.inf])), y=2.0)), "not finite"


@contextlib.contextmanager
def fuzzed_node(**params: object) -> Iterator[tuple[object, Client]]:
    """A running node with a listener to the JSON answers; it must outlive the test."""
    with running_node(**params) as (node, client):
        client.collect(String, JSON)
        yield node, client
        assert node.running(), node.output()


def _flood(client, publishers: dict[str, object], messages: dict[str, list]) -> set[str]:
    """Send every message, interleaved across the inputs and paced a little (a reliable writer's
    history still overwrites what a busy reader has not taken: some may be lost, as on a robot);
    the reasons the node must log for those it receives."""
    reasons: set[str] = set()
    for i in range(max(len(m) for m in messages.values())):
        for topic, batch in messages.items():
            if i < len(batch):
                msg, reason = batch[i]
                publishers[topic].publish(msg)
                reasons.add(reason)
        client.spin_for(0.02)
    client.spin_for(2.0)  # what is in flight arrives
    return reasons


RECEIVED = ("frames in", "depth images in", "camera infos in", "queries in")


def _every_received_message_counted_bad(node, client, valid: int) -> None:
    """Each message the node took in since the start, but the `valid` ones, counted as bad."""

    def counted() -> bool:
        received = sum(diagnostic(client, key) for key in RECEIVED)
        return received > valid and diagnostic(client, "bad messages") == received - valid

    assert client.spin_until(counted, 120), node.output()[-4000:]


def _answers_after_the_flood(node, client, image_pub, image_msg, clicks, answers_before: int) -> None:
    seen = diagnostic(client, "frames in")  # current: every bad message has been counted
    image_pub.publish(image_msg)
    assert client.spin_until(lambda: diagnostic(client, "frames in") > seen, 30)
    clicks.publish(Point(x=320.0, y=180.0))
    doc = answered(client, answers_before + 1, timeout=120)[-1]
    assert doc["image"]["width"] == PHOTO.shape[1]


def test_hundreds_of_malformed_messages_on_every_input_leave_the_node_serving():
    rng = np.random.default_rng(24)
    messages = {
        "/image": list(bad_images(rng, 100)),
        "/depth": list(bad_depths(rng, 60)),
        "/camera_info": list(bad_camera_infos(rng, 60)),
        "/query_point": list(bad_clicks(rng, 60)),
        "/query_points": list(bad_polygons(rng, 60)),
        "/query_point_stamped": list(bad_stamped(rng, 40)),
    }
    types = {"/image": Image, "/depth": Image, "/camera_info": CameraInfo, "/query_point": Point,
             "/query_points": PolygonStamped, "/query_point_stamped": PointStamped}  # fmt: skip
    with fuzzed_node() as (node, client):
        publishers = {topic: client.publisher(kind, topic) for topic, kind in types.items()}
        wait_ready(node, client, publishers["/image"])
        good = array_to_image(PHOTO, "rgb8", header(1), Image)
        publishers["/image"].publish(good)
        seen_frames(client, 1)
        publishers["/query_point"].publish(Point(x=100.0, y=100.0))
        answered(client, 1, timeout=120)
        client.spin_for(1.0)
        before = _rss_mib(node.pid)
        reasons = _flood(client, publishers, messages)
        _every_received_message_counted_bad(node, client, valid=2)
        _answers_after_the_flood(node, client, publishers["/image"], good, publishers["/query_point"], 1)
        grown = _rss_mib(node.pid) - before
        assert grown < RSS_BOUND_MIB, f"RSS grew by {grown:.0f} MiB"
        assert not [r for r in reasons if r not in node.output()], node.output()[-4000:]


def test_corrupt_compressed_images_are_logged_and_skipped():
    rng = np.random.default_rng(25)
    real = cv2.imencode(".jpg", PHOTO)[1].tobytes()
    batch: list[tuple[CompressedImage, str]] = []
    for i in range(120):
        if i % 4 == 0:
            batch.append(
                (CompressedImage(format="jpeg", data=real[: int(rng.integers(1, len(real) - 200))]), "truncated")
            )
        elif i % 4 == 1:
            batch.append(
                (CompressedImage(format="jpeg", data=rng.bytes(int(rng.integers(1, 2000)))), "compressed image")
            )
        elif i % 4 == 2:
            batch.append((CompressedImage(format="tiff", data=real), "unsupported compressed format"))
        else:
            big = cv2.imencode(".png", np.zeros((5000, 4000), np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9])[1]
            batch.append((CompressedImage(format="png", data=big.tobytes()), "pixels allowed"))
    with fuzzed_node(image_transport="compressed") as (node, client):
        images = client.publisher(CompressedImage, "/image/compressed")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        reasons = _flood(client, {"/image/compressed": images}, {"/image/compressed": batch})
        _every_received_message_counted_bad(node, client, valid=0)
        good = rgb_to_compressed(PHOTO, "jpeg", header(2), CompressedImage)
        _answers_after_the_flood(node, client, images, good, clicks, 0)
        assert not [r for r in reasons if r not in node.output()], node.output()[-4000:]
