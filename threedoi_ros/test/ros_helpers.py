"""Test-side ROS plumbing: the colcon install's environment, a DDS domain per test, and a client
node that publishes inputs and collects the interaction node's outputs over real DDS."""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rclpy.qos import QoSProfile, ReliabilityPolicy

from bags.graph import Harness
from nodes.launcher import workspace_env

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
