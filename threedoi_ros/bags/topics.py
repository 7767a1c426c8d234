"""Topic names, message types and QoS of the bag harness, in one place.

An input bag holds camera-like topics (what a driver and a clicking user would publish) and the
ground truth beside them; only the camera topics and the queries are ever played to the node, so
ground-truth depth never reaches it. Every stream is reliable: a replay must not lose frames
(docs/ros-conventions.md: best effort loses most large images between processes).
"""

from __future__ import annotations

from dataclasses import dataclass

IMAGE = "/camera/image_raw"
COMPRESSED_IMAGE = "/camera/image_raw/compressed"
CAMERA_INFO = "/camera/camera_info"
QUERY_POINTS = "/threedoi/query_points"
GROUND_TRUTH = "/threedoi/ground_truth"
DEPTH_GROUND_TRUTH = "/threedoi/ground_truth/depth"
# One message, written last: what the bag holds as a whole (content.BagDescription).
DESCRIPTION = "/threedoi/bag_description"
# Written by `bag eval` into its recording: one JSON line per replayed frame (sent, answered, latency).
REPLAY_LOG = "/threedoi/replay"

FRAME_ID = "camera_optical_frame"

TYPES = {
    IMAGE: "sensor_msgs/msg/Image",
    COMPRESSED_IMAGE: "sensor_msgs/msg/CompressedImage",
    CAMERA_INFO: "sensor_msgs/msg/CameraInfo",
    QUERY_POINTS: "geometry_msgs/msg/PolygonStamped",
    GROUND_TRUTH: "std_msgs/msg/String",
    DEPTH_GROUND_TRUTH: "sensor_msgs/msg/Image",
    DESCRIPTION: "std_msgs/msg/String",
    REPLAY_LOG: "std_msgs/msg/String",
}

# Bag topic -> the node's input it is played to (the node's relative topic names, remapped).
NODE_INPUTS = {
    IMAGE: "image",
    COMPRESSED_IMAGE: "image/compressed",
    CAMERA_INFO: "camera_info",
    QUERY_POINTS: "query_points",
}
PLAYED = tuple(NODE_INPUTS)

NODE_NAME = "interaction_node"
EVALUATION = "evaluation"  # the node's ~/evaluation, the output that is scored
# The node's outputs published for some answers only (metric depth needs a depth image): a recording
# does not wait for one of them per answer.
OCCASIONAL_OUTPUTS = ("depth/image", "depth/camera_info")
# Topics a node publishes that are ROS plumbing, not answers: never recorded.
INFRASTRUCTURE = ("/rosout", "/parameter_events")
INFRASTRUCTURE_SUFFIXES = ("/transition_event",)


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile in plain values, turned into rclpy's or rosbags' form where it is used."""

    reliable: bool = True
    depth: int = 10
    transient_local: bool = False


# Offered in the input bag's metadata (what `ros2 bag play` offers) and by the harness' player.
PLAYBACK_QOS = QosSpec(reliable=True, depth=10)
# The harness' subscriptions to the node's outputs: deep enough that a burst of answers is kept.
RECORD_QOS = QosSpec(reliable=True, depth=100)
# The description is latched, so a late subscriber to a `ros2 bag play` still gets it.
DESCRIPTION_QOS = QosSpec(reliable=True, depth=1, transient_local=True)


def output_topic(node: str, name: str) -> str:
    """The absolute name of a node's private output (`/ns/node` + `/name`)."""
    return f"{node.rstrip('/')}/{name}"


def is_infrastructure(topic: str) -> bool:
    return topic in INFRASTRUCTURE or topic.endswith(INFRASTRUCTURE_SUFFIXES)
