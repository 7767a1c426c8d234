"""rosbag2 bags on disk, through rosbags: MCAP storage, metadata version 9 (Jazzy), Jazzy's message
definitions, QoS metadata, written under a temporary name and renamed only when complete.

Reading goes through one place too, so that a truncated or corrupt bag always ends in a BagError
naming the bag instead of a reader's traceback.
"""

from __future__ import annotations

import functools
import os
import shutil
import struct
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection, Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from .topics import QosSpec

BAG_VERSION = 9  # rosbag2 metadata version of Jazzy
OWN_MESSAGES = "threedoi_msgs"  # the interface package beside threedoi_ros (InteractionArray on ~/interactions)


class BagError(ValueError):
    """A bag that cannot be written or read as the harness needs it; the message names the bag."""


@functools.cache
def typestore() -> Typestore:
    """Jazzy's message definitions, plus threedoi_msgs' where that package is installed: the
    schemas written into every bag."""
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(own_message_types())
    return store


def own_message_types() -> dict[str, Any]:
    """threedoi_msgs' message definitions as rosbags types, read from the .msg files the package
    installs (found through the ament index); empty where the package is not installed, so
    bags without its types read and write as before."""
    try:
        share = Path(get_package_share_directory(OWN_MESSAGES))
    except (PackageNotFoundError, OSError):  # not installed, or no ament index at all (AMENT_PREFIX_PATH unset)
        return {}
    types: dict[str, Any] = {}
    for path in sorted((share / "msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(encoding="utf-8"), f"{OWN_MESSAGES}/msg/{path.stem}"))
    return types


def message_class(msgtype: str) -> type:
    """The rosbags dataclass of a message type ("sensor_msgs/msg/Image")."""
    return typestore().types[msgtype]


def bag_qos(spec: QosSpec) -> Qos:
    """A QosSpec as the offered_qos_profiles entry rosbag2 stores (no deadline, lifespan or lease)."""
    never = QosTime(0, 0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=spec.depth,
        reliability=QosReliability.RELIABLE if spec.reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if spec.transient_local else QosDurability.VOLATILE,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


class BagWriter:
    """Topics and messages of a bag being written. Log times must not decrease (message indexes in
    time order are what Jazzy's reader needs)."""

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        self._connections: dict[str, Connection] = {}
        self._last_ns = 0
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[Qos]) -> None:
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=list(qos)
        )
        self.counts[topic] = 0

    def write(self, topic: str, log_time_ns: int, message: Any) -> None:
        """A rosbags message object, serialised as CDR."""
        self.write_cdr(topic, log_time_ns, typestore().serialize_cdr(message, self._connections[topic].msgtype))

    def write_cdr(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Already serialised CDR (what rclpy's raw subscriptions deliver)."""
        if log_time_ns < self._last_ns:
            raise ValueError(f"{topic}: log time {log_time_ns} ns is before the previous message's {self._last_ns} ns")
        self._last_ns = log_time_ns
        self._writer.write(self._connections[topic], log_time_ns, data)
        self.counts[topic] += 1

    @property
    def last_log_time_ns(self) -> int:
        return self._last_ns


def is_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


@contextmanager
def create_bag(dest: str | os.PathLike, replace: bool = False) -> Iterator[BagWriter]:
    """A new rosbag2 MCAP bag at `dest`, visible there only once it is complete.

    It is written in a hidden folder beside `dest` and renamed onto it when the block succeeds;
    a failure leaves nothing behind. An existing `dest` is an error unless `replace` is set and it
    is a bag itself (never a folder of something else).
    """
    dest = Path(dest)
    if dest.exists() and not (replace and is_bag(dest)):
        what = "exists and is not a bag" if replace else "exists already"
        raise BagError(f"{dest}: {what}; remove it or choose another output")
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".partial", dir=dest.parent))
    try:
        writer = Writer(staging / dest.name, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        try:
            yield BagWriter(writer)
        except BaseException:
            writer.abort()
            raise
        writer.close()
        if dest.exists():
            os.rename(dest, staging / "previous")
        os.rename(staging / dest.name, dest)
    except WriterError as exc:
        raise BagError(f"{dest}: {exc}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)


@dataclass(frozen=True)
class TopicInfo:
    msgtype: str
    count: int  # messages listed in the bag's metadata
    qos: tuple[Qos, ...]


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes  # CDR


# What rosbags (and the storage below it) raise for a damaged file; TypeError: its MCAP reader's
# ord() of an empty read where a file ends right after the magic.
_READ_ERRORS = (
    AnyReaderError, ReaderError, OSError, ValueError, KeyError, IndexError, TypeError, struct.error, EOFError,
)  # fmt: skip


class BagReader:
    """An open bag: its topics, and its messages in log-time order (raw CDR, decoded on request)."""

    def __init__(self, path: Path, reader: AnyReader) -> None:
        self.path = path
        self._reader = reader
        self.topics: dict[str, TopicInfo] = {}
        for conn in reader.connections:
            if conn.topic in self.topics:
                raise BagError(
                    f"{path}: topic {conn.topic} is listed twice (several types or QoS); the harness needs one "
                    "connection per topic"
                )
            self.topics[conn.topic] = TopicInfo(conn.msgtype, conn.msgcount, tuple(conn.ext.offered_qos_profiles))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        wanted = None if topics is None else set(topics)
        connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        try:
            for conn, log_time, data in self._reader.messages(connections=connections):
                yield BagMessage(conn.topic, conn.msgtype, log_time, bytes(data))
        except _READ_ERRORS as exc:
            raise BagError(
                f"{self.path}: cannot read its messages, the bag is truncated or corrupt ({_reason(exc)})"
            ) from None

    def decode(self, message: BagMessage) -> Any:
        try:
            return self._reader.deserialize(message.data, message.msgtype)
        except _READ_ERRORS as exc:
            raise BagError(
                f"{self.path}: a {message.msgtype} message on {message.topic} at {message.log_time_ns} ns cannot be "
                f"decoded ({_reason(exc)})"
            ) from None


def _reason(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


@contextmanager
def open_bag(path: str | os.PathLike) -> Iterator[BagReader]:
    """Open a rosbag2 bag folder for reading, or BagError saying why it cannot be read."""
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"{path}: not a bag folder (expected a rosbag2 folder with metadata.yaml)")
    if not is_bag(path):
        raise BagError(f"{path}: no metadata.yaml, so not a rosbag2 bag (or its recording was interrupted)")
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except _READ_ERRORS as exc:
        raise BagError(f"{path}: cannot open the bag, it is truncated or corrupt ({_reason(exc)})") from None
    try:
        yield BagReader(path, reader)
    finally:
        reader.close()
