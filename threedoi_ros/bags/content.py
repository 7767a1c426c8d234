"""What a packed bag holds: the messages of one frame, the ground-truth document beside them, and
the one message describing the whole bag.

Messages are rosbags' dataclasses (Jazzy definitions), built with the same msg_adapters writers the
node uses, so a bag's image is byte for byte what a camera driver would publish.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from msg_adapters.image import array_to_image
from msg_adapters.messages import make_message
from threedoi_ros.dataset import DatasetError, ImageAnnotation, parse_entry
from threedoi_ros.geometry import Intrinsics

from .bagfile import message_class
from .topics import FRAME_ID

GROUND_TRUTH_SCHEMA = "threedoi_ros/ground_truth"
BAG_SCHEMA = "threedoi_ros/bag"
VERSION = 1
CAMERA_SOURCES = ("point_info", "calibration", "default")


def header(stamp_ns: int, frame_id: str = FRAME_ID) -> object:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    time = message_class("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)
    return message_class("std_msgs/msg/Header")(stamp=time, frame_id=frame_id)


def rgb_image(rgb: np.ndarray, hdr: object) -> object:
    return array_to_image(rgb, "rgb8", hdr, message_class("sensor_msgs/msg/Image"))


def compressed_image(data: bytes, fmt: str, hdr: object) -> object:
    """The file's own bytes; `fmt` as image_transport names it ("jpeg" or "png")."""
    return make_message(message_class("sensor_msgs/msg/CompressedImage"), header=hdr, format=fmt, data=data)


def depth_image(metres: np.ndarray, hdr: object) -> object:
    """32FC1 metres; invalid pixels (negative in the authors' data) become NaN, as ROS depth images mark them."""
    depth = np.asarray(metres, dtype=np.float32)
    return array_to_image(
        np.where(depth > 0, depth, np.float32(np.nan)).astype(np.float32),
        "32FC1",
        hdr,
        message_class("sensor_msgs/msg/Image"),
    )


