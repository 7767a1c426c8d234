"""The interaction node as a separate process, started from the colcon install as `ros2 run`
would, talking over Fast DDS: real photos in, every output checked, the service called, and the
node kept serving through floods, bad requests and signals (the waiting helpers: ros_helpers)."""

from __future__ import annotations

import json
import re
import signal
import time

import cv2
import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, Point32, PointStamped, PolygonStamped
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header, String
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.image import array_to_image, rgb_to_compressed
from nodes import parameters
from nodes.launcher import NodeProcess
from threedoi_msgs.msg import InteractionArray
from threedoi_msgs.srv import QueryInteractions

from conftest import PHOTOS, REPO, load_rgb
from ros_helpers import (
    BASE,
    FRAME,
    JSON,
    OUT,
    WORKSPACE,
    Client,
    answered,
    diagnostic,
    diagnostics_values,
    header,
    install_env,
    interactions_for,
    new_domain_id,
    running_node,
    seen_frames,
    wait_ready,
)

pytestmark = pytest.mark.ros

PHOTO = load_rgb(next(p for p in PHOTOS if p.name.startswith("AR_0Mi")))  # 1280 x 720


def camera_info(width: int = 1280, height: int = 720, sec: int = 0) -> CameraInfo:
    return CameraInfo(
        header=header(sec), width=width, height=height, k=[900.0, 0.0, 640.0, 0.0, 900.0, 360.0, 0.0, 0.0, 1.0]
    )


