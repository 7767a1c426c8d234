"""An input bag, read and checked in full before anything is played: its frames (one image and one
query set per stamp, with their ground truth), so that a truncated bag, a missing topic or a corrupt
ground-truth message stops the run before a node is started or a report is touched.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from msg_adapters.image import compressed_to_rgb, depth_to_array, image_to_rgb
from msg_adapters.messages import stamp_key
from threedoi_ros.geometry import sensor_depth_to_metres

from . import topics
from .bagfile import BagError, BagReader, open_bag
from .content import BagDescription, FrameTruth, parse_description, parse_frame_truth

Stamp = tuple[int, int]  # (sec, nanosec)


def stamp_text(stamp: Stamp) -> str:
    return f"{stamp[0]}.{stamp[1]:09d}"


@dataclass(frozen=True)
class InputFrame:
    """One image of the bag and the question asked about it."""

    index: int  # in the bag's image order, from 0
    stamp: Stamp
    points: tuple[tuple[float, float], ...]  # query pixels as published (float32 in the message)
    truth: FrameTruth | None  # None: the bag has no ground truth
    depth: bool  # a depth ground-truth image has this stamp

    @property
    def name(self) -> str:
        return self.truth.name if self.truth is not None else f"frame {self.index} ({stamp_text(self.stamp)})"


@dataclass(frozen=True)
class InputBag:
    path: Path
    image_topic: str  # topics.IMAGE or topics.COMPRESSED_IMAGE
    frames: tuple[InputFrame, ...]
    description: BagDescription | None
    played: tuple[str, ...]  # topics a replay sends to the node, present in this bag

    @property
    def ground_truth(self) -> bool:
        return self.frames[0].truth is not None

    @property
    def dataset(self) -> str:
        first = self.frames[0].truth
        return first.dataset if first is not None else "images"

    @property
    def split(self) -> str:
        first = self.frames[0].truth
        return first.split if first is not None else "-"


def _check_topics(bag: BagReader) -> tuple[str, bool]:
    """The image topic, and whether the bag has ground truth; BagError for a missing or mistyped topic."""
    for name, info in bag.topics.items():
        if name in topics.TYPES and info.msgtype != topics.TYPES[name]:
            raise BagError(f"{bag.path}: topic {name} has type {info.msgtype}, expected {topics.TYPES[name]}")
    images = [t for t in (topics.IMAGE, topics.COMPRESSED_IMAGE) if t in bag.topics]
    if len(images) != 1:
        what = "both" if images else "neither"
        raise BagError(
            f"{bag.path}: has {what} of the image topics {topics.IMAGE} and {topics.COMPRESSED_IMAGE}; expected "
            "exactly one"
        )
    if topics.QUERY_POINTS not in bag.topics:
        raise BagError(
            f"{bag.path}: missing topic {topics.QUERY_POINTS} ({topics.TYPES[topics.QUERY_POINTS]}): the questions "
            "to ask the node"
        )
    return images[0], topics.GROUND_TRUTH in bag.topics


class _Frames:
    """The validation pass: messages grouped by stamp, every inconsistency named."""

    def __init__(self, path: Path, image_topic: str) -> None:
        self.path = path
        self.image_topic = image_topic
        self.images: dict[Stamp, int] = {}  # stamp -> log time
        self.points: dict[Stamp, tuple[tuple[float, float], ...]] = {}
        self.truths: dict[Stamp, FrameTruth] = {}
        self.depths: dict[Stamp, int] = {}  # stamp -> log time
        self.description: BagDescription | None = None
        self.counts: dict[str, int] = {}

    def _put(self, table: dict, stamp: Stamp, value: object, what: str) -> None:
        if stamp in table:
            raise BagError(f"{self.path}: two {what} messages have the stamp {stamp_text(stamp)}")
        table[stamp] = value

    def add(self, topic: str, log_time_ns: int, msg: Any) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1
        try:
            if topic == topics.DESCRIPTION:
                self.description = parse_description(msg.data)
            elif topic == topics.GROUND_TRUTH:
                truth = parse_frame_truth(msg.data)
                self._put(self.truths, truth.stamp, truth, "ground truth")
            elif topic == self.image_topic:
                self._put(self.images, stamp_key(msg.header.stamp), log_time_ns, "image")
            elif topic == topics.QUERY_POINTS:
                self._put(
                    self.points,
                    stamp_key(msg.header.stamp),
                    tuple((float(p.x), float(p.y)) for p in msg.polygon.points),
                    "query point",
                )
            elif topic == topics.DEPTH_GROUND_TRUTH:
                self._put(self.depths, stamp_key(msg.header.stamp), log_time_ns, "depth ground truth")
        except BagError:
            raise
        except ValueError as exc:
            raise BagError(f"{self.path}: the {topic} message at log time {log_time_ns} ns is corrupt: {exc}") from None

    def frames(self, with_truth: bool) -> tuple[InputFrame, ...]:
        path = self.path
        for what, table in (
            ("query points", self.points),
            ("depth ground truth", self.depths),
            ("ground truth", self.truths),
        ):
            for stamp in table:
                if stamp not in self.images:
                    raise BagError(f"{path}: {what} at stamp {stamp_text(stamp)} has no image with that stamp")
        frames = []
        for index, stamp in enumerate(sorted(self.images, key=lambda s: (self.images[s], s))):
            if stamp not in self.points:
                raise BagError(f"{path}: the image at stamp {stamp_text(stamp)} has no query points")
            points = self.points[stamp]
            truth = self.truths.get(stamp)
            if with_truth and truth is None:
                raise BagError(f"{path}: the image at stamp {stamp_text(stamp)} has no ground truth")
            if truth is not None:
                if len(points) != len(truth.annotation.instances):
                    raise BagError(
                        f"{path}: {truth.name}: {len(points)} query points for {len(truth.annotation.instances)} "
                        "annotated instances"
                    )
                if not np.allclose(np.array(points), np.array(truth.query_points), atol=1e-3, rtol=0):
                    raise BagError(f"{path}: {truth.name}: the query points differ from those its ground truth lists")
                if truth.depth and stamp not in self.depths:
                    raise BagError(
                        f"{path}: {truth.name}: its ground truth says it has metric depth, but no depth image has "
                        "its stamp"
                    )
            frames.append(InputFrame(index, stamp, points, truth, stamp in self.depths))
        if not frames:
            raise BagError(f"{path}: holds no images")
        return tuple(frames)


def read_input_bag(path: str | os.PathLike) -> InputBag:
    """Read every message once and check the bag's structure; BagError naming the first problem."""
    with open_bag(path) as bag:
        image_topic, with_truth = _check_topics(bag)
        collected = _Frames(bag.path, image_topic)
        wanted = [
            t
            for t in (
                image_topic,
                topics.QUERY_POINTS,
                topics.GROUND_TRUTH,
                topics.DEPTH_GROUND_TRUTH,
                topics.DESCRIPTION,
            )
            if t in bag.topics
        ]
        for message in bag.messages(wanted):
            collected.add(message.topic, message.log_time_ns, bag.decode(message))
        for topic in wanted:
            if collected.counts.get(topic, 0) != bag.topics[topic].count:
                raise BagError(
                    f"{bag.path}: metadata.yaml lists {bag.topics[topic].count} messages on {topic} but the bag "
                    f"holds {collected.counts.get(topic, 0)}: it is truncated"
                )
        description = collected.description
        if description is not None and description.ground_truth and not with_truth:
            raise BagError(
                f"{bag.path}: missing topic {topics.GROUND_TRUTH}: its description says it was packed with ground truth"
            )
        frames = collected.frames(with_truth)
        played = tuple(t for t in topics.PLAYED if t in bag.topics)
    return InputBag(Path(path), image_topic, frames, description, played)


