"""Recording the node's outputs into an MCAP bag as `ros2 bag record` would: the serialised CDR
exactly as it arrived (raw subscriptions, nothing decoded and re-encoded), each topic with the QoS
its publisher offered, logged at its arrival time.

The answers on ~/evaluation are also noted by stamp as they arrive, which is how the player knows
that a frame has been answered.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping

from rclpy.serialization import deserialize_message
from std_msgs.msg import String

from . import topics
from .bagfile import BagWriter
from .graph import Harness, offered_qos
from .inputs import Stamp


def evaluation_stamp(data: bytes) -> Stamp | None:
    """The stamp an ~/evaluation message answers, None if it is not one."""
    try:
        doc = json.loads(deserialize_message(data, String).data)
        return int(doc["stamp"]["sec"]), int(doc["stamp"]["nanosec"])
    except (ValueError, KeyError, TypeError):
        return None


class Recorder:
    """Raw subscriptions to a set of topics, written to `bag` as messages arrive."""

    def __init__(self, harness: Harness, bag: BagWriter, evaluation_topic: str) -> None:
        self.harness = harness
        self.bag = bag
        self.evaluation_topic = evaluation_topic
        self.answers: dict[Stamp, float] = {}  # stamp -> monotonic arrival of its first answer
        self.repeated: list[Stamp] = []  # stamps answered more than once
        self.last_arrival = time.monotonic()
        self.counts: dict[str, int] = {}
        self._subscriptions: dict[str, object] = {}

    def record(self, outputs: Mapping[str, str]) -> None:
        """Subscribe to topic -> type; each topic's offered QoS is read from discovery now."""
        for topic, msgtype in sorted(outputs.items()):
            if topic in self._subscriptions:
                continue
            offered = [
                offered_qos(info.qos_profile)
                for info in self.harness.publishers_info(topic)
                if not self.harness.own(info)
            ]
            self.bag.add_topic(topic, msgtype, offered)
            self._subscriptions[topic] = self.harness.raw_subscription(
                topic, msgtype, topics.RECORD_QOS, lambda data, topic=topic: self._on_message(topic, data)
            )

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._subscriptions)

    def matched(self) -> bool:
        """Every subscription sees a publisher."""
        return all(sub.get_publisher_count() > 0 for sub in self._subscriptions.values())

    def log_time_ns(self) -> int:
        """Wall-clock now, nudged so that log times never go backwards (the indexes need time order)."""
        return max(time.time_ns(), self.bag.last_log_time_ns + 1)

    def _on_message(self, topic: str, data: bytes) -> None:
        self.last_arrival = time.monotonic()
        self.bag.write_cdr(topic, self.log_time_ns(), data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if topic == self.evaluation_topic:
            stamp = evaluation_stamp(data)
            if stamp is None:
                return
            if stamp in self.answers:
                self.repeated.append(stamp)
            else:
                self.answers[stamp] = self.last_arrival

    def settle(self, limit_s: float, quiet_s: float = 0.2) -> bool:
        """Keep recording until each of the node's own outputs has as many messages as there are
        answers (topics.OCCASIONAL_OUTPUTS aside), then `quiet_s` without news; False if
        `limit_s` ran out first.

        Outputs of one answer travel on separate topics and need not arrive in order: a large
        message whose fragment was lost is repaired only at the writer's next heartbeat (Fast
        DDS: every 3 s), long after the ~/evaluation of the same frame.
        """
        own = self.evaluation_topic.rsplit("/", 1)[0] + "/"
        per_answer = [
            t for t in self._subscriptions if t.startswith(own) and t[len(own) :] not in topics.OCCASIONAL_OUTPUTS
        ]

        def complete() -> bool:
            caught_up = all(self.counts.get(t, 0) >= len(self.answers) + len(self.repeated) for t in per_answer)
            return caught_up and time.monotonic() - self.last_arrival >= quiet_s

        return self.harness.spin_until(complete, limit_s)
