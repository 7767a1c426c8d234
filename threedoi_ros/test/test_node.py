"""The interaction node as a separate process, started from the colcon install as `ros2 run`
would, talking over Fast DDS: real photos in, every output checked."""

from __future__ import annotations

import contextlib
import json
import re
import time
from collections.abc import Iterator

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, Point32, PointStamped, PolygonStamped
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header, String
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.image import array_to_image, rgb_to_compressed
from nodes.launcher import NodeProcess
from ros_helpers import Client, install_env, new_domain_id

from conftest import PHOTOS, load_rgb

pytestmark = pytest.mark.ros

PHOTO = load_rgb(next(p for p in PHOTOS if p.name.startswith("AR_0Mi")))  # 1280 x 720
FRAME = "camera_color_optical_frame"
BASE = {"checkpoint": "synthetic:tiny", "precision": "fp32", "image_reliability": "reliable", "diagnostics_period": 0.5}
OUT = "/interaction_node/"


def header(sec: int, nanosec: int = 0) -> Header:
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=FRAME)


def interactions_for(client: Client) -> list[dict]:
    return [json.loads(m.data) for m in client.received.get(OUT + "interactions", [])]


@contextlib.contextmanager
def running_node(**params: object) -> Iterator[tuple[NodeProcess, Client]]:
    domain = new_domain_id()
    env = install_env() | {"ROS_DOMAIN_ID": str(domain)}
    node = NodeProcess(BASE | params, env=env)
    client = Client(domain)
    client.collect(DiagnosticArray, "/diagnostics")
    try:
        yield node, client
    finally:
        client.close()
        node.stop()


def wait_ready(node: NodeProcess, client: Client, publisher, timeout: float = 60.0) -> None:
    assert client.spin_until(lambda: publisher.get_subscription_count() > 0, timeout), node.output()


def diagnostic(client: Client, key: str) -> int:
    """The node's latest published count for `key` (0 before the first diagnostics message)."""
    arrays = client.received.get("/diagnostics", [])
    if not arrays:
        return 0
    return int({kv.key: kv.value for kv in arrays[-1].status[0].values}[key])


def seen_frames(client: Client, n: int, timeout: float = 30.0) -> None:
    """Wait until the node has taken in `n` frames, so that a click (which means "the latest
    image") has an image to apply to."""
    assert client.spin_until(lambda: diagnostic(client, "frames in") >= n, timeout)


def answered(client: Client, n: int, timeout: float = 60.0) -> list[dict]:
    assert client.spin_until(lambda: len(client.received.get(OUT + "interactions", [])) >= n, timeout)
    return interactions_for(client)


def camera_info(width: int = 1280, height: int = 720, sec: int = 0) -> CameraInfo:
    return CameraInfo(header=header(sec), width=width, height=height, k=[900.0, 0.0, 640.0, 0.0, 900.0, 360.0, 0.0, 0.0, 1.0])


