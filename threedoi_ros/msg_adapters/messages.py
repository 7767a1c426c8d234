"""Building messages of either family: rclpy's generated classes or rosbags' dataclasses."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import numpy as np

M = TypeVar("M")


def make_message(cls: type[M], **fields: Any) -> M:
    """`cls(**fields)`, with byte strings turned into the numpy uint8 arrays rosbags expects.

    rclpy classes take bytes for uint8[] fields; rosbags' message dataclasses hold numpy arrays.
    """
    if dataclasses.is_dataclass(cls):
        fields = {k: np.frombuffer(v, dtype=np.uint8).copy() if isinstance(v, (bytes, bytearray)) else v for k, v in fields.items()}
    return cls(**fields)


def stamp_key(stamp: Any) -> tuple[int, int]:
    """An exact, hashable form of a stamp."""
    return int(stamp.sec), int(stamp.nanosec)