@dataclass(frozen=True)
class FramePixels:
    """What scoring needs of one frame besides the answer: the image and its metric depth."""

    stamp: Stamp
    rgb: np.ndarray  # HxWx3 uint8
    depth_m: np.ndarray | None  # (H, W) float32 metres, 0 where invalid


def frame_pixels(inputs: InputBag, stamps: set[Stamp]) -> Iterator[FramePixels]:
    """Decode the images (and depth) of the frames with these stamps, one at a time, in bag order."""
    with open_bag(inputs.path) as bag:
        wanted = [inputs.image_topic] + ([topics.DEPTH_GROUND_TRUTH] if topics.DEPTH_GROUND_TRUTH in bag.topics else [])
        depth_wanted = {f.stamp for f in inputs.frames if f.depth and f.stamp in stamps}
        held: dict[Stamp, np.ndarray] = {}
        depths: dict[Stamp, np.ndarray] = {}
        decode = compressed_to_rgb if inputs.image_topic == topics.COMPRESSED_IMAGE else image_to_rgb
        for message in bag.messages(wanted):
            msg = bag.decode(message)
            stamp = stamp_key(msg.header.stamp)
            if stamp not in stamps:
                continue
            try:
                if message.topic == topics.DEPTH_GROUND_TRUTH:
                    depths[stamp] = sensor_depth_to_metres(depth_to_array(msg))
                else:
                    held[stamp] = decode(msg)
            except ValueError as exc:
                raise BagError(f"{inputs.path}: {message.topic} at stamp {stamp_text(stamp)}: {exc}") from None
            for ready in [s for s in held if s not in depth_wanted or s in depths]:
                yield FramePixels(ready, held.pop(ready), depths.pop(ready, None))