def test_a_click_is_answered_on_every_output_topic():
    with running_node() as (node, client):
        outputs = {
            "masks": Image, "affordance": Image, "affordance/color": Image, "depth": Image, "overlay": Image,
            "markers": MarkerArray, "interactions": String,
        }
        for name, kind in outputs.items():
            client.collect(kind, OUT + name)
        images = client.publisher(Image, "/image")
        infos = client.publisher(CameraInfo, "/camera_info")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        infos.publish(camera_info())
        assert client.spin_until(lambda: diagnostic(client, "camera infos in") == 1, 30)
        stamp = header(100, 250)
        images.publish(array_to_image(PHOTO, "rgb8", stamp, Image))
        seen_frames(client, 1)
        clicks.publish(Point(x=640.0, y=360.0, z=0.0))  # what rqt_image_view sends for a click
        assert client.spin_until(lambda: all(client.received[OUT + n] for n in outputs), 60), node.output()

        for name in outputs:
            msg = client.received[OUT + name][0]
            msg_header = msg.markers[0].header if name == "markers" else getattr(msg, "header", None)
            if msg_header is not None:
                assert (msg_header.stamp, msg_header.frame_id) == (stamp.stamp, FRAME), name
        got = {n: client.received[OUT + n][0] for n in outputs}
        for name, encoding in (("masks", "mono8"), ("affordance", "32FC1"), ("affordance/color", "bgr8"), ("depth", "32FC1"), ("overlay", "bgr8")):
            assert (got[name].height, got[name].width, got[name].encoding) == (720, 1280, encoding), name
        labels = np.frombuffer(bytes(got["masks"].data), np.uint8)
        assert set(np.unique(labels)) <= {0, 1} and labels.any()
        heat = np.frombuffer(bytes(got["affordance"].data), np.float32)
        assert 0 <= heat.min() and heat.max() <= 1
        depth = np.frombuffer(bytes(got["depth"].data), np.float32)
        assert np.isfinite(depth).all()
        assert got["markers"].markers[0].action == Marker.DELETEALL
        assert all(m.header.frame_id == FRAME for m in got["markers"].markers)

        doc = json.loads(got["interactions"].data)
        assert doc["schema"] == "threedoi_ros/interactions" and doc["version"] == 1
        assert doc["stamp"] == {"sec": 100, "nanosec": 250} and doc["frame_id"] == FRAME
        assert doc["camera"] == {"fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 360.0, "source": "camera_info"}
        assert doc["depth"]["metric"] is False and doc["depth"]["source"] == "prior"
        (query,) = doc["queries"]
        assert query["point"] == [640.0, 360.0] and query["index"] == 1
        assert query["movable"]["label"] in ("one_hand", "two_hands", "fixture")


def test_stamped_queries_find_their_image():
    with running_node(query_timeout=1.0) as (node, client):
        client.collect(String, OUT + "interactions")
        images = client.publisher(Image, "/image")
        polygons = client.publisher(PolygonStamped, "/query_points")
        points = client.publisher(PointStamped, "/query_point_stamped")
        wait_ready(node, client, images)
        other = np.ascontiguousarray(PHOTO[::-1])
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        images.publish(array_to_image(other, "rgb8", header(2), Image))
        client.spin_for(0.5)

        poly = PolygonStamped(header=header(1))
        poly.polygon.points = [Point32(x=10.0, y=10.0), Point32(x=640.0, y=360.0), Point32(x=1200.0, y=700.0)]
        polygons.publish(poly)  # an older frame than the latest
        (first,) = answered(client, 1)
        assert first["stamp"]["sec"] == 1 and [q["point"] for q in first["queries"]] == [[10.0, 10.0], [640.0, 360.0], [1200.0, 700.0]]

        points.publish(PointStamped(header=header(3), point=Point(x=50.0, y=60.0)))  # before its image
        points.publish(PointStamped(header=header(99), point=Point(x=5.0, y=6.0)))  # an image that never comes
        client.spin_for(0.3)
        images.publish(array_to_image(PHOTO, "rgb8", header(3), Image))
        second = answered(client, 2)[1]
        assert second["stamp"]["sec"] == 3 and second["queries"][0]["point"] == [50.0, 60.0]
        assert node.wait_for_output("no image with stamp 99.000000000 arrived within 1.0 s", 10), node.output()

        points.publish(PointStamped(header=Header(frame_id=FRAME), point=Point(x=7.0, y=8.0)))  # zero stamp: latest
        third = answered(client, 3)[2]
        assert third["stamp"]["sec"] == 3
        # three answers, two images: the click on the image already encoded reused its embedding
        assert client.spin_until(lambda: diagnostic(client, "images encoded") == 2 and diagnostic(client, "queries answered") == 3, 10)


def test_each_image_gets_the_camera_info_with_its_stamp_even_when_it_comes_later():
    """Camera info and image are separate topics; a bag's image size can change between frames.
    A frame whose own camera info is still on its way waits for it instead of being refused for
    the previous frame's size."""
    with running_node(query_timeout=10.0) as (node, client):
        client.collect(String, OUT + "interactions")
        images = client.publisher(Image, "/image")
        infos = client.publisher(CameraInfo, "/camera_info")
        points = client.publisher(PointStamped, "/query_point_stamped")
        wait_ready(node, client, images)
        infos.publish(camera_info(sec=1))
        assert client.spin_until(lambda: diagnostic(client, "camera infos in") == 1, 30)
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        points.publish(PointStamped(header=header(1), point=Point(x=640.0, y=360.0)))
        assert answered(client, 1)[0]["camera"]["fx"] == 900.0

        square = np.ascontiguousarray(PHOTO[:512, :512])
        images.publish(array_to_image(square, "rgb8", header(2), Image))
        points.publish(PointStamped(header=header(2), point=Point(x=100.0, y=100.0)))
        client.spin_for(1.0)  # the frame is taken in; its camera info has not come yet
        assert len(interactions_for(client)) == 1
        infos.publish(CameraInfo(header=header(2), width=512, height=512, k=[500.0, 0.0, 256.0, 0.0, 500.0, 256.0, 0.0, 0.0, 1.0]))
        second = answered(client, 2)[1]
        assert second["stamp"]["sec"] == 2
        assert second["camera"] == {"fx": 500.0, "fy": 500.0, "cx": 256.0, "cy": 256.0, "source": "camera_info"}
        assert "camera info is for" not in node.output()

        # A frame whose camera info never comes does not hold up a cleanup: its wait ends at once.
        change = client.node.create_client(ChangeState, "/interaction_node/change_state")
        assert client.spin_until(change.service_is_ready, 30)
        images.publish(array_to_image(np.ascontiguousarray(PHOTO[:300, :512]), "rgb8", header(3), Image))
        points.publish(PointStamped(header=header(3), point=Point(x=100.0, y=100.0)))
        client.spin_for(1.0)
        started = time.monotonic()
        assert _transition(client, change, Transition.TRANSITION_DEACTIVATE) and _transition(client, change, Transition.TRANSITION_CLEANUP)
        assert time.monotonic() - started < 5.0  # not the 10 s query_timeout
        assert node.wait_for_output("camera info is for 512x512 images but the image is 512x300", 10), node.output()


def test_bad_input_is_logged_and_skipped_and_the_node_keeps_serving():
    with running_node() as (node, client):
        client.collect(String, OUT + "interactions")
        images = client.publisher(Image, "/image")
        depths = client.publisher(Image, "/depth")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        good = array_to_image(PHOTO, "rgb8", header(10), Image)
        bad_messages = [
            (Image(header=header(11), height=4, width=4, encoding="yuv422", step=8, data=bytes(32)), "unsupported image encoding 'yuv422'"),
            (Image(header=header(12), height=0, width=0, encoding="rgb8", step=0, data=b""), "image is empty"),
            (Image(header=header(13), height=720, width=1280, encoding="rgb8", step=3840, data=bytes(3840 * 100)), "truncated or padded"),
            (Image(header=header(14), height=720, width=1280, encoding="rgb8", step=1000, data=bytes(1000 * 720)), "step 1000 is less than"),
        ]
        answers = 0
        for i, (bad, reason) in enumerate(bad_messages):
            images.publish(bad)
            assert node.wait_for_output(reason, 20), node.output()
            images.publish(good)
            seen_frames(client, 2 * i + 2)
            clicks.publish(Point(x=100.0, y=100.0))
            answers += 1
            answered(client, answers)
        for click, reason in ((Point(x=float("nan"), y=1.0), "not finite"), (Point(x=5000.0, y=1.0), "outside the 1280x720 image")):
            clicks.publish(click)
            assert node.wait_for_output(reason, 20), node.output()
            clicks.publish(Point(x=100.0, y=100.0))
            answers += 1
            answered(client, answers)
        depths.publish(array_to_image(np.full((100, 100), 1000, np.uint16), "16UC1", header(10), Image))  # wrong size
        assert client.spin_until(lambda: diagnostic(client, "depth images in") == 1, 30)
        clicks.publish(Point(x=100.0, y=100.0))
        answers += 1
        doc = answered(client, answers)[-1]
        assert doc["depth"]["metric"] is False and "not the same size" in doc["depth"]["note"]
        assert node.running()


def test_frames_faster_than_inference_are_dropped_and_the_latest_is_answered():
    with running_node(tracking=True, frame_cache=5) as (node, client):
        client.collect(String, OUT + "interactions")
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        seen_frames(client, 1)
        clicks.publish(Point(x=640.0, y=360.0))
        answered(client, 1)
        rss = []
        last = 0
        for i in range(2, 62):  # two seconds of 30 Hz video; inference takes longer than 33 ms a frame
            images.publish(array_to_image(PHOTO, "rgb8", header(i), Image))
            last = i
            client.spin_for(1 / 30)
            if i % 10 == 0:
                rss.append(_rss_mib(node.pid))
        assert client.spin_until(lambda: interactions_for(client)[-1]["stamp"]["sec"] == last, 60), node.output()
        answered_stamps = [d["stamp"]["sec"] for d in interactions_for(client)]
        assert answered_stamps == sorted(answered_stamps) and len(answered_stamps) < 60
        assert client.spin_until(lambda: diagnostic(client, "frames in") == 61, 10)
        dropped = diagnostic(client, "frames dropped")
        assert dropped > 0 and dropped + len(answered_stamps) - 1 >= 55  # every frame was answered or dropped
        assert max(rss) - min(rss) < 150, rss  # no backlog of frames building up


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="utf-8") as f:
        return int(re.search(r"VmRSS:\s+(\d+)", f.read()).group(1)) / 1024


