"""The harness' own ROS 2 node, in its own rclpy context, spun from the caller's thread: publishers
for the replayed topics, raw subscriptions for the recording, and questions about the graph.

The domain is the environment's ROS_DOMAIN_ID, as for any ROS tool, so that the node the harness
starts (or attaches to) and a user's rqt_image_view see the same topics.
"""

from __future__ import annotations

import importlib
import os
import time
from collections.abc import Callable
from typing import Any

import rclpy
from rcl_interfaces.srv import GetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from .topics import QosSpec

SPIN_S = 0.02  # longest wait of one spin step: a condition no callback changes is rechecked this often


def message_type(msgtype: str) -> type:
    """rclpy's class for "pkg/msg/Name", or ValueError when that package is not installed."""
    package, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {msgtype} is not installed for rclpy") from None


def rclpy_qos(spec: QosSpec) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if spec.transient_local else DurabilityPolicy.VOLATILE,
    )


def _qos_time(duration: Any) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def offered_qos(profile: QoSProfile) -> Qos:
    """A publisher's QoS (as discovery reports it) in the form rosbag2 records it."""
    return Qos(
        history=QosHistory[profile.history.name],
        depth=int(profile.depth),
        reliability=QosReliability[profile.reliability.name],
        durability=QosDurability[profile.durability.name],
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness[profile.liveliness.name],
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def split_name(full_name: str) -> tuple[str, str]:
    """ "/ns/node" -> ("node", "/ns")."""
    namespace, _, name = full_name.rstrip("/").rpartition("/")
    return name, namespace or "/"


class Harness:
    """One node on the environment's domain (or `domain_id`), with an executor spun by `spin_until`."""

    def __init__(self, name: str = f"threedoi_bag_harness_{os.getpid()}", domain_id: int | None = None) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)  # None: ROS_DOMAIN_ID
        self.node = Node(name, context=self.context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.domain_id = self.context.get_domain_id()

    def spin_until(self, condition: Callable[[], bool], timeout_s: float, step_s: float = SPIN_S) -> bool:
        """Process callbacks until `condition()` holds (True) or `timeout_s` passes (False).

        `condition` is rechecked after each callback and at least every `step_s`; a condition that
        only callbacks change can take a long step, so the waiting process stays off the CPU (each
        empty wake-up costs about 1 ms of Python).
        """
        deadline = time.monotonic() + timeout_s
        while not condition():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.executor.spin_once(timeout_sec=min(step_s, remaining))
        return True

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def publisher(self, topic: str, msgtype: str, qos: QosSpec) -> Any:
        return self.node.create_publisher(message_type(msgtype), topic, rclpy_qos(qos))

    def raw_subscription(self, topic: str, msgtype: str, qos: QosSpec, callback: Callable[[bytes], None]) -> Any:
        return self.node.create_subscription(message_type(msgtype), topic, callback, rclpy_qos(qos), raw=True)

    def node_exists(self, full_name: str) -> bool:
        name, namespace = split_name(full_name)
        return (name, namespace) in self.node.get_node_names_and_namespaces()

    def published_by(self, full_name: str) -> dict[str, str]:
        """Topic -> type of everything a node publishes ({} while discovery has not seen it)."""
        name, namespace = split_name(full_name)
        try:
            found = self.node.get_publisher_names_and_types_by_node(name, namespace)
        except rclpy_implementation.NodeNameNonExistentError:  # not discovered (yet)
            return {}
        return {topic: types[0] for topic, types in found if len(types) == 1}

    def publishers_info(self, topic: str) -> list[Any]:
        return self.node.get_publishers_info_by_topic(topic)

    def subscriptions_info(self, topic: str) -> list[Any]:
        return self.node.get_subscriptions_info_by_topic(topic)

    def parameters_of(self, full_name: str, names: list[str], timeout_s: float = 3.0) -> dict[str, Any]:
        """Some parameters of another node through its parameter service ({} if it does not answer)."""
        client = self.node.create_client(GetParameters, f"{full_name.rstrip('/')}/get_parameters")
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                return {}
            future = client.call_async(GetParameters.Request(names=names))
            if not self.spin_until(future.done, timeout_s) or future.result() is None:
                return {}
            return {n: parameter_value_to_python(v) for n, v in zip(names, future.result().values)}
        finally:
            self.node.destroy_client(client)

    def own(self, info: Any) -> bool:
        """Whether a discovered endpoint is this harness' own."""
        return info.node_name == self.node.get_name() and info.node_namespace == self.node.get_namespace()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> Harness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
