"""Test-side ROS plumbing: the colcon install's environment, a DDS domain per test, a client node
that publishes inputs and collects the interaction node's outputs over real DDS, and the
interaction node under test with what a test waits for (its diagnostics, its answers).

Outputs are computed only for listeners, so before a test asks anything it waits until the node
itself reports (diagnostics, "outputs subscribed") every output the test subscribed to: waiting
for the test's side of the match alone would race the node's side."""

from __future__ import annotations

import contextlib
import itertools
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from bags.graph import Harness
from nodes import parameters
from nodes.interaction_node import DEPENDENT_OUTPUTS
from nodes.launcher import NodeProcess, workspace_env

WORKSPACE = Path(__file__).resolve().parents[2]  # the repository root, where scripts/setup builds install/
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
_domains = itertools.count()


def install_env() -> dict[str, str]:
    """The environment of `source install/setup.bash` in this repository."""
    return workspace_env(WORKSPACE / "install")


def new_domain_id() -> int:
    """A ROS_DOMAIN_ID (1..101) unlikely to be shared with a parallel test run or another test."""
    return 1 + (os.getpid() * 7 + next(_domains)) % 101


class Client:
    """A node in this process on `domain_id` (the bag harness' node), with typed publishers and
    subscriptions whose messages accumulate in `received[topic]`."""

    def __init__(self, domain_id: int, name: str = "test_client") -> None:
        self.harness = Harness(name, domain_id=domain_id)
        self.node = self.harness.node
        self.received: dict[str, list[Any]] = {}

    def publisher(self, msg_type: type, topic: str, qos: QoSProfile = RELIABLE) -> Any:
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type: type, topic: str, qos: QoSProfile = RELIABLE) -> list[Any]:
        bucket = self.received.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, bucket.append, qos)
        return bucket

    def spin_until(self, condition: Callable[[], bool], timeout: float) -> bool:
        return self.harness.spin_until(condition, timeout)

    def spin_for(self, seconds: float) -> None:
        self.harness.spin_for(seconds)

    def close(self) -> None:
        self.harness.close()


FRAME = "camera_color_optical_frame"
BASE = {"checkpoint": "synthetic:tiny", "precision": "fp32", "image_reliability": "reliable", "diagnostics_period": 0.5}
OUT = "/interaction_node/"


def header(sec: int, nanosec: int = 0) -> Header:
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=FRAME)


JSON = OUT + "interactions/json"


def interactions_for(client: Client) -> list[dict]:
    """The JSON answers received so far (tests that read answers subscribe to ~/interactions/json)."""
    return [json.loads(m.data) for m in client.received.get(JSON, [])]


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


def diagnostics_values(client: Client) -> dict[str, str]:
    """The node's latest diagnostics values ({} before the first message)."""
    arrays = client.received.get("/diagnostics", [])
    return {kv.key: kv.value for kv in arrays[-1].status[0].values} if arrays else {}


def diagnostic(client: Client, key: str) -> int:
    """The node's latest published count for `key` (0 before the first diagnostics message, or
    for a "published <output>" count of an output never published)."""
    return int(diagnostics_values(client).get(key, 0))


def subscribed_outputs(client: Client) -> set[str]:
    """The node's outputs the test subscribed to, by output name (~/overlay/compressed ->
    overlay_compressed, ~/depth/image -> depth), as its diagnostics list them."""
    names = {parameters.output_topic(n)[2:]: n for n in (*parameters.OUTPUTS, *DEPENDENT_OUTPUTS["depth"])}
    return {names[topic[len(OUT) :]] for topic in client.received if topic.startswith(OUT)}


def wait_ready(node: NodeProcess, client: Client, publisher, timeout: float = 60.0) -> None:
    """Until the node subscribes to `publisher` and reports each of the test's subscriptions to its outputs."""

    def ready() -> bool:
        listed = diagnostics_values(client).get("outputs subscribed")
        return (
            publisher.get_subscription_count() > 0
            and listed is not None
            and subscribed_outputs(client) <= set(listed.split(", "))
        )

    assert client.spin_until(ready, timeout), node.output()


def seen_frames(client: Client, n: int, timeout: float = 30.0) -> None:
    """Wait until the node has taken in `n` frames, so that a click (which means "the latest
    image") has an image to apply to."""
    assert client.spin_until(lambda: diagnostic(client, "frames in") >= n, timeout)


def answered(client: Client, n: int, timeout: float = 60.0) -> list[dict]:
    assert client.spin_until(lambda: len(client.received.get(JSON, [])) >= n, timeout)
    return interactions_for(client)
