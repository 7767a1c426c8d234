"""The node a replay talks to: one the harness starts as its own process (as `ros2 run` would, with
the bag's topics remapped onto its inputs and ~/evaluation switched on), or one already running
that it attaches to. Either way the replay starts only once the graph is wired: every played topic
has the node's subscription and every output the harness records has a publisher.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from nodes.launcher import NodeProcess
from nodes.parameters import OUTPUTS

from . import topics
from .graph import Harness

# Seconds discovery may report a node's publishers apart (they are created together at configure).
DISCOVERY_GRACE_S = 1.0
# The node's outputs other than ~/evaluation, switched off by --record evaluation.
OTHER_OUTPUTS = tuple(name for name in OUTPUTS if name != topics.EVALUATION)


class NodeUnavailable(ConnectionError):
    """The node could not be started, reached or used; the message says what to do."""


@dataclass(frozen=True)
class NodeSettings:
    checkpoint: str
    precision: str = "fp32"
    device: str = "cpu"
    threads: int = 0
    compressed: bool = False  # the bag's images are CompressedImage
    evaluation_only: bool = False  # publish nothing but ~/evaluation
    query_timeout_s: float = 60.0  # how long a frame's query may wait for its image (topics are not ordered)

    def parameters(self) -> dict[str, object]:
        params: dict[str, object] = {
            "checkpoint": self.checkpoint,
            "precision": self.precision,
            "device": self.device,
            "threads": self.threads,
            "image_transport": "compressed" if self.compressed else "raw",
            "image_reliability": "reliable",  # never lose a frame of a replay
            "publish.evaluation": True,
            # a frame's query can overtake its (much larger) image on DDS: let it wait as long as
            # the replay waits for the answer, so a slow image is late, not a miss
            "query_timeout": self.query_timeout_s,
        }
        if self.evaluation_only:
            params.update({f"publish.{name}": False for name in OTHER_OUTPUTS})
        return params


def remappings() -> dict[str, str]:
    """The node's relative input names -> the bag's topics."""
    return {relative: topic for topic, relative in topics.NODE_INPUTS.items()}


def attach_hint(node: str) -> str:
    """How to start a node that `--attach` can use."""
    remaps = " ".join(
        f"-r {relative}:={topic}" for relative, topic in remappings().items() if relative != "image/compressed"
    )
    parameters = "-p publish.evaluation:=true -p image_reliability:=reliable"
    return f"ros2 run threedoi_ros interaction_node --ros-args {parameters} {remaps}"


@dataclass
class Target:
    """The node under test, by its fully qualified name, and its process when the harness owns it."""

    name: str
    process: NodeProcess | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def evaluation_topic(self) -> str:
        return topics.output_topic(self.name, topics.EVALUATION)

    def failure(self) -> str | None:
        """Why the node can no longer answer (its process ended), else None."""
        if self.process is None or self.process.running():
            return None
        return f"{self.name} exited with status {self.process.process.returncode} (its last output: {_last_line(self)})"

    def stop(self) -> None:
        if self.process is not None:
            self.process.stop()


def start(harness: Harness, settings: NodeSettings, env: dict[str, str]) -> Target:
    """Start the installed interaction_node in the harness' domain; FileNotFoundError if it is not built."""
    full_name = "/" + topics.NODE_NAME
    if harness.node_exists(full_name):
        raise NodeUnavailable(
            f"a node {full_name} already runs in ROS_DOMAIN_ID={harness.domain_id}: use --attach, or another "
            "ROS_DOMAIN_ID"
        )
    process = NodeProcess(settings.parameters(), remappings(), env=env)
    return Target(full_name, process)


def attach(harness: Harness, full_name: str, timeout_s: float) -> Target:
    """A running node, once discovery has seen it (else NodeUnavailable saying how to start one)."""
    if not harness.spin_until(lambda: harness.node_exists(full_name), timeout_s):
        raise NodeUnavailable(
            f"no node {full_name} found in ROS_DOMAIN_ID={harness.domain_id} within {timeout_s:g} s: start one "
            f"({attach_hint(full_name)}) or leave out --attach to let the harness start it"
        )
    return Target(full_name)


