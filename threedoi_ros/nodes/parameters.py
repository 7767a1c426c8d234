"""The interaction node's parameters: declared with descriptions, defaults and ranges.

config/interaction_node.yaml lists every one of them with its default; keep the two in step
(a test checks it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

# The node's input topics, relative to its namespace (remap them to the camera's).
INPUT_TOPICS = (
    "image",
    "image/compressed",
    "camera_info",
    "depth",
    "query_point",
    "query_point_stamped",
    "query_points",
)

# Each output's switch is publish.<name>; its topic is ~/<name> with "_" read as "/" (e.g.
# ~/overlay/compressed). An output switched on is still computed and published only while it has
# subscribers. `depth` (~/depth/image) also switches ~/depth/camera_info, published beside it.
OUTPUTS = (
    "masks",
    "affordance",
    "affordance_color",
    "depth",
    "depth_relative",
    "overlay",
    "overlay_compressed",
    "markers",
    "interactions",
    "interactions_json",
    "evaluation",
)
OUTPUT_DESCRIPTIONS = {
    "masks": "mono8 label image: 0 background, k the mask of query k",
    "affordance": "32FC1 affordance probability, the per-pixel maximum over the queries",
    "affordance_color": "bgr8 affordance heat drawn on the image",
    "depth": "32FC1 metres on ~/depth/image, only when fitted to a registered depth image, with ~/depth/camera_info",
    "depth_relative": "32FC1 depth from the authors' prior: metres only plausible, never metric",
    "overlay": "bgr8 picture of every answer on the image (rqt_image_view)",
    "overlay_compressed": "the overlay as JPEG (CompressedImage), for viewing over Wi-Fi",
    "markers": "MarkerArray of the 3D interactions for RViz",
    "interactions": "threedoi_msgs/InteractionArray, the typed answers",
    "interactions_json": "the answers as JSON (schema threedoi_ros/interactions v1) for tools without threedoi_msgs",
    "evaluation": "per-query model-frame data for offline scoring",
}


# image_transport's convention: an image topic's camera info is `camera_info` beside it, so the
# metric depth is ~/depth/image and depth_image_proc pairs it with ~/depth/camera_info unremapped.
SPECIAL_TOPICS = {"depth": "~/depth/image", "depth_camera_info": "~/depth/camera_info"}


def output_topic(name: str) -> str:
    """The private topic of an output: `overlay_compressed` -> `~/overlay/compressed`, `depth` ->
    `~/depth/image`, the camera info published with it (`depth_camera_info`) `~/depth/camera_info`."""
    return SPECIAL_TOPICS.get(name, "~/" + name.replace("_", "/"))


@dataclass(frozen=True)
class Spec:
    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True  # most settings take effect at configure/activate; changing them live is refused


SPECS: tuple[Spec, ...] = (
    Spec(
        "checkpoint",
        "~/.cache/threedoi_ros/checkpoint_20230515.pth",
        "3DOI checkpoint file (as released, a state dict or .safetensors); 'synthetic:tiny' or "
        "'synthetic:vit_b' names synthetic test weights explicitly (meaningless answers)",
    ),
    Spec("device", "cpu", "where the model runs", choices=("cpu", "cuda", "auto")),
    Spec(
        "precision",
        "auto",
        "auto: bf16 (fast path) where the CPU has a native bf16 unit that measures faster, bf16/fp16 on CUDA, "
        "else fp32; fp32 is the exact path",
        choices=("auto", "fp32", "bf16", "fp16"),
    ),
    Spec("threads", 0, "CPU threads for inference; 0: one per physical core", range=(0, 256)),
    Spec("autostart", True, "configure and activate at start-up; false waits for lifecycle transitions"),
    Spec(
        "image_transport",
        "raw",
        "raw: subscribe to `image`; compressed: to `image/compressed` (jpeg or png)",
        choices=("raw", "compressed"),
    ),
    Spec(
        "image_reliability",
        "best_effort",
        "QoS reliability of the image, camera_info and depth subscriptions. best_effort (sensor data) matches "
        "every publisher but loses large frames over DDS; reliable loses none but does not match best-effort "
        "publishers",
        choices=("best_effort", "reliable"),
    ),
    Spec("image_depth", 5, "QoS history depth of the image, camera_info and depth subscriptions", range=(1, 1000)),
    Spec("query_depth", 10, "QoS history depth of the query subscriptions (always reliable)", range=(1, 1000)),
    Spec("output_depth", 5, "QoS history depth of the outputs", range=(1, 1000)),
    Spec(
        "output_reliability",
        "reliable",
        "QoS reliability of the outputs. reliable matches both kinds of subscriber and loses nothing; best_effort "
        "matches only best-effort subscribers and never resends a lost fragment",
        choices=("reliable", "best_effort"),
    ),
    Spec(
        "tracking",
        False,
        "keep the last query set active and answer it on every new frame; false answers each query once",
        read_only=False,
    ),
    Spec(
        "stamp_tolerance",
        0.0,
        "seconds: a stamped query, a depth image or a camera info matches a colour image this close in time (0: exact)",
        range=(0.0, 10.0),
        read_only=False,
    ),
    Spec(
        "query_timeout",
        2.0,
        "seconds a stamped query waits for its image before it is dropped (and a frame for its own camera info when "
        "the latest is for another image size)",
        range=(0.01, 3600.0),
        read_only=False,
    ),
    Spec(
        "frame_cache",
        30,
        "recent colour frames (and as many depth images and camera infos) kept for stamped queries",
        range=(1, 1000),
    ),
    Spec(
        "max_queries",
        32,
        "query points one message or request may ask; a message with more is refused whole (logged)",
        range=(1, 255),
    ),
    Spec(
        "max_image_pixels",
        4096 * 4096,
        "width x height above which an image, depth image or request is refused (logged) before it is decoded",
        range=(1, 1 << 28),
    ),
    Spec(
        "pending_queries",
        16,
        "queries waiting for inference, and stamped queries waiting for their images, before the oldest is dropped",
        range=(1, 1000),
    ),
    *(
        Spec(
            f"publish.{name}",
            name != "evaluation",
            f"offer {output_topic(name)} ({OUTPUT_DESCRIPTIONS[name]}); computed only while subscribed",
        )
        for name in OUTPUTS
    ),
    Spec("overlay_jpeg_quality", 80, "JPEG quality of ~/overlay/compressed", range=(1, 100), read_only=False),
    Spec("motion.steps", 10, "poses in each motion proposal", range=(2, 200), read_only=False),
    Spec(
        "motion.max_rotation",
        1.8,
        "radians a rotating part opens in the proposal (the authors' animation)",
        range=(0.01, 6.3),
        read_only=False,
    ),
    Spec(
        "motion.max_translation",
        0.40,
        "metres a sliding part opens in the proposal",
        range=(0.001, 5.0),
        read_only=False,
    ),
    Spec(
        "marker_lifetime",
        5.0,
        "seconds before RViz drops markers that were not refreshed (0: forever)",
        range=(0.0, 3600.0),
        read_only=False,
    ),
    Spec("diagnostics_period", 5.0, "seconds between /diagnostics messages and status log lines", range=(0.1, 3600.0)),
)


def _descriptor(spec: Spec) -> ParameterDescriptor:
    text = spec.description + (f" ({', '.join(spec.choices)})" if spec.choices else "")
    d = ParameterDescriptor(description=text, read_only=spec.read_only)
    if spec.range is not None and isinstance(spec.default, int) and not isinstance(spec.default, bool):
        d.integer_range = [IntegerRange(from_value=int(spec.range[0]), to_value=int(spec.range[1]), step=1)]
    elif spec.range is not None:
        d.floating_point_range = [
            FloatingPointRange(from_value=float(spec.range[0]), to_value=float(spec.range[1]), step=0.0)
        ]
    return d


def declare(node: Node) -> None:
    for spec in SPECS:
        node.declare_parameter(spec.name, spec.default, _descriptor(spec))


@dataclass(frozen=True)
class Settings:
    """The parameters as read at configure time."""

    values: dict[str, Any]

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    def publishes(self, output: str) -> bool:
        return bool(self.values[f"publish.{output}"])

    def image_qos(self) -> QoSProfile:
        reliability = (
            ReliabilityPolicy.RELIABLE if self["image_reliability"] == "reliable" else ReliabilityPolicy.BEST_EFFORT
        )
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(self["image_depth"]), reliability=reliability)

    def query_qos(self) -> QoSProfile:
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=int(self["query_depth"]), reliability=ReliabilityPolicy.RELIABLE
        )

    def output_qos(self) -> QoSProfile:
        reliability = (
            ReliabilityPolicy.RELIABLE if self["output_reliability"] == "reliable" else ReliabilityPolicy.BEST_EFFORT
        )
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(self["output_depth"]), reliability=reliability)


def read(node: Node) -> Settings:
    """Current values, with choices checked (ranges are enforced by rclpy itself)."""
    values = {spec.name: node.get_parameter(spec.name).value for spec in SPECS}
    for spec in SPECS:
        if spec.choices and values[spec.name] not in spec.choices:
            raise ValueError(f"parameter {spec.name}: {values[spec.name]!r} is not one of {', '.join(spec.choices)}")
    return Settings(values)