def camera_info(intrinsics: Intrinsics, hdr: object) -> object:
    """A pinhole CameraInfo without distortion (K, and P = [K | 0])."""
    k = np.array([intrinsics.fx, 0.0, intrinsics.cx, 0.0, intrinsics.fy, intrinsics.cy, 0.0, 0.0, 1.0])
    p = np.array([intrinsics.fx, 0.0, intrinsics.cx, 0.0, 0.0, intrinsics.fy, intrinsics.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    roi = message_class("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return message_class("sensor_msgs/msg/CameraInfo")(
        header=hdr,
        height=intrinsics.height,
        width=intrinsics.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=k,
        r=np.eye(3).ravel(),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def query_points(points: Sequence[tuple[float, float]], hdr: object) -> object:
    """PolygonStamped whose vertices are the query pixels, in order (what the node's query_points takes)."""
    point = message_class("geometry_msgs/msg/Point32")
    polygon = message_class("geometry_msgs/msg/Polygon")(
        points=[point(x=float(x), y=float(y), z=0.0) for x, y in points]
    )
    return message_class("geometry_msgs/msg/PolygonStamped")(header=hdr, polygon=polygon)


def string(text: str) -> object:
    return message_class("std_msgs/msg/String")(data=text)


@dataclass(frozen=True)
class FrameTruth:
    """The ground truth of one frame: the authors' entry plus what scoring needs to place it."""

    index: int  # position in the bag, from 0
    stamp: tuple[int, int]  # (sec, nanosec) of the image it annotates (a String has no header)
    dataset: str
    split: str
    width: int  # pixels of the original image
    height: int
    annotation: ImageAnnotation
    query_points: tuple[tuple[float, float], ...]  # pixels, one per instance, as published
    camera: str  # where the CameraInfo came from (CAMERA_SOURCES)
    depth: bool  # a metric depth ground truth image has the same stamp

    @property
    def name(self) -> str:
        return self.annotation.name

    def to_json(self) -> str:
        doc = {
            "schema": GROUND_TRUTH_SCHEMA,
            "version": VERSION,
            "index": self.index,
            "stamp": {"sec": self.stamp[0], "nanosec": self.stamp[1]},
            "dataset": self.dataset,
            "split": self.split,
            "image": {"width": self.width, "height": self.height},
            "camera": self.camera,
            "depth": self.depth,
            "query_points": [list(p) for p in self.query_points],
            **self.annotation.to_dict(),
        }
        return json.dumps(doc, allow_nan=False)


def _field(doc: Mapping, key: str, kind: type | tuple[type, ...]) -> object:
    value = doc.get(key)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is int:
        raise ValueError(f"{key}: expected {getattr(kind, '__name__', kind)}, got {value!r}")
    return value


def _document(text: str, schema: str) -> dict:
    """A JSON message of one of our schemas (current version), or ValueError saying why not."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("schema") != schema or doc.get("version") != VERSION:
        raise ValueError(f"not a {schema} v{VERSION} document")
    return doc


def parse_frame_truth(text: str) -> FrameTruth:
    """A ground-truth message's text -> FrameTruth; ValueError saying what is wrong."""
    doc = _document(text, GROUND_TRUTH_SCHEMA)
    index = _field(doc, "index", int)
    stamp = _field(doc, "stamp", dict)
    sec, nanosec = _field(stamp, "sec", int), _field(stamp, "nanosec", int)
    image = _field(doc, "image", dict)
    width, height = _field(image, "width", int), _field(image, "height", int)
    camera = _field(doc, "camera", str)
    if camera not in CAMERA_SOURCES:
        raise ValueError(f"camera: expected one of {', '.join(CAMERA_SOURCES)}, got {camera!r}")
    try:
        annotation = parse_entry(doc, index)
    except DatasetError as exc:
        raise ValueError(str(exc)) from None
    raw_points = _field(doc, "query_points", list)
    points = []
    for p in raw_points:
        if (
            not isinstance(p, list)
            or len(p) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in p)
        ):
            raise ValueError(f"query_points: expected [x, y] pixels, got {p!r}")
        points.append((float(p[0]), float(p[1])))
    if len(points) != len(annotation.instances):
        raise ValueError(f"query_points: {len(points)} points for {len(annotation.instances)} instances")
    return FrameTruth(
        index=index,
        stamp=(sec, nanosec),
        dataset=str(_field(doc, "dataset", str)),
        split=str(_field(doc, "split", str)),
        width=width,
        height=height,
        annotation=annotation,
        query_points=tuple(points),
        camera=camera,
        depth=bool(_field(doc, "depth", bool)),
    )


@dataclass(frozen=True)
class BagDescription:
    """The bag as a whole (one message on topics.DESCRIPTION, written after the frames, like MCAP's own
    summary): what was packed and what was left out."""

    dataset: str | None  # None for a folder of the user's own images
    split: str | None
    frames: int
    skipped: tuple[str, ...]  # "image: reason" for each entry left out with --skip-bad
    ground_truth: bool

    def to_json(self) -> str:
        return json.dumps(
            {
                "schema": BAG_SCHEMA,
                "version": VERSION,
                "dataset": self.dataset,
                "split": self.split,
                "frames": self.frames,
                "skipped": list(self.skipped),
                "ground_truth": self.ground_truth,
            }
        )


def parse_description(text: str) -> BagDescription:
    doc = _document(text, BAG_SCHEMA)
    skipped = doc.get("skipped")
    if not isinstance(skipped, list) or not all(isinstance(s, str) for s in skipped):
        raise ValueError(f"skipped: expected a list of strings, got {skipped!r}")
    dataset, split = doc.get("dataset"), doc.get("split")
    if not all(v is None or isinstance(v, str) for v in (dataset, split)):
        raise ValueError("dataset and split: expected names or null")
    return BagDescription(
        dataset, split, int(_field(doc, "frames", int)), tuple(skipped), bool(_field(doc, "ground_truth", bool))
    )
