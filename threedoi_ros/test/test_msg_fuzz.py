"""Any message field value (issue 24): every conversion in msg_adapters either converts a message
correctly or raises ValueError with a one-line reason; never another exception, never a NaN.

The messages are rclpy's own classes, so every value is one DDS can deliver (uint32 sizes, any
float, any byte string); seeded, so a failure reproduces.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from geometry_msgs.msg import Point, Point32, PointStamped, PolygonStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from msg_adapters import camera_info, image, interaction_msgs, queries
from threedoi_msgs.srv import QueryInteractions
from threedoi_ros.geometry import sensor_depth_to_metres
from threedoi_ros.inference.frame import camera_for_image
from threedoi_ros.inference.preprocess import InputLimits
from threedoi_ros.io.images import declared_size

pytestmark = pytest.mark.usefixtures("subnormal_floats")

FUZZ = settings(max_examples=300, deadline=None, derandomize=True)
UINT32 = 2**32 - 1

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
sizes = st.one_of(st.integers(0, 12), st.sampled_from([UINT32, 2**16, 65_537]))
encodings = st.one_of(
    st.sampled_from(sorted(image.COLOR_ENCODINGS) + sorted(image.DEPTH_ENCODINGS)), st.text(max_size=8)
)


def _one_line(exc: BaseException) -> bool:
    return bool(str(exc)) and "\n" not in str(exc)


@st.composite
def images(draw: st.DrawFn) -> Image:
    """An Image whose fields are each plausible or not: sizes, step, data length, byte order."""
    encoding = draw(encodings)
    width, height = draw(sizes), draw(sizes)
    pixel = {"mono8": 1, "16UC1": 2, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "32FC1": 4}.get(encoding, 3)
    step = draw(st.one_of(st.just(min(width * pixel, UINT32)), st.integers(0, 64), st.just(UINT32)))
    natural = step * height if step * height <= 4096 else draw(st.integers(0, 64))
    length = draw(st.one_of(st.just(natural), st.integers(0, 80)))
    data = draw(st.binary(min_size=length, max_size=length))
    return Image(
        height=height, width=width, encoding=encoding, is_bigendian=draw(st.integers(0, 1)), step=step, data=data
    )


def _expected_rows(msg: Image, pixel: int, dtype: np.dtype) -> np.ndarray:
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, : msg.width * pixel]
    values = np.ascontiguousarray(rows).view(dtype)
    return values.byteswap() if msg.is_bigendian and dtype.itemsize > 1 else values


@FUZZ
@given(msg=images())
def test_any_image_message_is_rgb_or_a_one_line_refusal(msg):
    try:
        rgb = image.image_to_rgb(msg, max_pixels=10_000)
    except ValueError as exc:
        assert _one_line(exc)
        return
    assert rgb.dtype == np.uint8 and rgb.shape == (msg.height, msg.width, 3)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[msg.encoding]
    raw = _expected_rows(msg, channels, np.dtype(np.uint8)).reshape(msg.height, msg.width, channels)
    first = {"rgb8": 0, "bgr8": 2, "rgba8": 0, "bgra8": 2, "mono8": 0}[msg.encoding]
    np.testing.assert_array_equal(rgb[..., 0], raw[..., first])


@FUZZ
@given(msg=images())
def test_any_depth_message_is_depth_or_a_one_line_refusal_and_never_nan_metres(msg):
    try:
        depth = image.depth_to_array(msg, max_pixels=10_000)
    except ValueError as exc:
        assert _one_line(exc)
        return
    dtype = image.DEPTH_ENCODINGS[msg.encoding]
    assert depth.shape == (msg.height, msg.width) and depth.dtype == dtype
    np.testing.assert_array_equal(depth, _expected_rows(msg, dtype.itemsize, dtype.newbyteorder("=")))
    metres = sensor_depth_to_metres(depth)
    assert np.isfinite(metres).all() and (metres >= 0).all()


def test_an_image_over_the_pixel_limit_is_refused_before_its_data_is_read():
    huge = Image(height=UINT32, width=UINT32, encoding="rgb8", step=UINT32, data=b"")
    with pytest.raises(ValueError, match="more than the 16777216 pixels allowed"):
        image.image_to_rgb(huge)
    with pytest.raises(ValueError, match="more than the 100 pixels allowed"):
        image.depth_to_array(Image(height=11, width=10, encoding="32FC1", step=40, data=bytes(440)), max_pixels=100)


def _encoded(fmt: str, width: int = 20, height: int = 16) -> bytes:
    rgb = np.random.default_rng(width * height).integers(0, 256, (height, width, 3), np.uint8)
    return cv2.imencode(f".{fmt}", rgb)[1].tobytes()


@st.composite
def compressed(draw: st.DrawFn) -> CompressedImage:
    """A CompressedImage: random bytes, or a real JPEG/PNG cut short or with bytes overwritten."""
    fmt = draw(st.sampled_from(["jpeg", "png", "jpg", "bgr8; jpeg compressed bgr8", "tiff", ""]))
    real = _encoded("png" if "png" in fmt else "jpg")
    data = draw(
        st.one_of(
            st.binary(max_size=64),
            st.integers(0, len(real)).map(lambda n: real[:n]),
            st.tuples(st.integers(0, len(real) - 1), st.binary(min_size=1, max_size=8)).map(
                lambda cut: real[: cut[0]] + cut[1] + real[cut[0] + len(cut[1]) :]
            ),
        )
    )
    return CompressedImage(format=fmt, data=data)


@FUZZ
@given(msg=compressed())
def test_any_compressed_image_is_rgb_or_a_one_line_refusal(msg):
    try:
        rgb = image.compressed_to_rgb(msg, max_pixels=10_000)
    except ValueError as exc:
        assert _one_line(exc)
        return
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.shape[0] * rgb.shape[1] <= 10_000


@pytest.mark.parametrize("fmt", ["jpg", "png"])
def test_a_compressed_image_declaring_too_many_pixels_is_refused_before_decoding(fmt):
    data = _encoded(fmt, width=40, height=30)
    assert declared_size(data) == (40, 30)
    with pytest.raises(ValueError, match="40x30 image is more than the 1000 pixels allowed"):
        image.compressed_to_rgb(CompressedImage(format=fmt.replace("jpg", "jpeg"), data=data), max_pixels=1000)
    assert image.compressed_to_rgb(CompressedImage(format="png" if fmt == "png" else "jpeg", data=data)).shape == (
        30,
        40,
        3,
    )


@FUZZ
@given(
    k=st.lists(any_float, min_size=0, max_size=10),
    width=sizes,
    height=sizes,
    image_size=st.tuples(st.integers(1, 4000), st.integers(1, 4000)),
)
def test_any_camera_info_gives_finite_intrinsics_or_a_one_line_refusal(k, width, height, image_size):
    msg = CameraInfo(width=width, height=height)
    if len(k) == 9:
        msg.k = k
    try:
        intrinsics = camera_for_image(camera_info.camera_info_to_intrinsics(msg), *image_size)
    except ValueError as exc:
        assert _one_line(exc)
        return
    values = [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy]
    assert all(math.isfinite(v) for v in values) and intrinsics.fx > 0 and intrinsics.fy > 0
    assert intrinsics.size == (image_size[1], image_size[0])


@FUZZ
@given(
    xy=st.lists(st.tuples(any_float, any_float), max_size=300),
    stamp=st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(0, UINT32)),
)
def test_any_query_message_gives_finite_points_or_a_one_line_refusal(xy, stamp):
    polygon = PolygonStamped()
    polygon.header.stamp.sec, polygon.header.stamp.nanosec = stamp
    polygon.polygon.points = [Point32(x=x, y=y) for x, y in xy]  # float32 fields: huge values become inf
    point = PointStamped()
    point.header = polygon.header
    if xy:
        point.point = Point(x=xy[0][0], y=xy[0][1])
    for parse, msg in (
        (lambda m: queries.from_polygon_stamped(m, max_points=32), polygon),
        (queries.from_point_stamped, point),
        (queries.from_point, point.point),
    ):
        try:
            query = parse(msg)
        except ValueError as exc:
            assert _one_line(exc)
            continue
        assert query.points.dtype == np.float64 and np.isfinite(query.points).all()
        assert 1 <= len(query.points) <= 32
        assert query.stamp in (None, stamp)


def test_a_polygon_of_more_points_than_allowed_is_refused_naming_both_numbers():
    polygon = PolygonStamped()
    polygon.polygon.points = [Point32(x=1.0, y=1.0)] * 5000
    with pytest.raises(ValueError, match="5000 points, more than the 32 queries allowed"):
        queries.from_polygon_stamped(polygon, max_points=32)


@FUZZ
@given(
    msg=images(),
    depth=images(),
    k=st.lists(any_float, min_size=9, max_size=9),
    xy=st.lists(st.tuples(any_float, any_float), max_size=40),
)
def test_any_service_request_is_a_checked_query_or_a_one_line_refusal(msg, depth, k, xy):
    request = QueryInteractions.Request(image=msg, depth=depth, points=[Point(x=x, y=y) for x, y in xy])
    request.camera_info.k = k
    request.camera_info.width, request.camera_info.height = msg.width, msg.height
    limits = InputLimits(max_pixels=10_000, max_queries=32)
    try:
        query = interaction_msgs.service_query(request, limits)
    except ValueError as exc:
        assert _one_line(exc)
        return
    height, width = query.rgb.shape[:2]
    assert 1 <= len(query.points) <= 32 and np.isfinite(query.points).all()
    assert ((query.points >= 0) & (query.points < [width, height])).all()
    assert query.depth is None or query.depth.shape == (height, width)
