"""Message conversions, tested without a ROS graph (rclpy message classes and rosbags' dataclasses)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Point32, PointStamped, PolygonStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from msg_adapters import camera_info, evaluation, image, interaction_msgs, interactions, markers, queries
from msg_adapters.messages import make_message
from nodes import parameters
from threedoi_ros.geometry import lift_interaction
from threedoi_ros.inference.frame import FrameAnswer, Lifted, answer_frame
from threedoi_ros.render.overlay import draw_overlay, heat_overlay, label_image, query_color

import geometry_scenes as scenes
from conftest import REPO

HEADER = Header(stamp=Time(sec=12, nanosec=345), frame_id="camera_color_optical_frame")


def _rgb(h: int = 6, w: int = 9) -> np.ndarray:
    return np.random.default_rng(h * w).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_every_colour_encoding_decodes_to_rgb(encoding):
    rgb = _rgb()
    channels = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)]),
        "bgra8": np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 7, np.uint8)]),
        "mono8": rgb[..., 0],
    }[encoding]
    data = np.ascontiguousarray(channels)
    pad = 3  # rows padded beyond width * pixel size, as cameras do
    row = data.reshape(data.shape[0], -1)
    padded = np.concatenate([row, np.zeros((row.shape[0], pad), np.uint8)], axis=1)
    msg = Image(header=HEADER, height=6, width=9, encoding=encoding, step=padded.shape[1], data=padded.tobytes())
    got = image.image_to_rgb(msg)
    expected = np.repeat(rgb[..., :1], 3, axis=2) if encoding == "mono8" else rgb
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize(
    "fields,needle",
    [
        ({"encoding": "yuv422"}, "unsupported image encoding 'yuv422'"),
        ({"width": 0, "height": 0, "step": 0, "data": b""}, "image is empty"),
        ({"data": b"\x00" * 100}, "truncated or padded"),
        ({"step": 20}, "step 20 is less than"),
    ],
)
def test_bad_images_are_refused_with_the_reason(fields, needle):
    base = {"header": HEADER, "height": 6, "width": 9, "encoding": "rgb8", "step": 27, "data": _rgb().tobytes()}
    base.update(fields)
    with pytest.raises(ValueError, match=needle):
        image.image_to_rgb(Image(**base))


def test_writers_round_trip_for_rclpy_and_rosbags_classes():
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    bag_header = store.types["std_msgs/msg/Header"](
        stamp=store.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="cam"
    )
    rgb = _rgb(5, 7)
    for header, cls in ((HEADER, Image), (bag_header, store.types["sensor_msgs/msg/Image"])):
        msg = image.array_to_image(rgb, "rgb8", header, cls)
        assert msg.header is header and msg.step == 21
        np.testing.assert_array_equal(image.image_to_rgb(msg), rgb)
    depth = np.array([[0.5, 1.0], [2.0, 0.0]], np.float32)
    np.testing.assert_array_equal(image.depth_to_array(image.array_to_image(depth, "32FC1", HEADER, Image)), depth)
    with pytest.raises(ValueError, match="32FC1 needs a float32"):
        image.array_to_image(depth.astype(np.float64), "32FC1", HEADER, Image)


def test_compressed_images_both_ways():
    rgb = _rgb(16, 20)
    png = image.rgb_to_compressed(rgb, "png", HEADER, CompressedImage)
    np.testing.assert_array_equal(image.compressed_to_rgb(png), rgb)
    jpeg = image.rgb_to_compressed(rgb, "jpeg", HEADER, CompressedImage)
    assert image.compressed_to_rgb(jpeg).shape == (16, 20, 3)
    with pytest.raises(ValueError, match="truncated JPEG"):
        image.compressed_to_rgb(CompressedImage(format="jpeg", data=b"\xff\xd8 not a jpeg"))
    with pytest.raises(ValueError, match="unsupported compressed format"):
        image.compressed_to_rgb(CompressedImage(format="tiff", data=b"x"))


def test_depth_encodings_keep_their_units():
    mm = np.array([[1000, 0], [65535, 250]], np.uint16)
    assert image.depth_to_array(image.array_to_image(mm, "16UC1", HEADER, Image)).dtype == np.uint16
    msg = Image(header=HEADER, height=2, width=2, encoding="8UC1", step=2, data=b"\x00" * 4)
    with pytest.raises(ValueError, match="unsupported depth encoding '8UC1'"):
        image.depth_to_array(msg)


def test_queries_from_the_three_message_types():
    click = queries.from_point(Point(x=10.0, y=20.0, z=0.0))
    assert click.stamp is None and click.points.tolist() == [[10.0, 20.0]]
    stamped = queries.from_point_stamped(PointStamped(header=HEADER, point=Point(x=1.0, y=2.0)))
    assert stamped.stamp == (12, 345)
    zero = queries.from_point_stamped(PointStamped(header=Header(), point=Point(x=1.0, y=2.0)))
    assert zero.stamp is None  # a zero stamp means the latest image
    poly = PolygonStamped(header=HEADER)
    poly.polygon.points = [Point32(x=1.0, y=2.0), Point32(x=3.0, y=4.0), Point32(x=5.5, y=6.5)]
    assert queries.from_polygon_stamped(poly).points.tolist() == [[1.0, 2.0], [3.0, 4.0], [5.5, 6.5]]
    with pytest.raises(ValueError, match="PolygonStamped has no points"):
        queries.from_polygon_stamped(PolygonStamped(header=HEADER))
    with pytest.raises(ValueError, match="not finite"):
        queries.from_point(Point(x=float("nan"), y=1.0))


def test_camera_info_to_intrinsics():
    info = CameraInfo(width=640, height=480, k=[500.0, 0.0, 320.5, 0.0, 510.0, 240.5, 0.0, 0.0, 1.0])
    k = camera_info.camera_info_to_intrinsics(info)
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.calibrated) == (500.0, 510.0, 320.5, 240.5, 640, 480, True)
    with pytest.raises(ValueError, match="not calibrated"):
        camera_info.camera_info_to_intrinsics(CameraInfo(width=640, height=480))
    with pytest.raises(ValueError, match="no image size"):
        camera_info.camera_info_to_intrinsics(CameraInfo(k=info.k))


def test_make_message_converts_bytes_for_rosbags_only():
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    bag_msg = make_message(
        store.types["std_msgs/msg/UInt8MultiArray"],
        layout=store.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
        data=b"\x01\x02",
    )
    assert isinstance(bag_msg.data, np.ndarray) and bag_msg.data.tolist() == [1, 2]


@pytest.fixture(scope="module")
def answered(tiny_predictor, photos) -> FrameAnswer:
    """The tiny model on a real photo with a registered planar depth image, so every query lifts."""
    rgb = photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    depth_mm = np.full(rgb.shape[:2], 2000, np.uint16)
    depth_mm[:, :640] = 1500
    return answer_frame(
        tiny_predictor, rgb, np.array([[640.0, 360.0], [100.0, 600.0], [1200.0, 80.0]]), sensor_depth=depth_mm
    )


def test_label_image_resolves_overlaps_by_logit(answered):
    labels = answered.labels
    assert labels.shape == (720, 1280) and labels.dtype == np.uint8
    logits = np.stack([r.mask_logits for r in answered.results])
    inside = logits.max(axis=0) > 0
    np.testing.assert_array_equal(labels == 0, ~inside)
    np.testing.assert_array_equal(labels[inside], np.argmax(logits, axis=0)[inside] + 1)
    np.testing.assert_array_equal(label_image(answered.results[:1]), np.where(answered.results[0].mask, 1, 0))
    first = answered.results[0]
    np.testing.assert_array_equal(
        label_image([first, first]), np.where(first.mask, 1, 0)
    )  # a tie: the first query wins
    with pytest.raises(ValueError, match="at least one query"):
        label_image([])


def test_overlay_tints_each_query_mask_and_reuses_a_heated_canvas(answered, photos):
    """Inside query k's label the overlay is 0.55 heat overlay + 0.45 query k's colour, outside it
    the heat overlay, except under the drawn boxes, markers and axes; a caller's `heated` canvas
    gives the same picture and is left as it was."""
    rgb = photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    heated = heat_overlay(rgb, answered.affordance)
    kept = heated.copy()
    drawn = draw_overlay(rgb, answered.results, legend=False, heat=answered.affordance, labels=answered.labels)
    np.testing.assert_array_equal(drawn, draw_overlay(rgb, answered.results, legend=False, heated=heated))
    np.testing.assert_array_equal(heated, kept)
    np.testing.assert_array_equal(draw_overlay(rgb, [], legend=False, heat=answered.affordance), heated)
    expected = heated.astype(np.float32)
    for k in range(1, len(answered.results) + 1):
        inside = answered.labels == k
        assert inside.any()
        expected[inside] = np.round(0.55 * expected[inside] + 0.45 * np.array(query_color(k - 1), np.float32))
    agrees = np.all(np.abs(drawn.astype(np.float32) - expected) <= 1, axis=2)
    assert agrees.mean() > 0.97  # the drawings cover the rest


def test_interactions_json_document(answered):
    doc = json.loads(
        interactions.interactions_json(answered, HEADER, {"device": "cpu", "precision": "fp32"}, latency_s=0.25)
    )
    assert doc["schema"] == "threedoi_ros/interactions" and doc["version"] == 1
    assert doc["stamp"] == {"sec": 12, "nanosec": 345} and doc["frame_id"] == "camera_color_optical_frame"
    assert doc["image"] == {"width": 1280, "height": 720} and doc["camera"]["source"] == "default"
    assert (
        doc["depth"]["metric"] is True
        and doc["depth"]["source"] == "depth_image"
        and doc["depth"]["valid_pixels"] == 1280 * 720
    )
    assert [q["index"] for q in doc["queries"]] == [1, 2, 3]
    for q, r, lift in zip(doc["queries"], answered.results, answered.lifted):
        assert q["point"] == [round(v, 2) for v in r.point]
        assert q["movable"]["label"] == r.movable.label
        assert set(q) >= {
            "box",
            "axis_segment",
            "affordance_peak",
            "grasp",
            "surface_normal",
            "axis_3d",
            "translation_direction",
            "motion",
            "note",
        }
        if lift.interaction is not None and lift.interaction.grasp is not None:
            assert len(q["grasp"]["point_m"]) == 3 and q["grasp"]["source"] in ("affordance", "mask_centroid")


def _close(a, b, digits: int) -> bool:
    return np.allclose(
        np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), atol=0.6 * 10.0**-digits, rtol=1e-6
    )


@pytest.mark.parametrize("which", ["photo", "scenes"])
def test_typed_interactions_hold_what_the_json_holds(which, answered, tiny_predictor, photos):
    """~/interactions and ~/interactions/json are made from the same answer: field for field equal
    (the JSON rounds). The scenes lift fully (grasp, axis, sliding direction, motion)."""
    answer = answered if which == "photo" else _scene_answer(tiny_predictor, photos)
    if answer.depth is None:  # the scene answer has no depth map: give it the photo's
        answer = FrameAnswer(answer.results, answer.lifted, answered.depth, answer.intrinsics, None)
    model = {"device": "cpu", "precision": "fp32"}
    doc = interactions.interactions_document(answer, HEADER, model, latency_s=0.25)
    msg = interaction_msgs.interaction_array(answer, HEADER, model, 0.25)
    assert msg.header == HEADER and (msg.width, msg.height) == (doc["image"]["width"], doc["image"]["height"])
    assert (msg.camera_source, msg.fx, msg.fy, msg.cx, msg.cy) == tuple(
        doc["camera"][k] for k in ("source", "fx", "fy", "cx", "cy")
    )
    d = doc["depth"]
    assert (msg.depth_metric, msg.depth_source, msg.depth_valid_pixels, msg.depth_note) == (
        d["metric"],
        d["source"],
        d["valid_pixels"],
        d["note"] or "",
    )
    assert _close(
        [msg.depth_scale, msg.depth_shift_m, msg.depth_residual_m], [d["scale"], d["shift_m"], d["residual_m"]], 5
    )
    assert (msg.device, msg.precision, round(msg.latency_s, 4)) == ("cpu", "fp32", doc["latency_s"])
    assert len(msg.interactions) == len(doc["queries"])
    complete = 0
    for it, q in zip(msg.interactions, doc["queries"]):
        assert it.index + 1 == q["index"] and _close([it.point.x, it.point.y], q["point"], 2) and it.point.z == 0.0
        assert list(it.model_point) == q["model_point"]
        for head in ("movable", "rigid", "articulation", "action"):
            c = getattr(it, head)
            assert c.label == q[head]["label"] and list(c.classes) == list(q[head]["probs"])
            assert _close(c.probabilities, list(q[head]["probs"].values()), 6)
        assert _close(it.box, q["box"], 2) and _close(it.box_normalized, q["box_normalized"], 6)
        assert it.has_axis == (q["axis_segment"] is not None) and (
            not it.has_axis or _close(it.axis_2d, q["axis_segment"], 2)
        )
        assert _close(it.axis_params, q["axis_params"], 6) and _close(
            [it.affordance_peak.x, it.affordance_peak.y], q["affordance_peak"], 2
        )
        assert _close(it.affordance_max, q["affordance_max"], 6) and it.mask_area == q["mask_area"]
        grasp = q["grasp"]
        assert it.grasp_source == ("" if grasp is None else grasp["source"])
        assert it.has_grasp == (grasp is not None and grasp["point_m"] is not None)
        if it.has_grasp:
            assert _close([it.grasp_point.x, it.grasp_point.y, it.grasp_point.z], grasp["point_m"], 4)
            assert _close([it.grasp_pixel.x, it.grasp_pixel.y], grasp["pixel"], 2)
        assert it.has_surface_normal == (q["surface_normal"] is not None)
        if it.has_surface_normal:
            assert _close([it.surface_normal.x, it.surface_normal.y, it.surface_normal.z], q["surface_normal"], 4)
        assert it.has_rotation_axis == (q["axis_3d"] is not None)
        if it.has_rotation_axis:
            assert _close([it.axis_point.x, it.axis_point.y, it.axis_point.z], q["axis_3d"]["point_m"], 4)
            assert _close([it.axis_direction.x, it.axis_direction.y, it.axis_direction.z], q["axis_3d"]["direction"], 4)
        assert it.has_sliding_direction == (q["translation_direction"] is not None)
        if it.has_sliding_direction:
            assert _close(
                [it.sliding_direction.x, it.sliding_direction.y, it.sliding_direction.z], q["translation_direction"], 4
            )
        motion = q["motion"]
        assert it.motion_type == ("" if motion is None else motion["type"]) and it.path_unit == (
            "" if motion is None else motion["unit"]
        )
        if motion is not None:
            assert _close([[p.x, p.y, p.z] for p in it.grasp_path], motion["grasp_path_m"], 4) and _close(
                it.path_amounts, motion["amounts"], 4
            )
        assert it.note == (q["note"] or "")
        complete += it.has_grasp and (it.has_rotation_axis or it.has_sliding_direction) and bool(it.grasp_path)
    if which == "scenes":
        assert complete == 2  # the door rotates about its hinge, the drawer slides: every 3D field was compared


def test_depth_that_cannot_be_fitted_falls_back_to_the_prior_and_says_why(tiny_predictor, photos):
    rgb = photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    answer = answer_frame(tiny_predictor, rgb, np.array([[640.0, 360.0]]), sensor_depth=np.zeros((100, 100), np.uint16))
    assert answer.depth.metric is False and "not the same size" in answer.depth_note


def _scene_answer(tiny_predictor, photos) -> FrameAnswer:
    """Two queries whose 3D parts come from known synthetic scenes: a door (rotation), a drawer (translation)."""
    results = tiny_predictor.predict_image(photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"], [[100.0, 100.0], [200.0, 200.0]])
    door, drawer = scenes.door(), scenes.drawer_front()
    lifted = [
        Lifted(
            lift_interaction(
                door.mask,
                door.depth_m,
                door.intrinsics,
                "rotation",
                affordance=door.affordance_at(door.pixel(door.point(0.4, 0.0))),
                axis_segment_px=door.hinge_segment_px(),
                movable="one_hand",
            ),
            None,
        ),
        Lifted(
            lift_interaction(drawer.mask, drawer.depth_m, drawer.intrinsics, "translation", movable="one_hand"), None
        ),
    ]
    return FrameAnswer(results, lifted, None, door.intrinsics, None)


def test_markers_per_query_and_kind_after_deleteall(tiny_predictor, photos):
    answer = _scene_answer(tiny_predictor, photos)
    array = markers.answer_to_markers(answer, HEADER, lifetime_s=2.5)
    assert array.markers[0].action == Marker.DELETEALL
    by_ns = {m.ns: m for m in array.markers[1:]}
    assert set(by_ns) == {f"query_{k}/{kind}" for k in (1, 2) for kind in ("points", "grasp", "axis", "path", "label")}
    for m in array.markers[1:]:
        assert m.header.frame_id == HEADER.frame_id and m.header.stamp == HEADER.stamp
        assert (
            m.id == int(m.ns.split("/")[0].split("_")[1]) and m.lifetime.sec == 2 and m.lifetime.nanosec == 500_000_000
        )
    door_axis = by_ns["query_1/axis"]
    assert door_axis.type == Marker.ARROW
    d = np.array([[p.x, p.y, p.z] for p in door_axis.points])
    direction = (d[1] - d[0]) / np.linalg.norm(d[1] - d[0])
    assert abs(abs(direction[1]) - 1.0) < 0.01  # the door's hinge is vertical (y down)
    drawer_arrow = np.array([[p.x, p.y, p.z] for p in by_ns["query_2/axis"].points])
    assert (drawer_arrow[1] - drawer_arrow[0])[2] < 0  # the drawer slides out towards the camera
    assert by_ns["query_1/points"].type == Marker.POINTS and len(by_ns["query_1/points"].points) > 100
    assert by_ns["query_1/path"].type == Marker.LINE_STRIP and len(by_ns["query_1/path"].points) == 10
    assert by_ns["query_2/label"].text.startswith("2: ")


def test_evaluation_output_round_trips_exactly(answered, tiny_predictor):
    text = evaluation.evaluation_json(answered, tiny_predictor.depth, HEADER)
    stamp, points, prediction = evaluation.parse_evaluation(text)
    assert stamp == (12, 345) and points == [r.point for r in answered.results]
    np.testing.assert_array_equal(prediction.depth, tiny_predictor.depth)
    for inst, r in zip(prediction.instances, answered.results):
        np.testing.assert_array_equal(inst.mask, r.model_mask)
        np.testing.assert_array_equal(inst.affordance, r.affordance)
        np.testing.assert_array_equal(inst.axis_params, r.axis.params)
        assert inst.movable == r.movable.index and inst.articulation == r.articulation.index
    with pytest.raises(ValueError, match="evaluation message"):
        evaluation.parse_evaluation(text[: len(text) // 2])


def test_config_file_lists_every_parameter_with_its_default():
    tree = yaml.safe_load((REPO / "config" / "interaction_node.yaml").read_text())["/**/interaction_node"][
        "ros__parameters"
    ]

    def lookup(name: str):
        node = tree
        for part in name.split("."):
            node = node[part]
        return node

    for spec in parameters.SPECS:
        assert lookup(spec.name) == spec.default, spec.name
    flat = set()

    def walk(prefix: str, node: dict) -> None:
        for k, v in node.items():
            walk(f"{prefix}{k}.", v) if isinstance(v, dict) else flat.add(prefix + k)

    walk("", tree)
    assert flat == {spec.name for spec in parameters.SPECS}