def test_compressed_images_and_registered_depth():
    with running_node(image_transport="compressed") as (node, client):
        client.collect(String, OUT + "interactions")
        metres = client.collect(Image, OUT + "depth")
        images = client.publisher(CompressedImage, "/image/compressed")
        depths = client.publisher(Image, "/depth")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        depth_mm = np.full((720, 1280), 1500, np.uint16)
        depth_mm[:, 640:] = 2500
        depths.publish(array_to_image(depth_mm, "16UC1", header(5), Image))
        images.publish(rgb_to_compressed(PHOTO, "jpeg", header(5), CompressedImage))
        seen_frames(client, 1)
        assert client.spin_until(lambda: diagnostic(client, "depth images in") == 1, 30)
        clicks.publish(Point(x=300.0, y=300.0))
        (doc,) = answered(client, 1)
        assert doc["stamp"]["sec"] == 5 and doc["depth"]["metric"] is True and doc["depth"]["valid_pixels"] == 1280 * 720
        assert client.spin_until(lambda: bool(metres), 10)
        fitted = np.frombuffer(bytes(metres[0].data), np.float32).reshape(720, 1280)
        assert 0.5 < np.median(fitted) < 3.5


def test_bad_checkpoint_ends_the_node_with_the_reason(tmp_path, tiny_checkpoint):
    truncated = tmp_path / "cut.pth"
    truncated.write_bytes(tiny_checkpoint.read_bytes()[:1000])
    for checkpoint, reason in ((tmp_path / "missing.pth", "no such checkpoint file"), (truncated, "truncated or corrupt")):
        env = install_env() | {"ROS_DOMAIN_ID": str(new_domain_id())}
        node = NodeProcess(BASE | {"checkpoint": str(checkpoint)}, env=env)
        assert node.wait(60) == 1
        last = node.output().strip().splitlines()[-1]
        assert last.startswith("interaction_node: ") and str(checkpoint) in last and reason in last


