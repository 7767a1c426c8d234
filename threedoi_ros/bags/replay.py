"""Playing an input bag to the node over DDS, frame by frame, and timing its answers.

Messages go out in log-time order as the CDR stored in the bag (the node receives exactly the
recorded bytes). A frame counts as sent once its image and its query points are out; it is
answered when ~/evaluation carries its stamp. "fast" waits for each answer (or the timeout)
before sending the next frame, so the node is never queued; "realtime" keeps the bag's own
timing and lets answers come when they come. A frame still unanswered when the replay ends is a
miss: the timeout bounds every wait, nothing hangs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from msg_adapters.messages import stamp_key

from . import topics
from .bagfile import open_bag
from .graph import Harness
from .inputs import InputBag, InputFrame, Stamp

RATES = ("fast", "realtime")
REPLAY_SCHEMA = "threedoi_ros/replay"
REPLAY_VERSION = 1
# Waits for answers recheck the node's health this often; answers themselves end a wait at once.
# Longer than the harness' default step so the replaying process stays off the node's CPU.
WAIT_STEP_S = 0.25


@dataclass(frozen=True)
class FrameReplay:
    index: int
    name: str
    stamp: Stamp
    latency_s: float | None  # from the frame's last input to its answer; None: never answered

    def to_json(self) -> str:
        return json.dumps(
            {
                "schema": REPLAY_SCHEMA,
                "version": REPLAY_VERSION,
                "index": self.index,
                "image": self.name,
                "stamp": {"sec": self.stamp[0], "nanosec": self.stamp[1]},
                "latency_s": self.latency_s,
            }
        )


def parse_frame_replay(text: str) -> FrameReplay:
    try:
        doc = json.loads(text)
        if doc.get("schema") != REPLAY_SCHEMA or doc.get("version") != REPLAY_VERSION:
            raise ValueError(f"not a {REPLAY_SCHEMA} v{REPLAY_VERSION} document")
        latency = doc["latency_s"]
        return FrameReplay(
            int(doc["index"]),
            str(doc["image"]),
            (int(doc["stamp"]["sec"]), int(doc["stamp"]["nanosec"])),
            None if latency is None else float(latency),
        )
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"replay log entry: {exc}") from None


@dataclass(frozen=True)
class ReplayLog:
    frames: tuple[FrameReplay, ...]  # every frame within the limit, in order
    stopped: str | None  # why the replay ended early, if it did


def replay(
    inputs: InputBag,
    harness: Harness,
    publishers: Mapping[str, Any],
    answers: Mapping[Stamp, float],
    failure: Callable[[], str | None],
    *,
    rate: str = "fast",
    limit: int | None = None,
    timeout_s: float = 60.0,
) -> ReplayLog:
    """Send the bag's played topics through `publishers` (topic -> rclpy publisher).

    `answers` fills in (stamp -> arrival time) while the harness spins; `failure()` says why the
    node can no longer answer (its process ended), which stops the replay at once.
    """
    if rate not in RATES:
        raise ValueError(f"rate: expected one of {', '.join(RATES)}, got {rate!r}")
    frames = inputs.frames[:limit] if limit is not None else inputs.frames
    played = {f.stamp for f in frames}
    unsent = {f.stamp: {inputs.image_topic, topics.QUERY_POINTS} for f in frames}
    sent: dict[Stamp, float] = {}  # stamp -> monotonic time its last input went out
    stopped: str | None = None
    started = time.monotonic()
    first_log_ns: int | None = None

    def failed() -> bool:
        nonlocal stopped
        stopped = stopped or failure()
        return stopped is not None

    with open_bag(inputs.path) as bag:
        for message in bag.messages(inputs.played):
            stamp = stamp_key(bag.decode(message).header.stamp)
            if stamp not in played:
                if len(sent) == len(frames):
                    break  # past the frame limit
                continue  # e.g. a camera_info of no frame
            if first_log_ns is None:
                first_log_ns = message.log_time_ns
            if rate == "realtime":
                due = started + (message.log_time_ns - first_log_ns) / 1e9
                harness.spin_until(
                    lambda: failed() or time.monotonic() >= due, max(0.0, due - time.monotonic()), WAIT_STEP_S
                )
            if failed():
                break
            publishers[message.topic].publish(message.data)
            unsent[stamp].discard(message.topic)
            if not unsent[stamp] and stamp not in sent:
                sent[stamp] = time.monotonic()
                if rate == "fast":
                    harness.spin_until(lambda: stamp in answers or failed(), timeout_s, WAIT_STEP_S)
    last_sent = max(sent.values(), default=time.monotonic())
    harness.spin_until(
        lambda: failed() or all(s in answers for s in sent),
        max(0.0, last_sent + timeout_s - time.monotonic()),
        WAIT_STEP_S,
    )
    return ReplayLog(tuple(_entry(f, sent.get(f.stamp), answers.get(f.stamp)) for f in frames), stopped)


def _entry(frame: InputFrame, sent: float | None, answered: float | None) -> FrameReplay:
    """A frame never sent (the node died first) or never answered is a miss (latency None)."""
    latency = None if sent is None or answered is None else max(0.0, answered - sent)
    return FrameReplay(frame.index, frame.name, frame.stamp, latency)