def test_a_click_is_answered_on_every_output_topic():
    with running_node() as (node, client):
        outputs = {
            "masks": Image,
            "affordance": Image,
            "affordance/color": Image,
            "depth/relative": Image,
            "overlay": Image,
            "overlay/compressed": CompressedImage,
            "markers": MarkerArray,
            "interactions": InteractionArray,
            "interactions/json": String,
        }
        for name, kind in outputs.items():
            client.collect(kind, OUT + name)
        metric = client.collect(Image, OUT + "depth/image")  # only for a depth image: none is sent here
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
        for name, encoding in (
            ("masks", "mono8"),
            ("affordance", "32FC1"),
            ("affordance/color", "bgr8"),
            ("depth/relative", "32FC1"),
            ("overlay", "bgr8"),
        ):
            assert (got[name].height, got[name].width, got[name].encoding) == (720, 1280, encoding), name
        labels = np.frombuffer(bytes(got["masks"].data), np.uint8)
        assert set(np.unique(labels)) <= {0, 1} and labels.any()
        heat = np.frombuffer(bytes(got["affordance"].data), np.float32)
        assert 0 <= heat.min() and heat.max() <= 1
        assert np.isfinite(np.frombuffer(bytes(got["depth/relative"].data), np.float32)).all()
        jpeg = got["overlay/compressed"]
        assert jpeg.format == "jpeg" and bytes(jpeg.data[:2]) == b"\xff\xd8"
        decoded = cv2.imdecode(np.frombuffer(bytes(jpeg.data), np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == (720, 1280, 3) and len(jpeg.data) < 720 * 1280 * 3 / 5
        assert got["markers"].markers[0].action == Marker.DELETEALL
        assert all(m.header.frame_id == FRAME for m in got["markers"].markers)
        assert metric == [] and diagnostic(client, "published depth") == 0  # the prior is never on ~/depth

        typed: InteractionArray = got["interactions"]
        assert (typed.width, typed.height) == (1280, 720)
        assert (typed.camera_source, typed.fx, typed.fy, typed.cx, typed.cy) == (
            "camera_info",
            900.0,
            900.0,
            640.0,
            360.0,
        )
        assert typed.depth_metric is False and typed.depth_source == InteractionArray.DEPTH_SOURCE_PRIOR
        (one,) = typed.interactions
        assert one.index == 0 and (one.point.x, one.point.y, one.point.z) == (640.0, 360.0, 0.0)
        assert one.movable.label in one.movable.classes and list(one.movable.classes) == [
            "one_hand",
            "two_hands",
            "fixture",
        ]
        assert abs(sum(one.movable.probabilities) - 1) < 1e-5 and one.mask_area == int((labels == 1).sum())

        doc = json.loads(got["interactions/json"].data)
        assert doc["schema"] == "threedoi_ros/interactions" and doc["version"] == 1
        assert doc["stamp"] == {"sec": 100, "nanosec": 250} and doc["frame_id"] == FRAME
        assert doc["camera"] == {"fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 360.0, "source": "camera_info"}
        assert doc["depth"]["metric"] is False and doc["depth"]["source"] == "prior"
        (query,) = doc["queries"]
        assert query["point"] == [640.0, 360.0] and query["index"] == 1
        assert query["movable"]["label"] == one.movable.label and query["mask_area"] == one.mask_area
        assert doc["latency_s"] == round(typed.latency_s, 4)  # the two are made from the same answer

        # no profile in the environment: the node ran with the shipped one, and Fast DDS parsed it
        shipped = WORKSPACE / "install" / "threedoi_ros" / "share" / "threedoi_ros" / "config" / "fastdds_v2.xml"
        assert diagnostics_values(client)["middleware"].startswith(f"Fast DDS profile {shipped} "), node.output()
        assert "XMLPARSER" not in node.output()


def test_stamped_queries_find_their_image():
    with running_node(query_timeout=1.0) as (node, client):
        client.collect(String, JSON)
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
        assert first["stamp"]["sec"] == 1 and [q["point"] for q in first["queries"]] == [
            [10.0, 10.0],
            [640.0, 360.0],
            [1200.0, 700.0],
        ]

        points.publish(PointStamped(header=header(3), point=Point(x=50.0, y=60.0)))  # before its image
        points.publish(PointStamped(header=header(99), point=Point(x=5.0, y=6.0)))  # an image that never comes
        client.spin_for(0.3)
        images.publish(array_to_image(PHOTO, "rgb8", header(3), Image))
        second = answered(client, 2)[1]
        assert second["stamp"]["sec"] == 3 and second["queries"][0]["point"] == [50.0, 60.0]
        assert node.wait_for_output("no image with stamp 99.000000000 arrived within 1.0 s", 10), node.output()
        # the expiry check stopped once nothing waited; the next waiting query starts it again
        points.publish(PointStamped(header=header(98), point=Point(x=5.0, y=6.0)))
        assert node.wait_for_output("no image with stamp 98.000000000 arrived within 1.0 s", 10), node.output()

        points.publish(PointStamped(header=Header(frame_id=FRAME), point=Point(x=7.0, y=8.0)))  # zero stamp: latest
        third = answered(client, 3)[2]
        assert third["stamp"]["sec"] == 3
        # three answers, two images: the click on the image already encoded reused its embedding
        assert client.spin_until(
            lambda: diagnostic(client, "images encoded") == 2 and diagnostic(client, "queries answered") == 3, 10
        )


def test_each_image_gets_the_camera_info_with_its_stamp_even_when_it_comes_later():
    """Camera info and image are separate topics; a bag's image size can change between frames.
    A frame whose own camera info is still on its way waits for it instead of being refused for
    the previous frame's size."""
    with running_node(query_timeout=120.0) as (node, client):
        client.collect(String, JSON)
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
        infos.publish(
            CameraInfo(header=header(2), width=512, height=512, k=[500.0, 0.0, 256.0, 0.0, 500.0, 256.0, 0.0, 0.0, 1.0])
        )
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
        assert _transition(client, change, Transition.TRANSITION_DEACTIVATE) and _transition(
            client, change, Transition.TRANSITION_CLEANUP
        )
        assert time.monotonic() - started < 60.0  # not the 120 s query_timeout
        assert node.wait_for_output("camera info is for 512x512 images but the image is 512x300", 10), node.output()


def test_bad_input_is_logged_and_skipped_and_the_node_keeps_serving():
    with running_node() as (node, client):
        client.collect(String, JSON)
        images = client.publisher(Image, "/image")
        depths = client.publisher(Image, "/depth")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        good = array_to_image(PHOTO, "rgb8", header(10), Image)
        bad_messages = [
            (
                Image(header=header(11), height=4, width=4, encoding="yuv422", step=8, data=bytes(32)),
                "unsupported image encoding 'yuv422'",
            ),
            (Image(header=header(12), height=0, width=0, encoding="rgb8", step=0, data=b""), "image is empty"),
            (
                Image(header=header(13), height=720, width=1280, encoding="rgb8", step=3840, data=bytes(3840 * 100)),
                "truncated or padded",
            ),
            (
                Image(header=header(14), height=720, width=1280, encoding="rgb8", step=1000, data=bytes(1000 * 720)),
                "step 1000 is less than",
            ),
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
        for click, reason in (
            (Point(x=float("nan"), y=1.0), "not finite"),
            (Point(x=5000.0, y=1.0), "outside the 1280x720 image"),
        ):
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
    """A burst of frames while tracking: the worker keeps only the newest waiting frame, so every
    frame is either answered or dropped, the last one is answered and memory does not grow. Waits
    on the node's own counts, never on a rate: the subscription is deep enough to lose no frame
    (image_depth), so the counts are exact however slow the machine is."""
    with running_node(tracking=True, frame_cache=5, image_depth=100) as (node, client):
        client.collect(String, JSON)
        images = client.publisher(Image, "/image", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        seen_frames(client, 1)
        clicks.publish(Point(x=640.0, y=360.0))  # answered once as a query, then tracked on every frame
        answered(client, 1)
        rss = []
        frames = 60
        for i in range(2, 2 + frames):  # as fast as they can be sent: much faster than inference
            images.publish(array_to_image(PHOTO, "rgb8", header(i), Image))
            client.spin_for(0.0)
            if i % 10 == 0:
                rss.append(_rss_mib(node.pid))
        last = 1 + frames
        assert client.spin_until(lambda: diagnostic(client, "frames in") == 1 + frames, 120), node.output()
        assert client.spin_until(lambda: interactions_for(client)[-1]["stamp"]["sec"] == last, 120), node.output()

        def settled() -> bool:
            return (
                diagnostic(client, "frames processed") + diagnostic(client, "frames dropped") == frames
                and diagnostic(client, "waiting") == 0
            )

        assert client.spin_until(settled, 60), diagnostics_values(client)  # every tracked frame answered or dropped
        answered_stamps = [d["stamp"]["sec"] for d in interactions_for(client)]
        assert answered_stamps == sorted(answered_stamps) and len(answered_stamps) == 1 + diagnostic(
            client, "frames processed"
        )
        assert diagnostic(client, "frames dropped") > 0
        assert max(rss) - min(rss) < 150, rss  # no backlog of frames building up


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="utf-8") as f:
        return int(re.search(r"VmRSS:\s+(\d+)", f.read()).group(1)) / 1024


def test_compressed_images_and_registered_depth_with_its_camera_info():
    """A registered depth image makes ~/depth metric, and ~/depth/camera_info comes with it: same
    header, the intrinsics the answer used, the depth image's size (what depth_image_proc needs)."""
    with running_node(image_transport="compressed") as (node, client):
        client.collect(String, JSON)
        typed = client.collect(InteractionArray, OUT + "interactions")
        metres = client.collect(Image, OUT + "depth/image")
        infos_out = client.collect(CameraInfo, OUT + "depth/camera_info")
        images = client.publisher(CompressedImage, "/image/compressed")
        depths = client.publisher(Image, "/depth")
        infos = client.publisher(CameraInfo, "/camera_info")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        infos.publish(
            CameraInfo(header=header(5), width=640, height=360, k=[450.0, 0.0, 320.0, 0.0, 450.0, 180.0, 0.0, 0.0, 1.0])
        )  # half size
        assert client.spin_until(lambda: diagnostic(client, "camera infos in") == 1, 30)
        depth_mm = np.full((720, 1280), 1500, np.uint16)
        depth_mm[:, 640:] = 2500
        depths.publish(array_to_image(depth_mm, "16UC1", header(5), Image))
        images.publish(rgb_to_compressed(PHOTO, "jpeg", header(5), CompressedImage))
        seen_frames(client, 1)
        assert client.spin_until(lambda: diagnostic(client, "depth images in") == 1, 30)
        clicks.publish(Point(x=300.0, y=300.0))
        (doc,) = answered(client, 1)
        assert (
            doc["stamp"]["sec"] == 5 and doc["depth"]["metric"] is True and doc["depth"]["valid_pixels"] == 1280 * 720
        )
        assert client.spin_until(lambda: bool(metres) and bool(infos_out) and bool(typed), 30), node.output()
        depth, info, answer = metres[0], infos_out[0], typed[0]
        assert answer.depth_metric and answer.depth_source == InteractionArray.DEPTH_SOURCE_DEPTH_IMAGE
        fitted = np.frombuffer(bytes(depth.data), np.float32).reshape(720, 1280)
        assert 0.5 < np.median(fitted) < 3.5
        assert info.header == depth.header == answer.header and depth.header.stamp.sec == 5
        assert (info.width, info.height) == (depth.width, depth.height) == (1280, 720)
        fx, fy, cx, cy = answer.fx, answer.fy, answer.cx, answer.cy  # the half-size calibration rescaled to the image
        assert (fx, fy) == (900.0, 900.0) and abs(cx - 640.0) <= 0.5 and abs(cy - 360.0) <= 0.5
        assert list(info.k) == [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        assert list(info.p) == [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0] and not any(info.d)


def test_bad_checkpoint_ends_the_node_with_the_reason(tmp_path, tiny_checkpoint):
    truncated = tmp_path / "cut.pth"
    truncated.write_bytes(tiny_checkpoint.read_bytes()[:1000])
    for checkpoint, reason in (
        (tmp_path / "missing.pth", "no such checkpoint file"),
        (truncated, "truncated or corrupt"),
    ):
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
        client.collect(String, JSON)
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
        client.collect(String, JSON)
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images, timeout=120)
        images.publish(array_to_image(PHOTO, "rgb8", header(7), Image))
        seen_frames(client, 1, timeout=120)
        clicks.publish(Point(x=640.0, y=360.0))
        (doc,) = answered(client, 1, timeout=120)
        assert doc["stamp"]["sec"] == 7 and doc["model"]["precision"] in ("bf16", "fp32")


def _call(
    client: Client, service, request: QueryInteractions.Request, timeout: float = 60.0
) -> QueryInteractions.Response:
    future = service.call_async(request)
    assert client.spin_until(future.done, timeout)
    return future.result()


def test_the_service_answers_a_request_and_refuses_bad_ones_and_keeps_serving():
    with running_node() as (node, client):
        query = client.node.create_client(QueryInteractions, OUT + "query")
        assert client.spin_until(query.service_is_ready, 60), node.output()
        stamp = header(42, 7)
        info = camera_info()
        request = QueryInteractions.Request(
            image=array_to_image(PHOTO, "rgb8", stamp, Image),
            camera_info=info,
            points=[Point(x=640.0, y=360.0), Point(x=100.0, y=600.0)],
        )
        good = _call(client, query, request)
        assert good.success and good.message == ""
        answer = good.interactions
        assert answer.header == stamp and (answer.width, answer.height) == (1280, 720)
        assert answer.camera_source == InteractionArray.CAMERA_SOURCE_CAMERA_INFO and answer.fx == 900.0
        assert answer.depth_metric is False and answer.precision == "fp32" and answer.latency_s > 0
        assert [i.index for i in answer.interactions] == [0, 1]
        assert [(i.point.x, i.point.y) for i in answer.interactions] == [(640.0, 360.0), (100.0, 600.0)]
        for it in answer.interactions:
            for head, classes in (
                ("movable", ["one_hand", "two_hands", "fixture"]),
                ("rigid", ["no", "yes"]),
                ("articulation", ["freeform", "rotation", "translation"]),
                ("action", ["free", "pull", "push"]),
            ):
                c = getattr(it, head)
                assert list(c.classes) == classes and len(c.probabilities) == len(classes)
                assert c.label == classes[int(np.argmax(c.probabilities))]
            assert it.has_axis == (it.articulation.label == "rotation") and len(it.box) == 4
        masks = good.masks
        assert (masks.header, masks.encoding, masks.width, masks.height) == (stamp, "mono8", 1280, 720)
        labels = np.frombuffer(bytes(masks.data), np.uint8)
        assert set(np.unique(labels)) <= {0, 1, 2}
        for it in answer.interactions:
            assert it.mask_area >= int((labels == it.index + 1).sum())  # overlaps go to one query

        depth_mm = np.full((720, 1280), 1500, np.uint16)
        depth_mm[:, 640:] = 2500
        depth = array_to_image(depth_mm, "16UC1", stamp, Image)
        metric = _call(
            client, query, QueryInteractions.Request(image=request.image, depth=depth, points=[Point(x=640.0, y=360.0)])
        )
        assert metric.success and metric.interactions.camera_source == "default"
        assert metric.interactions.depth_metric, metric.interactions.depth_note

        bad_requests = [
            (QueryInteractions.Request(image=request.image), "points: no query points"),
            (
                QueryInteractions.Request(image=request.image, points=[Point(x=5000.0, y=1.0)]),
                "outside the 1280x720 image",
            ),
            (
                QueryInteractions.Request(
                    image=Image(header=stamp, height=4, width=4, encoding="yuv422", step=8, data=bytes(32)),
                    points=[Point()],
                ),
                "image: unsupported image encoding 'yuv422'",
            ),
            (
                QueryInteractions.Request(
                    image=request.image,
                    depth=array_to_image(np.ones((10, 10), np.uint16), "16UC1", stamp, Image),
                    points=[Point()],
                ),
                "depth: 10x10 is not the image's size 1280x720",
            ),
            (
                QueryInteractions.Request(
                    image=request.image, camera_info=camera_info(width=512, height=512), points=[Point()]
                ),
                "camera info is for 512x512 images but the image is 1280x720",
            ),
        ]
        for bad, reason in bad_requests:
            refused = _call(client, query, bad)
            assert not refused.success and reason in refused.message and "\n" not in refused.message, refused.message
            assert len(refused.interactions.interactions) == 0
        again = _call(client, query, request)
        assert again.success and len(again.interactions.interactions) == 2
        assert node.running()
        assert client.spin_until(
            lambda: (
                diagnostic(client, "requests answered") == 3
                and diagnostic(client, "requests refused") == len(bad_requests)
            ),
            10,
        )


def test_a_subscriber_to_interactions_alone_gets_typed_answers_and_no_image_is_made():
    with running_node() as (node, client):
        typed = client.collect(InteractionArray, OUT + "interactions")
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        for sec in (1, 2):
            images.publish(array_to_image(PHOTO, "rgb8", header(sec), Image))
            seen_frames(client, sec)
            clicks.publish(Point(x=320.0 * sec, y=200.0))
            assert client.spin_until(lambda: len(typed) == sec, 60), node.output()
        assert [m.header.stamp.sec for m in typed] == [1, 2] and typed[1].interactions[0].point.x == 640.0
        assert client.spin_until(lambda: diagnostic(client, "queries answered") == 2, 10)
        values = diagnostics_values(client)
        assert values["outputs subscribed"] == "interactions" and values["published interactions"] == "2"
        assert [k for k in values if k.startswith("published ")] == ["published interactions"], (
            values
        )  # nothing else was made


def test_tracking_with_no_subscriber_encodes_no_frame():
    with running_node(tracking=True) as (node, client):
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images)
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        seen_frames(client, 1)
        clicks.publish(Point(x=640.0, y=360.0))  # sets the tracked query set; nobody listens
        assert client.spin_until(lambda: diagnostic(client, "queries unheard") == 1, 30), node.output()
        for sec in range(2, 7):
            images.publish(array_to_image(PHOTO, "rgb8", header(sec), Image))
        assert client.spin_until(
            lambda: diagnostic(client, "frames in") == 6 and diagnostic(client, "frames unheard") == 5, 30
        )
        assert diagnostic(client, "images encoded") == 0 and diagnostic(client, "frames processed") == 0
        assert diagnostics_values(client)["outputs subscribed"] == "none"
        assert node.wait_for_output(
            "nobody subscribes to any output of /interaction_node; the query is not answered", 10
        )

        client.collect(String, JSON)  # a listener comes: the tracked set is answered on the next frame
        wait_ready(node, client, images)
        images.publish(array_to_image(PHOTO, "rgb8", header(7), Image))
        assert answered(client, 1)[0]["stamp"]["sec"] == 7
        assert client.spin_until(lambda: diagnostic(client, "images encoded") == 1, 10)


def test_stamped_queries_for_images_that_never_come_do_not_wedge_the_node():
    """More stamped queries waiting for their images than `pending_queries` used to deadlock the
    node (the warning about the dropped one took the lock its caller held): it must keep serving."""
    with running_node(pending_queries=3, query_timeout=600.0) as (node, client):
        client.collect(String, JSON)
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        stamped = client.publisher(PointStamped, "/query_point_stamped")
        wait_ready(node, client, images)
        for sec in range(1000, 1010):  # images that never arrive
            stamped.publish(PointStamped(header=header(sec), point=Point(x=10.0, y=10.0)))
        assert client.spin_until(lambda: diagnostic(client, "queries in") == 10, 30), node.output()
        assert node.wait_for_output(
            "too many queries waiting for their images; dropped the one for stamp 1006.000000000", 10
        ), node.output()
        assert diagnostic(client, "queries waiting for images") == 3
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        seen_frames(client, 1)
        clicks.publish(Point(x=640.0, y=360.0))
        assert answered(client, 1)[0]["stamp"]["sec"] == 1
        stamped.publish(
            PointStamped(header=header(1009), point=Point(x=20.0, y=20.0))
        )  # parked ones still find their image
        images.publish(array_to_image(PHOTO, "rgb8", header(1009), Image))
        assert client.spin_until(lambda: len(interactions_for(client)) == 3, 60), (
            node.output()
        )  # the one parked earlier and this one
        assert {d["stamp"]["sec"] for d in interactions_for(client)[1:]} == {1009}


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_node_promptly_while_its_worker_waits(signum):
    """The worker inside a job that waits (here for a camera info that never comes, up to an hour):
    SIGINT and SIGTERM still end the process within seconds, with status 0."""
    with running_node(query_timeout=3600.0) as (node, client):
        client.collect(String, JSON)
        images = client.publisher(Image, "/image")
        infos = client.publisher(CameraInfo, "/camera_info")
        stamped = client.publisher(PointStamped, "/query_point_stamped")
        wait_ready(node, client, images)
        infos.publish(camera_info(sec=1))
        assert client.spin_until(lambda: diagnostic(client, "camera infos in") == 1, 30)
        images.publish(array_to_image(np.ascontiguousarray(PHOTO[:512, :512]), "rgb8", header(2), Image))
        stamped.publish(PointStamped(header=header(2), point=Point(x=100.0, y=100.0)))
        assert client.spin_until(lambda: diagnostics_values(client).get("inference running") == "yes", 30), (
            node.output()
        )
        started = time.monotonic()
        node.process.send_signal(signum)
        assert node.wait(30) == 0, node.output()
        assert time.monotonic() - started < 10.0, node.output()


def test_sigterm_ends_the_node_promptly_during_a_vit_b_inference():
    with running_node(checkpoint="synthetic:vit_b", tracking=True) as (node, client):
        client.collect(String, JSON)
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        wait_ready(node, client, images, timeout=180)
        images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
        seen_frames(client, 1, timeout=120)
        clicks.publish(Point(x=640.0, y=360.0))
        sec = 1

        def busy() -> bool:
            nonlocal sec
            sec += 1
            images.publish(array_to_image(PHOTO, "rgb8", header(sec), Image))  # keep the worker fed
            client.spin_for(0.2)
            return diagnostics_values(client).get("inference running") == "yes" and diagnostic(client, "waiting") >= 1

        assert client.spin_until(busy, 180), node.output()
        started = time.monotonic()
        node.process.send_signal(signal.SIGTERM)
        assert node.wait(60) == 0, node.output()
        assert time.monotonic() - started < 10.0, node.output()


def test_a_namespaced_node_reads_its_params_file_and_names_its_diagnostics(tmp_path):
    """What the launch file does: a namespace, the shipped parameters file (its /**/interaction_node
    key must match in a namespace: the checkpoint and QoS come from it here) and every input
    remapped. Outputs, service and diagnostics then carry the namespace."""
    config = yaml.safe_load((REPO / "config" / "interaction_node.yaml").read_text())
    config["/**/interaction_node"]["ros__parameters"].update(BASE)
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(config))
    domain = new_domain_id()
    remaps = {name: f"/cam/{name}" for name in parameters.INPUT_TOPICS if name != "image/compressed"} | {
        "__ns": "/robot"
    }
    own_profile = tmp_path / "site_profile.xml"  # a deployment's own Fast DDS profile is kept
    own_profile.write_text((REPO / "config" / "fastdds_v2.xml").read_text())
    env = install_env() | {"ROS_DOMAIN_ID": str(domain), "FASTRTPS_DEFAULT_PROFILES_FILE": str(own_profile)}
    node = NodeProcess({}, remaps, env=env, params_file=str(params_file))
    client = Client(domain)
    try:
        statuses = client.collect(DiagnosticArray, "/diagnostics")
        typed = client.collect(InteractionArray, "/robot/interaction_node/interactions")
        images = client.publisher(Image, "/cam/image")
        clicks = client.publisher(Point, "/cam/query_point")
        assert client.spin_until(lambda: images.get_subscription_count() > 0 and bool(statuses), 60), node.output()
        assert statuses[-1].status[0].name == "/robot/interaction_node: 3DOI inference"
        middleware = {kv.key: kv.value for kv in statuses[-1].status[0].values}["middleware"]
        assert middleware == f"Fast DDS profile of the deployment (FASTRTPS_DEFAULT_PROFILES_FILE={own_profile})"
        for name in parameters.INPUT_TOPICS:
            if name != "image/compressed":
                assert [i.node_namespace for i in client.harness.subscriptions_info(f"/cam/{name}")] == ["/robot"], name
        query = client.node.create_client(QueryInteractions, "/robot/interaction_node/query")
        assert client.spin_until(query.service_is_ready, 30)
        assert client.spin_until(lambda: "interactions" in {kv.value for kv in statuses[-1].status[0].values}, 30)
        images.publish(array_to_image(PHOTO, "rgb8", header(3), Image))
        assert client.spin_until(
            lambda: int({kv.key: kv.value for kv in statuses[-1].status[0].values}["frames in"]) == 1, 30
        )
        clicks.publish(Point(x=640.0, y=360.0))
        assert client.spin_until(lambda: bool(typed), 60), node.output()
        assert typed[0].header.stamp.sec == 3 and typed[0].precision == "fp32"
    finally:
        client.close()
        node.stop()