def _transition(client: Client, service, transition: int) -> bool:
    future = service.call_async(ChangeState.Request(transition=Transition(id=transition)))
    assert client.spin_until(future.done, 60)
    return future.result().success


def _state(client: Client, service) -> str:
    future = service.call_async(GetState.Request())
    assert client.spin_until(future.done, 30)
    return future.result().current_state.label


def test_lifecycle_transitions():
    with running_node(autostart=False) as (node, client):
        client.collect(String, OUT + "interactions")
        change = client.node.create_client(ChangeState, "/interaction_node/change_state")
        get = client.node.create_client(GetState, "/interaction_node/get_state")
        assert client.spin_until(lambda: change.service_is_ready() and get.service_is_ready(), 60), node.output()
        assert _state(client, get) == "unconfigured"
        assert _transition(client, change, Transition.TRANSITION_CONFIGURE)
        assert _state(client, get) == "inactive"
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        client.spin_for(1.0)
        assert images.get_subscription_count() == 0  # inactive: not subscribed
        assert _transition(client, change, Transition.TRANSITION_ACTIVATE)
        wait_ready(node, client, images)
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        seen_frames(client, 1)
        clicks.publish(Point(x=10.0, y=10.0))
        answered(client, 1)
        assert _transition(client, change, Transition.TRANSITION_DEACTIVATE)
        assert client.spin_until(lambda: images.get_subscription_count() == 0, 10)
        clicks.publish(Point(x=10.0, y=10.0))
        client.spin_for(1.0)
        assert len(interactions_for(client)) == 1
        assert _transition(client, change, Transition.TRANSITION_CLEANUP)
        assert _state(client, get) == "unconfigured"
        assert _transition(client, change, Transition.TRANSITION_CONFIGURE)  # loads the model again
        assert _transition(client, change, Transition.TRANSITION_ACTIVATE)
        wait_ready(node, client, images)
        images.publish(array_to_image(PHOTO, "rgb8", header(2), Image))
        seen_frames(client, 2)
        clicks.publish(Point(x=10.0, y=10.0))
        assert answered(client, 2)[-1]["stamp"]["sec"] == 2


@pytest.mark.slow
def test_vit_b_end_to_end(vit_b_checkpoint):
    with running_node(checkpoint=str(vit_b_checkpoint), precision="auto") as (node, client):
        client.collect(String, OUT + "interactions")
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images, timeout=120)
        images.publish(array_to_image(PHOTO, "rgb8", header(7), Image))
        seen_frames(client, 1, timeout=120)
        clicks.publish(Point(x=640.0, y=360.0))
        (doc,) = answered(client, 1, timeout=120)
        assert doc["stamp"]["sec"] == 7 and doc["model"]["precision"] in ("bf16", "fp32")