def outputs(harness: Harness, target: Target, timeout_s: float) -> dict[str, str]:
    """Topic -> type of everything the node publishes but ROS plumbing, once ~/evaluation is among them.

    An attached node that publishes its other outputs (it is configured) but, a moment later,
    still not ~/evaluation never will: that is said at once instead of after the whole timeout.
    """
    found: dict[str, str] = {}
    configured_at: float | None = None

    def seen() -> bool:
        nonlocal configured_at
        found.update(harness.published_by(target.name))
        if configured_at is None and any(not topics.is_infrastructure(t) for t in found):
            configured_at = time.monotonic()
        settled = (
            target.process is None
            and configured_at is not None
            and time.monotonic() - configured_at > DISCOVERY_GRACE_S
        )
        return target.evaluation_topic in found or target.failure() is not None or settled

    harness.spin_until(seen, timeout_s)
    if (why := target.failure()) is not None:
        raise NodeUnavailable(f"the node could not start: {why}")
    if target.evaluation_topic not in found:
        if target.process is None and configured_at is not None:
            raise NodeUnavailable(
                f"node {target.name} does not publish {target.evaluation_topic}: restart it with -p "
                "publish.evaluation:=true"
            )
        if target.process is None:
            raise NodeUnavailable(
                f"node {target.name} published nothing within {timeout_s:g} s: is it configured and active "
                "(autostart:=true)?"
            )
        raise NodeUnavailable(
            f"{target.name} did not come up within {timeout_s:g} s (its last output: {_last_line(target)})"
        )
    return {topic: kind for topic, kind in found.items() if not topics.is_infrastructure(topic)}


def _last_line(target: Target) -> str:
    lines = [line.strip() for line in (target.process.output() if target.process else "").splitlines() if line.strip()]
    return lines[-1] if lines else "none"


def wait_ready(
    harness: Harness, target: Target, publishers: dict[str, Any], recorder_matched: Callable[[], bool], timeout_s: float
) -> None:
    """Until the node subscribes to every played topic and the recorder sees every output's publisher;
    then check that nobody else publishes into the replay."""

    def wired() -> bool:
        return target.failure() is not None or (
            all(p.get_subscription_count() > 0 for p in publishers.values()) and recorder_matched()
        )

    harness.spin_until(wired, timeout_s)
    if (why := target.failure()) is not None:
        raise NodeUnavailable(f"the node could not start: {why}")
    unmatched = [topic for topic, p in publishers.items() if p.get_subscription_count() == 0]
    if unmatched:
        hint = f" (start it with {attach_hint(target.name)})" if target.process is None else ""
        raise NodeUnavailable(f"{target.name} did not subscribe to {', '.join(unmatched)} within {timeout_s:g} s{hint}")
    if not recorder_matched():
        raise NodeUnavailable(f"the outputs of {target.name} were not matched within {timeout_s:g} s")
    # Matching is reported on one side first; give the other side the same moment.
    harness.spin_for(0.3)
    _check_alone(harness, target, publishers)


def _check_alone(harness: Harness, target: Target, publishers: dict[str, Any]) -> None:
    """Nobody else may publish the replayed inputs or the node's answers: they would mix into the run."""
    domain = f"ROS_DOMAIN_ID={harness.domain_id}"
    for topic in publishers:
        others = [i for i in harness.publishers_info(topic) if not harness.own(i)]
        if others:
            raise NodeUnavailable(
                f"{others[0].node_namespace.rstrip('/')}/{others[0].node_name} also publishes {topic} in {domain}: "
                "choose a free ROS_DOMAIN_ID"
            )
    answering = harness.publishers_info(target.evaluation_topic)
    if len(answering) != 1:
        raise NodeUnavailable(
            f"{len(answering)} publishers of {target.evaluation_topic} in {domain}: two nodes share the name "
            f"{target.name}"
        )
    for info in harness.subscriptions_info(topics.IMAGE) + harness.subscriptions_info(topics.COMPRESSED_IMAGE):
        if not harness.own(info) and info.qos_profile.reliability.name != "RELIABLE":
            target.warnings.append(
                f"{info.node_namespace.rstrip('/')}/{info.node_name} subscribes to images with best-effort QoS: "
                "large frames may be lost (misses); "
                "restart it with -p image_reliability:=reliable"
            )
