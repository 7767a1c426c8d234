"""Building messages of either family: rclpy's generated classes or rosbags' dataclasses."""

from __future__ import annotations

import array
import dataclasses
from typing import Any, TypeVar

import numpy as np

M = TypeVar("M")


def make_message(cls: type[M], **fields: Any) -> M:
    """`cls(**fields)`, with byte strings turned into the numpy uint8 arrays rosbags expects.

    rclpy classes take bytes for uint8[] fields; rosbags' message dataclasses hold numpy arrays.
    """
    if dataclasses.is_dataclass(cls):
        fields = {
            k: np.frombuffer(v, dtype=np.uint8).copy() if isinstance(v, (bytes, bytearray)) else v
            for k, v in fields.items()
        }
    return cls(**fields)


def stamp_key(stamp: Any) -> tuple[int, int]:
    """An exact, hashable form of a stamp."""
    return int(stamp.sec), int(stamp.nanosec)


def uint8_sequence(cls: type, data: np.ndarray | bytes) -> Any:
    """A uint8[] field's value for a message of `cls`, made with one copy of `data`'s bytes.

    rclpy classes keep an array.array('B') as it is (bytes would be copied into one again);
    rosbags' dataclasses hold a numpy uint8 array.
    """
    raw = memoryview(np.ascontiguousarray(data) if isinstance(data, np.ndarray) else data).cast("B")
    if dataclasses.is_dataclass(cls):
        return np.frombuffer(raw, dtype=np.uint8).copy()
    values = array.array("B")
    values.frombytes(raw)
    return values
