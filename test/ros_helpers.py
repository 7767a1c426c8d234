"""Test-side ROS plumbing: the colcon install's environment, a DDS domain per test, and a client
node that publishes inputs and collects the interaction node's outputs over real DDS."""

from __future__ import annotations

import itertools
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

REPO = Path(__file__).resolve().parents[1]
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
_domains = itertools.count()


def install_env() -> dict[str, str]:
    """os.environ plus what `source install/setup.bash` sets (AMENT_PREFIX_PATH, PYTHONPATH, ...)."""
    setup = REPO / "install" / "setup.bash"
    if not setup.is_file():
        raise RuntimeError(f"{setup} is missing: run scripts/setup (or scripts/test, which rebuilds it)")
    out = subprocess.run(["bash", "-c", f"source {setup} && env -0"], capture_output=True, check=True).stdout
    return dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)


def new_domain_id() -> int:
    """A ROS_DOMAIN_ID (1..101) unlikely to be shared with a parallel test run or another test."""
    return 1 + (os.getpid() * 7 + next(_domains)) % 101


class Client:
    """A node in this process on `domain_id`, with its own rclpy context."""

    def __init__(self, domain_id: int, name: str = "test_client") -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list[Any]] = {}

    def publisher(self, msg_type: type, topic: str, qos: QoSProfile = RELIABLE) -> Any:
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type: type, topic: str, qos: QoSProfile = RELIABLE) -> list[Any]:
        """Messages on `topic` accumulate in the returned list (and in `received[topic]`)."""
        bucket = self.received.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, bucket.append, qos)
        return bucket

    def spin_until(self, condition: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
